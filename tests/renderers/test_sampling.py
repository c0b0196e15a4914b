from __future__ import annotations

import numpy as np
import pytest

from panoscan.errors import PanoScanError
from panoscan.geometry import Camera, matrix_to_quat, so3_exp
from panoscan.trajectories import Trajectory, sample_scan
from renderers.sampling import expected_frame_count, flow_speeds, max_flow_gain, plan_render_times


def max_displacement(camera, Ra, Rb, n=24):
    """Largest pixel motion between two rotations, over a grid of world directions seen at both."""
    xs = np.linspace(-0.5, camera.width - 0.5, n)
    ys = np.linspace(-0.5, camera.height - 0.5, n)
    pts = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    d_world = camera.unproject(pts) @ Ra.T
    pa, va = camera.project(d_world @ Ra)
    pb, vb = camera.project(d_world @ Rb)
    ok = va & vb
    return float(np.linalg.norm(pb[ok] - pa[ok], axis=1).max()) if ok.any() else 0.0


def constant_yaw(speed_dps, duration_s=1.0, rate_hz=1000):
    t = np.arange(int(duration_s * rate_hz) + 1) * int(1e6 / rate_hz)
    yaw = np.radians(speed_dps) * t * 1e-6
    R = so3_exp(np.stack([np.zeros_like(yaw), yaw, np.zeros_like(yaw)], axis=1))
    omega = np.tile([0.0, np.radians(speed_dps), 0.0], (len(t), 1))
    return Trajectory(t, matrix_to_quat(R), omega)


def test_gain_of_pinhole():
    cam = Camera.pinhole(64, 48, 60.0)
    g = max_flow_gain(cam)
    f = cam.fx
    # at the centre the gain is f; at a corner (x, y) rotating about the worst axis it is larger but
    # bounded by f (1 + r^2) with r the corner's normalised radius
    r2 = ((32 / f) ** 2 + (24 / f) ** 2)
    assert f < g <= 1.03 * f * (1 + r2)


@pytest.mark.parametrize("preset", ["handheld", "yaw-pitch-rows"])
def test_planned_frames_move_at_most_max_px(preset):
    traj = sample_scan(preset, np.random.default_rng(3), duration_s=1.0)
    cam = Camera.preset("davis346").with_size(86, 65)
    times = plan_render_times(traj, cam, max_px=0.5)
    assert times.dtype == np.int64 and times[0] == traj.t_us[0] and times[-1] == traj.t_us[-1]
    assert np.all(np.diff(times) > 0)
    assert np.diff(times).max() <= 1e6 / 100.0 + 1  # minimum rate
    R = traj.rotations(times)
    moves = np.array([max_displacement(cam, R[i], R[i + 1]) for i in range(len(times) - 1)])
    assert moves.max() <= 0.5
    assert expected_frame_count(traj, cam, max_px=0.5) == len(times)
    # without the minimum rate, the motion bound alone sets the spacing: check it is not wasteful
    t2 = plan_render_times(traj, cam, max_px=0.5, min_rate_hz=1.0)
    R2 = traj.rotations(t2)
    moves2 = np.array([max_displacement(cam, R2[i], R2[i + 1]) for i in range(len(t2) - 1)])
    assert moves2.max() <= 0.5
    assert np.median(moves2) > 0.2
    # the bound follows each segment's rotation axis, so the largest motion comes close to max_px
    assert moves2.max() > 0.45


def pinhole_flow(cam, w, n=257):
    """Largest |d pixel / dt| over the sensor's pixel-edge rectangle for body rate w, by the textbook
    rotational flow of normalised coordinates (x right, y down, z forward), on a dense grid with its corners."""
    f = cam.fx
    x = (np.linspace(-0.5, cam.width - 0.5, n) - cam.cx) / f
    y = (np.linspace(-0.5, cam.height - 0.5, n) - cam.cy) / f
    x, y = np.meshgrid(x, y)
    u = x * y * w[0] - (1 + x * x) * w[1] + y * w[2]
    v = (1 + y * y) * w[0] - x * y * w[1] - x * w[2]
    return f * float(np.sqrt(u * u + v * v).max())


def test_flow_speed_of_pinhole_is_the_rotational_flow():
    cam = Camera.pinhole(64, 48, 60.0)
    axes = np.vstack([np.eye(3), np.random.default_rng(0).normal(size=(20, 3))])
    got = flow_speeds(cam, axes) / 1.02
    want = np.array([pinhole_flow(cam, w) for w in axes])
    np.testing.assert_allclose(got, want, rtol=2e-4)
    # each axis is below the all-axes bound, yaw clearly so
    assert np.all(got <= max_flow_gain(cam) / 1.02 * np.linalg.norm(axes, axis=1) * (1 + 1e-9))
    assert got[1] < 0.95 * max_flow_gain(cam) / 1.02


def test_flow_speed_bounds_the_motion_of_a_distorted_lens_tightly():
    cam = Camera.preset("dvxplorer").with_size(160, 120)
    rng = np.random.default_rng(1)
    r = rng.normal(size=(40, 3))
    r *= (1.0 / flow_speeds(cam, r))[:, None]  # rotations that move the fastest pixel by 1 (bound) pixel
    moved = np.array([max_displacement(cam, np.eye(3), so3_exp(ri), n=81) for ri in r])
    assert moved.max() <= 1.0
    assert moved.min() > 0.95


def test_rate_scales_with_speed_and_max_px():
    cam = Camera.pinhole(64, 48, 60.0)
    g = float(flow_speeds(cam, np.array([[0.0, 1.0, 0.0]]))[0])  # per rad of yaw
    slow = plan_render_times(constant_yaw(0.0), cam)
    assert len(slow) == 101  # 1 s at the minimum rate
    fast = constant_yaw(90.0)
    n = len(plan_render_times(fast, cam, max_px=0.5))
    expect = np.radians(90.0) * g / 0.5
    assert expect <= n <= 1.01 * expect + 2
    assert len(plan_render_times(fast, cam, max_px=1.0)) == pytest.approx(n / 2, rel=0.02)
    assert len(plan_render_times(fast, cam, min_rate_hz=5000)) >= 5001


def test_cap_and_validation():
    cam = Camera.pinhole(64, 48, 60.0)
    with pytest.warns(RuntimeWarning, match="max_rate_hz"):
        times = plan_render_times(constant_yaw(3000.0, 0.1), cam, max_rate_hz=1000.0)
    assert np.diff(times).min() >= 999
    for kw in ({"max_px": 0.0}, {"min_rate_hz": -1.0}, {"max_rate_hz": 10.0}):
        with pytest.raises(PanoScanError):
            plan_render_times(constant_yaw(10.0), cam, **kw)
