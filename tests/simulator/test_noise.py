"""Noise: measured shot and leak rates on static scenes, hot and dead pixels."""

from __future__ import annotations

import dataclasses

import numpy as np

from simulator import EventSimulator, SimulatorConfig
from simulator.core import pixel_params

QUIET = dataclasses.replace(SimulatorConfig.preset("clean"), threshold_sigma=0.03, refractory_us=0.0)
H, W = 48, 64


def _static(level: float, seconds: float, fps: float = 100.0):
    n = int(seconds * fps) + 1
    t = (np.arange(n) * (1e6 / fps)).astype(np.int64)
    return np.full((H, W), level, np.float32), t


def _run(cfg: SimulatorConfig, level: float, seconds: float, seed: int = 0) -> np.ndarray:
    frame, t = _static(level, seconds)
    sim = EventSimulator(W, H, cfg, seed=seed)
    out = [sim.feed(frame, int(tk)) for tk in t]
    return np.concatenate(out)


def test_shot_noise_rate_in_the_dark_matches_config():
    cfg = dataclasses.replace(QUIET, shot_noise_rate_hz=5.0)
    ev = _run(cfg, 0.0, 4.0)
    rate = len(ev) / (H * W * 4.0)
    assert abs(rate - 5.0) < 0.5, rate
    assert 0.45 < np.mean(ev["p"] == 1) < 0.55


def test_shot_noise_rate_falls_with_intensity_as_documented():
    cfg = dataclasses.replace(QUIET, shot_noise_rate_hz=5.0)
    k, f = cfg.lin_log_threshold, cfg.shot_noise_intensity_factor
    s0 = 1 - (1 - f) * k / (1 + k)
    for level in (1.0, 0.3):
        ev = _run(cfg, level, 4.0, seed=1)
        expect = 5.0 * (1 - (1 - f) * min(1.0, (level + k) / (1 + k))) / s0
        rate = len(ev) / (H * W * 4.0)
        assert abs(rate / expect - 1) < 0.1, (level, rate, expect)


def test_shot_noise_is_a_poisson_process():
    cfg = dataclasses.replace(QUIET, shot_noise_rate_hz=20.0, threshold_sigma=0.0)  # equal rates
    ev = _run(cfg, 0.0, 2.0, seed=2)
    counts = np.bincount(ev["y"].astype(np.int64) * W + ev["x"], minlength=H * W)
    assert abs(counts.var() / counts.mean() - 1) < 0.15  # Poisson: variance = mean
    pix = ev[(ev["x"] == 3) & (ev["y"] == 4)]
    assert len(np.unique(pix["t"])) == len(pix)  # its own times, not a shared grid


def test_leak_rate_matches_config():
    cfg = dataclasses.replace(QUIET, leak_rate_hz=1.0, leak_jitter=0.1, leak_rate_spread_decades=0.1,
                              random_initial_reference=True)
    ev = _run(cfg, 0.5, 5.0, seed=3)
    rate = len(ev) / (H * W * 5.0)
    assert abs(rate - 1.0) < 0.1, rate
    assert np.all(ev["p"] == 1)  # the reference drifts down: ON events


def test_leak_rates_are_lognormal_around_the_mean():
    cfg = dataclasses.replace(QUIET, leak_rate_hz=0.5, leak_rate_spread_decades=0.2)
    pp = pixel_params(cfg, 200, 100, seed=1)
    assert abs(pp.leak_rate.mean() / 0.5 - 1) < 0.02
    assert abs(np.log10(pp.leak_rate).std() - 0.2) < 0.01


def test_hot_and_dead_pixels():
    cfg = dataclasses.replace(QUIET, hot_pixel_fraction=0.02, dead_pixel_fraction=0.05, hot_pixel_rate_hz=50.0,
                              shot_noise_rate_hz=0.0)
    sim = EventSimulator(W, H, cfg, seed=4)
    hot, dead = sim.hot_pixels, sim.dead_pixels
    assert abs(hot.mean() - 0.02) < 0.01 and abs(dead.mean() - 0.05) < 0.015 and not (hot & dead).any()
    frame, t = _static(0.5, 2.0)
    ev = np.concatenate([sim.feed(frame, int(tk)) for tk in t])
    fired = np.zeros((H, W), bool)
    fired[ev["y"], ev["x"]] = True
    assert np.array_equal(fired, hot)  # static scene, no shot noise: only the hot pixels fire
    assert abs(len(ev) / (hot.sum() * 2.0) / 50.0 - 1) < 0.1
    # with a moving scene, dead pixels still never fire
    rng = np.random.default_rng(0)
    frames = (rng.random((30, H, W)) * 0.8 + 0.1).astype(np.float32)
    ev2 = sim.feed(frames, t[-1] + 1000 * np.arange(1, 31))
    assert len(ev2) > 1000 and not dead[ev2["y"], ev2["x"]].any()
