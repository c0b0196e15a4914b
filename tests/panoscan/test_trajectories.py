from __future__ import annotations

import json
import math

import numpy as np
import pytest

from panoscan.errors import PanoScanError, UnknownNameError
from panoscan.geometry import Camera, angular_velocity, coverage_mask, quat_angle, quat_to_matrix
from panoscan.trajectories import (
    SCAN_PRESETS,
    HandheldConfig,
    MixedConfig,
    Trajectory,
    YawPitchRowsConfig,
    YawSweepConfig,
    sample_scan,
    scan_config,
)

NO_WOBBLE = {"wobble_yaw_deg": 0.0, "wobble_pitch_deg": 0.0, "wobble_roll_deg": 0.0}


def _forward(tr: Trajectory) -> np.ndarray:
    return quat_to_matrix(tr.q)[:, :, 2]


def _pitch_deg(tr: Trajectory) -> np.ndarray:
    return -np.degrees(np.arcsin(_forward(tr)[:, 1]))  # pitch > 0 looks up (-y)


def _cruise_mask(tr: Trajectory, edge_s: float = 0.01) -> np.ndarray:
    t = tr.t_us * 1e-6
    m = np.zeros(len(t), bool)
    for a, b in tr.params["cruise_intervals_s"]:
        m |= (t > a + edge_s) & (t < b - edge_s)
    return m


def test_presets_and_configs() -> None:
    assert SCAN_PRESETS == ("yaw-sweep", "yaw-pitch-rows", "handheld", "mixed")
    assert isinstance(scan_config("yaw-sweep"), YawSweepConfig)
    assert isinstance(scan_config("yaw-pitch-rows"), YawPitchRowsConfig)
    assert isinstance(scan_config("handheld"), HandheldConfig)
    assert isinstance(scan_config("mixed"), MixedConfig)
    assert scan_config("yaw-sweep").speed_dps == (10.0, 30.0)
    with pytest.raises(UnknownNameError, match="yaw-sweep"):
        scan_config("yaw-swep")
    with pytest.raises(UnknownNameError, match="yaw-sweep"):
        sample_scan("yaw-swep", np.random.default_rng(0))


@pytest.mark.parametrize("preset", SCAN_PRESETS)
def test_sampling_units_and_analytic_omega(preset: str) -> None:
    tr = sample_scan(preset, np.random.default_rng(5), duration_s=4.0)
    assert tr.t_us.dtype == np.int64 and tr.t_us[0] == 0 and tr.duration_us == 4_000_000
    assert np.diff(tr.t_us).max() <= 1000
    assert tr.q.dtype == np.float64 and np.allclose(np.linalg.norm(tr.q, axis=1), 1.0)
    fd = angular_velocity(tr.t_us, tr.q)
    scale = np.abs(tr.omega).max()
    assert scale > 0.05
    assert np.abs(fd - tr.omega)[1:-1].max() < 2e-3 * scale
    assert json.loads(json.dumps(tr.params)) == tr.params
    assert tr.preset in SCAN_PRESETS and tr.preset != "mixed"
    assert tr.params["preset"] == tr.preset


def test_omega_finite_difference_would_catch_a_wrong_sign() -> None:
    tr = sample_scan("yaw-pitch-rows", np.random.default_rng(2), duration_s=6.0, rows=3)
    fd = angular_velocity(tr.t_us, tr.q)
    wrong = tr.omega * np.array([1.0, 1.0, -1.0])
    assert np.abs(fd - wrong).max() > 10 * np.abs(fd - tr.omega)[1:-1].max()


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("preset,extra", [("yaw-sweep", {}), ("yaw-pitch-rows", {}), ("handheld", NO_WOBBLE),
                                          ("mixed", NO_WOBBLE)])
def test_cruise_speed_matches_drawn_value(preset: str, extra: dict, seed: int) -> None:
    tr = sample_scan(preset, np.random.default_rng(seed), **extra)
    v = tr.params["speed_dps"]
    assert 10.0 <= v <= 30.0
    m = _cruise_mask(tr)
    assert m.sum() > 1000
    speed = np.degrees(np.linalg.norm(angular_velocity(tr.t_us, tr.q)[m], axis=1))
    assert np.abs(speed / v - 1).max() < 0.01
    # starts and ends at rest, reaches the speed smoothly
    assert np.linalg.norm(tr.omega[0]) < 1e-9 and np.linalg.norm(tr.omega[-1]) < 1e-6
    if tr.preset != "yaw-pitch-rows":  # rows also move in pitch between rows
        assert tr.max_speed_dps == pytest.approx(v, rel=0.01)


