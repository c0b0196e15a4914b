"""The pixel model against its mathematics: the ideal preset, thresholds, refractory period, filter."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from panoscan.events import EVENT_DTYPE, check_events
from simulator import EventSimulator, SimulatorConfig, simulate
from tests.simulator.conftest import moving_scene

IDEAL = SimulatorConfig.preset("ideal")
C = IDEAL.pos_threshold


def _per_pixel(ev: np.ndarray, w: int) -> dict[int, np.ndarray]:
    pix = ev["y"].astype(np.int64) * w + ev["x"]
    return {int(p): ev[pix == p] for p in np.unique(pix)}


def test_ideal_log_ramp_gives_floor_st_over_c_events_at_kc_over_s():
    # one slope per pixel, both signs, chosen so that s T / C is never near an integer
    slopes = np.array([[2.3, -1.7, 4.1, -3.3], [0.9, -0.5, 6.5, -5.1]])
    h, w = slopes.shape
    t_us = np.arange(0, 1_000_001, 10_000, dtype=np.int64)  # 101 frames over T = 1 s
    tt = t_us * 1e-6
    frames = (0.3 * np.exp(slopes[None] * tt[:, None, None])).astype(np.float32)
    ev = simulate(frames, t_us, IDEAL)
    assert ev.dtype == EVENT_DTYPE
    check_events(ev, w, h)
    per = _per_pixel(ev, w)
    for y in range(h):
        for x in range(w):
            s = slopes[y, x]
            n = math.floor(abs(s) * 1.0 / C)
            got = per.get(y * w + x, np.zeros(0, EVENT_DTYPE))
            assert len(got) == n, (y, x, s)
            assert np.all(got["p"] == np.sign(s))
            expect = np.arange(1, n + 1) * C / abs(s) * 1e6
            assert np.abs(got["t"] - expect).max() <= 1.0, (y, x)


@pytest.mark.parametrize("n", [1, 3, 7])
@pytest.mark.parametrize("sign", [1, -1])
def test_ideal_log_step_of_n_thresholds_gives_n_events(n, sign):
    base = np.full((3, 5), 0.2, np.float32)
    step = base * np.float32(math.exp(sign * (n + 0.5) * C))
    frames = np.stack([base, base, step, step])
    ev = simulate(frames, np.array([0, 1000, 2000, 3000]), IDEAL)
    assert len(ev) == n * base.size
    assert np.all(ev["p"] == sign)
    assert np.all((ev["t"] > 1000) & (ev["t"] <= 2000))  # all inside the interval of the step


@pytest.mark.parametrize("preset", ["ideal", "clean"])
def test_static_scene_gives_no_events(preset, rng):
    frame = (rng.random((12, 16)) * 0.9 + 0.05).astype(np.float32)
    frames = np.repeat(frame[None], 50, axis=0)
    ev = simulate(frames, np.arange(50) * 1000, SimulatorConfig.preset(preset), seed=3)
    assert len(ev) == 0


def test_events_sorted_by_t_then_pixel(rng):
    frames, t = moving_scene(rng)
    ev = simulate(frames, t, SimulatorConfig.preset("noisy"), seed=1)
    assert len(ev) > 1000
    check_events(ev, 32, 24)
    key = ev["t"] * (32 * 24) + ev["y"].astype(np.int64) * 32 + ev["x"]
    assert np.all(np.diff(key) >= 0)


def test_per_pixel_thresholds_match_config():
    cfg = dataclasses.replace(IDEAL, pos_threshold=0.25, neg_threshold=0.15, threshold_sigma=0.03)
    sim = EventSimulator(120, 100, cfg, seed=5)
    cp, cn = sim.pos_thresholds, sim.neg_thresholds
    assert abs(cp.mean() - 0.25) < 0.002 and abs(cn.mean() - 0.15) < 0.002
    assert abs(cp.std() - 0.03) < 0.003 and abs(cn.std() - 0.03) < 0.003
    assert np.corrcoef(cp.ravel(), cn.ravel())[0, 1] < 0.05  # drawn independently
    # the clamp at threshold_min
    wide = EventSimulator(60, 50, dataclasses.replace(cfg, pos_threshold=0.02, threshold_sigma=0.05), seed=5)
    assert wide.pos_thresholds.min() == pytest.approx(0.01)
    # a different seed gives a different pattern, the same seed the same
    assert not np.array_equal(EventSimulator(120, 100, cfg, seed=6).pos_thresholds, cp)
    assert np.array_equal(EventSimulator(120, 100, cfg, seed=5).pos_thresholds, cp)


def test_events_follow_each_pixels_own_threshold():
    cfg = dataclasses.replace(IDEAL, threshold_sigma=0.04)
    h, w = 6, 10
    sim = EventSimulator(w, h, cfg, seed=11)
    t_us = np.arange(0, 500_001, 5_000, dtype=np.int64)
    s = 3.0
    frames = (0.2 * np.exp(s * t_us * 1e-6))[:, None, None] * np.ones((1, h, w))
    ev = sim.feed(frames.astype(np.float32), t_us)
    counts = np.bincount(ev["y"].astype(np.int64) * w + ev["x"], minlength=h * w).reshape(h, w)
    expect = np.floor(s * 0.5 / sim.pos_thresholds.astype(np.float64))
    assert np.array_equal(counts, expect)


def test_random_initial_reference_spreads_first_events():
    h, w = 20, 20
    t_us = np.arange(0, 200_001, 1000, dtype=np.int64)
    frames = (0.2 * np.exp(2.0 * t_us * 1e-6))[:, None, None] * np.ones((1, h, w), np.float32)
    base = dataclasses.replace(IDEAL, threshold_sigma=0.0)
    ev_sync = simulate(frames, t_us, base)
    ev_rand = simulate(frames, t_us, dataclasses.replace(base, random_initial_reference=True), seed=2)
    first = lambda ev: np.array([g["t"].min() for g in _per_pixel(ev, w).values()])  # noqa: E731
    assert np.unique(first(ev_sync)).size == 1  # every pixel fires first at t = C / s
    assert first(ev_sync)[0] == pytest.approx(C / 2.0 * 1e6, abs=1)
    fr = first(ev_rand)
    assert np.unique(fr).size > 100 and fr.min() < 0.2 * C / 2.0 * 1e6  # phases spread over [0, C)


def test_refractory_period_is_respected_and_suppresses_events(rng):
    frames, t = moving_scene(rng, n=60, dt_us=500)
    frames = frames ** 3  # strong contrast: several events per pixel and frame
    base = dataclasses.replace(SimulatorConfig.preset("clean"), refractory_us=0.0)
    ev0 = simulate(frames, t, base, seed=4)
    ev1 = simulate(frames, t, dataclasses.replace(base, refractory_us=1000.0), seed=4)
    assert len(ev1) < 0.7 * len(ev0)
    gaps0 = min(np.diff(g["t"]).min() for g in _per_pixel(ev0, 32).values() if len(g) > 1)
    assert gaps0 < 1000  # without it, pixels do fire faster
    for g in _per_pixel(ev1, 32).values():
        if len(g) > 1:
            assert np.diff(g["t"]).min() >= 999  # (times are rounded to the microsecond)


def test_lowpass_step_response_follows_first_order_filter():
    # above white the bandwidth is constant: L(t) = L0 + D (1 - exp(-t / tau)) after a step of D = 1.1
    cfg = dataclasses.replace(IDEAL, cutoff_hz=10.0)
    tau = 1.0 / (2 * math.pi * 10.0)
    t_us = np.arange(0, 100_001, 100, dtype=np.int64)  # 10 kHz frames, the step inside the first 0.1 ms
    f = np.full((2, 2), 2.0, np.float32)
    frames = np.stack([f] + [f * np.float32(math.exp(1.1))] * (len(t_us) - 1))
    ev = simulate(frames, t_us, cfg)
    g = ev[(ev["x"] == 0) & (ev["y"] == 0)]
    k = np.arange(1, len(g) + 1)
    assert len(g) == 5  # floor(1.1 / 0.2), all within 100 ms = 6.3 tau
    expect = 50.0 - tau * np.log(1 - k * C / 1.1) * 1e6  # the step is a ramp over the first 100 us: +50 us
    assert np.abs(g["t"] - expect).max() < 60.0
    # no filter: all 5 events in the first interval
    ev_nf = simulate(frames, t_us, IDEAL)
    assert np.all(ev_nf["t"] <= 100) and len(ev_nf) == 5 * 4


def test_filter_substeps_follow_intensity_dependent_bandwidth():
    # a dim pixel has a lower bandwidth: same log step, later events
    cfg = dataclasses.replace(SimulatorConfig.preset("clean"), threshold_sigma=0.0, cutoff_hz=200.0,
                              random_initial_reference=False, lin_log_threshold=0.001)
    t_us = np.arange(0, 200_001, 5000, dtype=np.int64)  # 5 ms steps >> tau at white: sub-steps
    lo = np.array([[0.02, 1.0]], np.float32)
    frames = np.stack([lo] + [lo * np.float32(math.exp(0.5))] * (len(t_us) - 1))
    ev = simulate(frames, t_us, cfg)
    dim, bright = ev[ev["x"] == 0], ev[ev["x"] == 1]
    assert len(dim) == len(bright) == 2
    assert np.all(dim["t"] > bright["t"])


def _fine_filter(i0: np.ndarray, i1: np.ndarray, l0: np.ndarray, knee: float, a_max: float, n: int = 4096):
    """The photoreceptor filter over one interval in ``n`` sub-steps (the reference: a converged integration)."""
    ll = lambda i: np.where(i >= knee, np.log(np.maximum(i, 1e-30)), math.log(knee) + (i - knee) / knee)  # noqa: E731
    x0, x1 = ll(i0), ll(i1)
    lv, xa = l0, x0
    for j in range(n):
        xb = x0 + (x1 - x0) * (j + 1) / n
        a = a_max / n * np.minimum(1.0, (i0 + (i1 - i0) * (j + 0.5) / n + knee) / (1.0 + knee))
        e = np.exp(-a)
        lv = xb - (xb - xa) * (1 - e) / a + (lv - xa) * e
        xa = xb
    return lv


def test_quiet_pixels_take_one_step_only_within_the_tolerance():
    """Quiet pixels' filter against a converged integration, on intensities changing by e^N(0, 0.4) a frame.

    Two intervals (the second starts with the filter's lag), no events (huge thresholds): every pixel is
    quiet. With the tolerance, those whose one-step error bound exceeds it take their sub-steps, and the
    error stays near the tolerance; one step everywhere is far off, sub-steps everywhere far better.
    """
    rng = np.random.default_rng(0)
    w = 2000
    knee, cutoff, dt = 0.078, 383.0, 3570
    i0 = np.exp(rng.uniform(-4.0, 0.5, w)).astype(np.float32)
    i1 = (i0 * np.exp(rng.normal(0.0, 0.4, w))).astype(np.float32)
    i2 = (i1 * np.exp(rng.normal(0.0, 0.4, w))).astype(np.float32)
    a_max = dt * 1e-6 * 2 * math.pi * cutoff
    f64 = [v.astype(np.float64) for v in (i0, i1, i2)]
    x0 = np.where(f64[0] >= knee, np.log(f64[0]), math.log(knee) + (f64[0] - knee) / knee)
    ref = _fine_filter(f64[1], f64[2], _fine_filter(f64[0], f64[1], x0, knee, a_max), knee, a_max)
    tol = 1e-3
    errors = {}
    for quiet_tol in (tol, 1e9, 0.0):
        cfg = dataclasses.replace(IDEAL, pos_threshold=50.0, neg_threshold=50.0, cutoff_hz=cutoff,
                                  lin_log_threshold=knee, filter_substep_fraction=1 / 12, max_filter_substeps=64,
                                  filter_quiet_tolerance=quiet_tol)
        sim = EventSimulator(w, 1, cfg, seed=0)
        assert len(sim.feed(np.stack([i0[None], i1[None], i2[None]]), np.array([0, dt, 2 * dt]))) == 0
        errors[quiet_tol] = np.abs(sim.state["lpf"].astype(np.float64) - ref)
    assert errors[tol].max() < 2.5 * tol and errors[tol].mean() < 0.3 * tol
    assert errors[1e9].max() > 20 * tol
    assert errors[0.0].max() < 0.1 * tol
