"""Shared helpers of the simulator tests (tiny sensors, synthetic frames)."""

from __future__ import annotations

import numpy as np
import pytest

from simulator import EventSimulator, SimulatorConfig


@pytest.fixture(scope="session", autouse=True)
def _warm_kernels() -> None:
    """Load (or compile, the first time) the numba kernels once per session."""
    sim = EventSimulator(8, 4, SimulatorConfig.preset("noisy"), seed=0)
    f = np.full((4, 8), 0.5, np.float32)
    sim.feed(np.stack([f, f * 1.5, f]), np.array([0, 1000, 2000]))


def moving_scene(rng: np.random.Generator, n: int = 40, h: int = 24, w: int = 32, dt_us: int = 1000):
    """A random texture sliding 0.7 px per frame (linear interpolation), with its int64 times."""
    tex = np.exp(rng.normal(0.0, 0.8, (h, w + n + 2))) * 0.4
    frames = np.empty((n, h, w), np.float32)
    for k in range(n):
        o = 0.7 * k
        i = int(o)
        f = o - i
        frames[k] = (1 - f) * tex[:, i:i + w] + f * tex[:, i + 1:i + 1 + w]
    return frames, np.arange(n, dtype=np.int64) * dt_us