def test_yaw_sweep_turns_once_with_smooth_ramps() -> None:
    tr = sample_scan("yaw-sweep", np.random.default_rng(3))
    p = tr.params
    assert p["yaw_extent_deg"] == 360.0
    assert float(quat_angle(tr.q[0], tr.q[-1])) < 1e-6  # a full turn comes back
    dt = np.diff(tr.t_us) * 1e-6
    yaw_turned = np.degrees(np.sum(0.5 * (tr.omega[1:, 1] + tr.omega[:-1, 1]) * dt))
    assert abs(abs(yaw_turned) - 360.0) < 0.01
    assert np.sign(yaw_turned) == p["direction"]
    acc = np.linalg.norm(np.diff(tr.omega, axis=0), axis=1) / dt
    max_acc = math.pi * math.radians(p["speed_dps"]) / (2 * p["ramp_s"])
    assert acc.max() < 1.01 * max_acc  # raised-cosine ramp: bounded, continuous acceleration
    assert np.abs(np.diff(acc)).max() < 0.01 * max_acc
    pitch = _pitch_deg(tr)
    assert np.allclose(pitch, p["pitch_deg"], atol=1e-9) and -10 <= p["pitch_deg"] <= 10


def test_ranges_are_respected_and_seeds_reproduce() -> None:
    speeds, pitches = [], []
    for seed in range(40):
        tr = sample_scan("yaw-sweep", np.random.default_rng(seed), duration_s=1.0)
        speeds.append(tr.params["speed_dps"])
        pitches.append(tr.params["pitch_deg"])
    assert min(speeds) >= 10 and max(speeds) <= 30 and np.ptp(speeds) > 10
    assert min(pitches) >= -10 and max(pitches) <= 10 and np.ptp(pitches) > 8
    a = sample_scan("handheld", np.random.default_rng(9), duration_s=1.0)
    b = sample_scan("handheld", np.random.default_rng(9), duration_s=1.0)
    c = sample_scan("handheld", np.random.default_rng(10), duration_s=1.0)
    assert np.array_equal(a.q, b.q) and a.params == b.params
    assert not np.allclose(a.q, c.q)


def test_overrides() -> None:
    rng = np.random.default_rng(0)
    tr = sample_scan("yaw-sweep", rng, duration_s=1.0, speed_dps=20, pitch_deg=(5, 5), rate_hz=2000)
    assert tr.duration_us == 1_000_000 and np.diff(tr.t_us).max() == 500
    assert tr.params["speed_dps"] == 20 and tr.params["pitch_deg"] == 5
    assert tr.params["yaw_extent_deg"] == pytest.approx(20 * (1.0 - tr.params["ramp_s"]))
    tr = sample_scan("yaw-sweep", rng, yaw_extent_deg=(20, 20), speed_dps=(20, 20), ramp_s="0.25,0.25")
    assert tr.duration_us == 1_250_000
    tr = sample_scan("yaw-sweep", rng, duration_s="1.5", speed_dps="12")  # strings, as from the CLI
    assert tr.duration_us == 1_500_000 and tr.params["speed_dps"] == 12
    with pytest.raises(UnknownNameError, match="speed_dps"):
        sample_scan("yaw-sweep", rng, sped_dps=20)
    with pytest.raises(PanoScanError, match="low <= high"):
        sample_scan("yaw-sweep", rng, speed_dps=(30, 10))
    with pytest.raises(PanoScanError, match="speed_dps must be > 0"):
        sample_scan("yaw-sweep", rng, speed_dps=0)
    with pytest.raises(PanoScanError, match="1000"):
        sample_scan("yaw-sweep", rng, rate_hz=500)
    with pytest.raises(PanoScanError, match="Generator"):
        sample_scan("yaw-sweep", 3)  # type: ignore[arg-type]


