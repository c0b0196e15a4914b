"""CMax-SLAM on a scan that stops (issue 21): still packets and controls, the back-end's controls ahead of a window."""

from __future__ import annotations

import math

import numpy as np
import pytest

from baselines.cmax_slam import backend, frontend, kernels
from baselines.cmax_slam.method import CMaxSLAMConfig, packet_size, still_span_s, track
from panoscan.errors import PanoScanError
from panoscan.geometry import Camera, quat_angle, quat_conjugate, quat_multiply, quat_rotate, rotvec_to_quat

T_CRUISE, T_STOP, T_END, W0 = 0.5, 0.65, 1.2, 0.6  # s, s, s, rad/s


def _yaw(t: np.ndarray) -> np.ndarray:
    """Yaw (rad) of the scan: W0 until T_CRUISE, a linear slow-down to rest at T_STOP, then still."""
    r = np.clip(t - T_CRUISE, 0, T_STOP - T_CRUISE)
    return W0 * np.minimum(t, T_CRUISE) + W0 * r - 0.5 * W0 * r ** 2 / (T_STOP - T_CRUISE)


def _stopping_scan(seed: int = 1, rate: float = 200_000.0, noise: float = 3_000.0, n_feat: int = 300):
    """A 64 x 48 pinhole's events of point features while it yaws and stops, plus uniform sensor noise.

    Feature events come at ``rate * speed / W0`` (none once still); noise events at ``noise`` ev/s all along
    (about 1/17 of the mean rate: quick20 scene_000000 ends at about 60-90 k ev/s, 1/12-1/17 of its mean).
    Returns (camera, t_us, bearings).
    """
    rng = np.random.default_rng(seed)
    cam = Camera.pinhole(64, 48, 60.0)
    K = np.asarray(cam.K)
    d = rng.normal(size=(n_feat, 3)) * [0.8, 0.4, 0.0] + [0.0, 0.0, 1.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.sort(rng.uniform(0, T_END, rng.poisson(rate * T_END)))
    speed = np.clip((T_STOP - t) / (T_STOP - T_CRUISE), 0, 1)
    t = t[rng.uniform(0, 1, len(t)) < speed]
    q = rotvec_to_quat(np.outer(_yaw(t), [0.0, 1.0, 0.0]))
    c = quat_rotate(quat_conjugate(q), d[rng.integers(0, n_feat, len(t))])
    x = K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2]
    y = K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]
    ok = (c[:, 2] > 0) & (x > -0.5) & (x < 63.5) & (y > -0.5) & (y < 47.5)
    n_noise = rng.poisson(noise * T_END)
    T = np.concatenate([t[ok], rng.uniform(0, T_END, n_noise)])
    X = np.concatenate([x[ok], rng.uniform(-0.5, 63.5, n_noise)])
    Y = np.concatenate([y[ok], rng.uniform(-0.5, 47.5, n_noise)])
    o = np.argsort(T, kind="stable")
    b = np.stack([(X[o] - K[0, 2]) / K[0, 0], (Y[o] - K[1, 2]) / K[1, 1], np.ones(len(o))], axis=1)
    return cam, (T[o] * 1e6).astype(np.int64), b / np.linalg.norm(b, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def scan():
    return _stopping_scan()


def test_packets_cut_short_at_the_end_of_a_stopped_scan_are_still(scan):
    cam, t_us, b = scan
    cfg = CMaxSLAMConfig()
    n = packet_size(cam.width, cam.height, cfg.events_per_pixel)
    span = still_span_s(n, len(t_us), (t_us[-1] - t_us[0]) * 1e-6, cfg.packet_dt_s, cfg.max_span_factor)
    t_ref, lo, hi = frontend.packet_schedule(t_us, n, cfg.packet_dt_s)
    fe = frontend.run_frontend(t_us, b, np.asarray(cam.K), (cam.height, cam.width), n_events=n,
                               dt_s=cfg.packet_dt_s, max_span_factor=span / cfg.packet_dt_s, margin=6)
    noise_only = t_ref * 1e-6 > T_STOP + 0.3  # packets of noise events only (half a packet spans < 0.3 s)
    assert (hi[noise_only] - lo[noise_only] < n).any()  # the last ones are cut short by the last event
    assert fe.still[noise_only].all() and not fe.omega[noise_only].any()
    assert not fe.still[t_ref * 1e-6 < T_CRUISE].any()


def test_tracking_holds_still_after_the_scan_stops(scan):
    cam, t_us, b = scan
    out = track(t_us, b, cam, CMaxSLAMConfig())
    t, q = out["trajectory"]
    ts = t * 1e-6
    truth = rotvec_to_quat(np.outer(_yaw(ts) - _yaw(ts[0]), [0.0, 1.0, 0.0]))
    err = np.degrees(quat_angle(q, truth))
    # before: 1.1 deg once still and 6.8 deg at most (back-end refining noise-only controls from a stale start)
    assert err.max() < 0.6, err.max()
    be = out["backend"]
    c_t = np.arange(len(be.ctrl_q)) * be.dt_knot
    still = c_t > T_STOP + be.dt_knot  # controls whose support holds noise events only
    rel = quat_angle(be.ctrl_q[np.flatnonzero(still)], be.ctrl_q[np.flatnonzero(still) - 1])
    assert still.sum() >= 8 and np.all(rel < 1e-12)


def test_moving_controls_by_event_rate():
    t_s = np.concatenate([np.linspace(0.0, 0.5, 5001), np.linspace(0.5, 1.0, 51)[1:]])  # 10 k ev/s, then 100
    c_t = np.arange(0, 1.11, 0.05)
    free = backend.moving_controls(t_s, c_t, 0.05, 1, 1000.0)
    assert free[c_t < 0.45].all() and not free[c_t > 0.55].any()  # c_t > 1.0: no support left: not moving
    assert backend.moving_controls(t_s, c_t, 0.05, 1, 0.0).all()
    with pytest.raises(PanoScanError, match="still_rate"):
        backend.run_backend(np.arange(0, 1000, 10), np.tile([0.0, 0.0, 1.0], (100, 1)), np.array([5]),
                            np.zeros((1, 3)), np.tile([0.0, 0.0, 1.0], (4, 1)), (32, 64), still_rate=-1.0)


def test_controls_ahead_of_a_window_continue_its_refined_chain():
    from baselines.cmax_slam import spline
    from panoscan.geometry import quat_to_matrix

    rng = np.random.default_rng(5)
    H, W, dt_knot, n_init = 128, 256, 0.05, 6
    ctrl = rotvec_to_quat(np.outer(np.arange(n_init) * 0.02, [0.1, 1.0, 0.05]))
    true = ctrl.copy()  # the camera's: control 2 off by 0.7 deg
    true[2] = quat_multiply(rotvec_to_quat(np.array([0.0, 0.012, 0.004])), ctrl[2])
    d = rng.normal(size=(200, 3)) * [0.4, 0.3, 0.0] + [0.0, 0.0, 1.0]  # world features
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tw = np.sort(rng.uniform(0.05, 0.1, 4000))  # the window's events touch controls 1 and 2 only
    R = quat_to_matrix(spline.evaluate(true, tw, 0.0, dt_knot, 1))
    bw = np.einsum("nji,nj->ni", R, d[rng.integers(0, 200, 4000)])
    t_mid, batch_of = backend._batch_times(tw, 100)
    taps = kernels.gaussian_kernel(1.0)
    IG = kernels.pano_vote_full(np.repeat(d, 20, axis=0), H, W)  # the global map of earlier events
    free = np.ones(n_init, dtype=bool)
    out, ne = backend._refine_window(ctrl, n_init, 1, free, tw, bw, t_mid, batch_of, H, W, dt_knot, 1, taps,
                                     len(taps) // 2 + 8, IG, W / (2 * math.pi), 20)
    assert ne > 0 and math.degrees(quat_angle(out[2], true[2])) < 0.15  # control 2 refined toward the truth
    np.testing.assert_array_equal(out[0], ctrl[0])  # the gauge
    for c in range(3, n_init):  # initialised ahead: the same relative rotations to the refined control 2
        want = quat_multiply(quat_conjugate(ctrl[2]), ctrl[c])
        got = quat_multiply(quat_conjugate(out[2]), out[c])
        assert quat_angle(got, want) < 1e-9