def _band(cam: Camera, pitch_deg: float) -> tuple[float, float]:
    """Latitude range (rad) of everything the camera sees at this pitch (any yaw)."""
    w, h = cam.width, cam.height
    s = np.linspace(0, 1, 2001)
    pts = np.concatenate([np.stack([-0.5 + s * w, np.full_like(s, -0.5)], -1),
                          np.stack([-0.5 + s * w, np.full_like(s, h - 0.5)], -1),
                          np.stack([np.full_like(s, -0.5), -0.5 + s * h], -1),
                          np.stack([np.full_like(s, w - 0.5), -0.5 + s * h], -1)])
    b = cam.unproject(pts)
    p = math.radians(pitch_deg)
    y = math.cos(p) * b[:, 1] - math.sin(p) * b[:, 2]  # R_x(pitch) b, y component
    lat = np.arcsin(y)
    return float(lat.min()), float(lat.max())


@pytest.mark.parametrize("pitch", [8.0, -3.0])
def test_yaw_sweep_covers_the_expected_latitude_band(pitch: float) -> None:
    H, W = 64, 128
    cam = Camera.pinhole(64, 48, 70.0)
    tr = sample_scan("yaw-sweep", np.random.default_rng(4), pitch_deg=pitch, speed_dps=30)
    m = coverage_mask(cam, quat_to_matrix(tr.q), H, W).astype(bool)
    lat0, lat1 = _band(cam, pitch)
    rows = ((np.arange(H) + 0.5) / H - 0.5) * math.pi
    px = math.pi / H
    inside = (rows > lat0 + px) & (rows < lat1 - px)
    outside = (rows < lat0 - px) | (rows > lat1 + px)
    assert inside.sum() >= 15
    assert m[inside].all()  # every longitude of the band
    assert not m[outside].any()
    centre = (lat0 + lat1) / 2
    assert math.degrees(centre) == pytest.approx(-pitch, abs=1.5)  # pitch up moves the band up (v smaller)


def test_partial_yaw_sweep_covers_its_longitudes() -> None:
    H, W = 64, 128
    cam = Camera.pinhole(64, 48, 70.0)
    tr = sample_scan("yaw-sweep", np.random.default_rng(1), yaw_extent_deg=90, pitch_deg=0, yaw_start_deg=0,
                     reverse_prob=0.0)
    m = coverage_mask(cam, quat_to_matrix(tr.q), H, W).astype(bool)
    seen_cols = m[H // 2]
    assert seen_cols.sum() == pytest.approx((90 + 70) / 360 * W, abs=2)
    phi = ((np.arange(W) + 0.5) / W - 0.5) * 360.0  # yaw 0 -> 90 deg with +-35 deg of view
    step = 360.0 / W
    assert seen_cols[(phi > -35 + step) & (phi < 125 - step)].all()
    assert not seen_cols[(phi < -35 - step) | (phi > 125 + step)].any()


def test_rows_visit_their_pitches_and_alternate() -> None:
    tr = sample_scan("yaw-pitch-rows", np.random.default_rng(6), rows=3, speed_dps=30)
    p = tr.params
    assert p["rows"] == 3 and 40 <= p["pitch_span_deg"] <= 50
    rp = p["row_pitch_deg"]
    assert max(rp) - min(rp) == pytest.approx(p["pitch_span_deg"])
    pitch = _pitch_deg(tr)
    t = tr.t_us * 1e-6
    yaw_rate = tr.omega[:, 1]
    signs = []
    for i, (a, b) in enumerate(p["cruise_intervals_s"]):
        sel = (t > a) & (t < b)
        assert np.allclose(pitch[sel], rp[i], atol=1e-6)
        signs.append(np.sign(yaw_rate[sel].mean()))
    assert signs[0] == -signs[1] == signs[2]
    # pitch moves are smooth: continuous rate, bounded by the drawn turn speed
    assert np.abs(np.diff(pitch)).max() < 0.05  # deg per ms
    pr = np.abs(np.gradient(pitch, t))
    assert pr.max() <= p["turn_speed_dps"] * 1.01 + 0.5
    cover = [p["pitch_center_deg"] - p["pitch_span_deg"] / 2, p["pitch_center_deg"] + p["pitch_span_deg"] / 2]
    assert -31 < cover[0] < -14 and 14 < cover[1] < 31


def test_handheld_wobble_is_smooth_and_band_limited() -> None:
    tr = sample_scan("handheld", np.random.default_rng(8), duration_s=20.0)
    wob = tr.params["wobble"]
    assert set(wob) == {"yaw", "pitch", "roll"} and all(2 <= len(v) <= 4 for v in wob.values())
    t = tr.t_us * 1e-6
    pitch = _pitch_deg(tr) - tr.params["pitch_deg"]
    bound = sum(a for _, a, _ in wob["pitch"])
    assert 0.05 < np.abs(pitch).max() <= bound + 1e-6
    # spectrum: all power between 0.2 and 3 Hz (Hann window to limit leakage)
    win = np.hanning(len(t))
    spec = np.abs(np.fft.rfft((pitch - pitch.mean()) * win)) ** 2
    freqs = np.fft.rfftfreq(len(t), d=1e-3)
    band = (freqs >= 0.1) & (freqs <= 3.3)
    assert spec[band].sum() > 0.99 * spec.sum()
    # roll is present too: the image's horizontal axis tilts
    right = quat_to_matrix(tr.q)[:, :, 0]
    assert np.degrees(np.abs(np.arcsin(right[:, 1])).max()) > 0.05
    fd = angular_velocity(tr.t_us, tr.q)
    assert np.abs(fd - tr.omega)[1:-1].max() < 2e-3 * np.abs(tr.omega).max()


def test_mixed_draws_with_weights_and_forwards_overrides() -> None:
    kinds = [sample_scan("mixed", np.random.default_rng(s), duration_s=1.0).preset for s in range(200)]
    frac = {k: kinds.count(k) / len(kinds) for k in ("yaw-sweep", "yaw-pitch-rows", "handheld")}
    assert 0.6 < frac["yaw-sweep"] < 0.8 and 0.1 < frac["yaw-pitch-rows"] < 0.3 and 0.03 < frac["handheld"] < 0.18
    tr = sample_scan("mixed", np.random.default_rng(0), weights=(0, 1, 0), rows=4, duration_s=8.0)
    assert tr.preset == "yaw-pitch-rows" and tr.params["rows"] == 4 and tr.params["mixed"]["weights"] == [0, 1, 0]
    tr = sample_scan("mixed", np.random.default_rng(0), weights=(1, 0, 0), rows=4, duration_s=1.0)
    assert tr.preset == "yaw-sweep"
    with pytest.raises(UnknownNameError):
        sample_scan("mixed", np.random.default_rng(0), rowz=4)
    with pytest.raises(PanoScanError, match="weights"):
        sample_scan("mixed", np.random.default_rng(0), weights=(0, 0, 0))


def test_trajectory_methods_and_validation() -> None:
    tr = sample_scan("yaw-sweep", np.random.default_rng(0), duration_s=1.0)
    R = tr.rotations(tr.t_us[:5])
    assert R.shape == (5, 3, 3) and np.allclose(R, quat_to_matrix(tr.q[:5]))
    mid = tr.quats(np.array([500.0]))
    assert float(quat_angle(mid[0], tr.q[0])) > 0 and float(quat_angle(mid[0], tr.q[1])) > 0
    assert not tr.q.flags.writeable
    with pytest.raises(PanoScanError, match="increasing"):
        Trajectory(np.array([0, 0]), tr.q[:2], tr.omega[:2])
    with pytest.raises(PanoScanError, match="q \\[N, 4\\]"):
        Trajectory(tr.t_us, tr.q[:, :3], tr.omega)


def test_long_scan_is_sampled_at_1khz() -> None:
    # speed is measured by tests/perf, not asserted here
    tr = sample_scan("yaw-pitch-rows", np.random.default_rng(0), rows=3, speed_dps=10)
    assert len(tr.t_us) > 100_000
    assert np.all((np.diff(tr.t_us) > 0) & (np.diff(tr.t_us) <= 1000))  # >= 1 kHz, the end sample included


def test_trajectory_angles_recover_the_drawn_pitch_and_yaw():
    from panoscan.trajectories import trajectory_angles

    tr = sample_scan("yaw-sweep", np.random.default_rng(3), pitch_deg=(7.5, 7.5), yaw_start_deg=(30.0, 30.0),
                     duration_s=2.0)
    ang = trajectory_angles(tr.q)
    np.testing.assert_allclose(ang["pitch"], 7.5, atol=1e-9)
    np.testing.assert_allclose(ang["roll"], 0.0, atol=1e-9)
    assert abs(ang["yaw"][0] - 30.0) < 1e-9
    assert abs(abs(ang["yaw"][-1] - ang["yaw"][0]) - tr.params["yaw_extent_deg"]) < 1e-6
