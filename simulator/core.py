"""Functional core of the simulator: per-pixel parameters, the state arrays and one frame step.

These functions work on flat per-pixel arrays (pixel index ``y * width + x``); :class:`~simulator.engine.
EventSimulator` holds them. The numba kernels themselves are in :mod:`simulator._kernels`.

Random draws:

- at construction, from ``numpy.random.default_rng(SeedSequence([seed, 0x5D5]))`` in a fixed order that
  does not depend on the config: per-pixel normal deviates for C+, C- and the leak rate, a uniform for the
  hot/dead assignment and a uniform for the initial reference phase. The same seed therefore gives the same
  fixed pattern whatever the noise settings;
- while running, from a counter-based hash of (scene key, pixel, per-pixel counter, stream): the
  exponential waiting times and polarities of shot-noise events (counter: the pixel's noise events) and
  the leak jitter (counter: the pixel's events).

Shot noise (rate law): a pixel's events form a Poisson process whose rate over a frame interval is
``shot_noise_rate_hz * w * s(I) / s(0)`` with I interpolated linearly between the frames (sensor units),
``s(I) = 1 - (1 - f) * min(1, (I + k) / (1 + k))`` (v2e's intensity law; f = ``shot_noise_intensity_factor``,
k = ``lin_log_threshold``), and ``w`` a per-pixel weight ``(C+/C+_pix + C-/C-_pix) / 2`` normalised to mean 1
over the normal pixels (v2e: a lower threshold gives more noise). An event is ON with probability
``(C+/C+_pix) / (C+/C+_pix + C-/C-_pix)``. So ``shot_noise_rate_hz`` is exactly the sensor's mean rate in the dark
(I = 0); at and above white the rate is ``f / s(0)`` times that. Like v2e, a noise event resets the pixel's
reference to its current signal. Noise events that fall inside a refractory period are dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from panoscan.errors import PanoScanError
from simulator import _kernels as K
from simulator.config import LOG_FLOOR, SimulatorConfig

__all__ = ["PixelParams", "pixel_params", "param_vector", "scene_key", "new_state", "STATE_FIELDS"]

#: Mutable per-pixel state arrays and their dtypes (see ``_kernels.step_frame``).
STATE_FIELDS: dict[str, np.dtype] = {
    "i_prev": np.dtype(np.float32),      # previous frame, sensor units
    "x_prev": np.dtype(np.float32),      # lin-log of the previous frame (used with the low-pass filter)
    "lpf": np.dtype(np.float32),         # photoreceptor (low-passed) signal at the previous frame
    "ref": np.dtype(np.float32),         # reference level at t_ref; NaN while refractory
    "t_ref": np.dtype(np.float64),       # time (us) at which ref is valid (it drifts with the leak)
    "drift": np.dtype(np.float32),       # reference drift speed from the leak (log units / s)
    "refr_until": np.dtype(np.float64),  # end of the refractory period (us), valid while ref is NaN
    "noise_next": np.dtype(np.float64),  # time (us) of the next shot-noise candidate (inf: none)
    "noise_count": np.dtype(np.uint32),  # shot-noise candidates drawn so far (hash counter)
    "ev_count": np.dtype(np.uint32),     # events emitted so far (hash counter of the leak jitter)
}


@dataclass(frozen=True)
class PixelParams:
    """Fixed per-pixel parameters of one sensor instance (flat arrays of ``width * height``).

    Attributes:
        cpos: ON thresholds.
        cneg: OFF thresholds.
        leak_rate: leak event rates (Hz).
        noise_rate: rate of shot-noise candidates: the pixel's highest rate (Hz; hot pixels: their constant
            rate); a candidate is kept with probability rate(I) / noise_rate.
        p_on: probability that a noise event is ON.
        flags: bit 0 dead, bit 1 hot.
        ref_offset: initial reference phase in [0, 1) (0 when ``random_initial_reference`` is off).
    """

    cpos: np.ndarray
    cneg: np.ndarray
    leak_rate: np.ndarray
    noise_rate: np.ndarray
    p_on: np.ndarray
    flags: np.ndarray
    ref_offset: np.ndarray


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise PanoScanError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def scene_key(seed: int) -> np.uint64:
    """The 64-bit hash key of the run-time random streams for ``seed``."""
    ss = np.random.SeedSequence([_check_seed(seed), 0x0E7E])
    return np.uint64(ss.generate_state(1, np.uint64)[0])


def pixel_params(config: SimulatorConfig, width: int, height: int, seed: int) -> PixelParams:
    """Draw the fixed per-pixel parameters (thresholds, leak rates, noise weights, defects)."""
    npix = int(width) * int(height)
    rng = np.random.default_rng(np.random.SeedSequence([_check_seed(seed), 0x5D5]))
    z_pos = rng.standard_normal(npix)
    z_neg = rng.standard_normal(npix)
    z_leak = rng.standard_normal(npix)
    u_defect = rng.random(npix)
    u_ref = rng.random(npix)

    c = config
    cpos = np.maximum(c.pos_threshold + c.threshold_sigma * z_pos, c.threshold_min)
    cneg = np.maximum(c.neg_threshold + c.threshold_sigma * z_neg, c.threshold_min)
    hot = u_defect < c.hot_pixel_fraction
    dead = (u_defect >= c.hot_pixel_fraction) & (u_defect < c.hot_pixel_fraction + c.dead_pixel_fraction)
    normal = ~(hot | dead)

    sig = c.leak_rate_spread_decades * math.log(10.0)
    leak = c.leak_rate_hz * np.exp(sig * z_leak - 0.5 * sig * sig)
    a = c.pos_threshold / cpos
    b = c.neg_threshold / cneg
    w = 0.5 * (a + b)
    w_mean = float(w[normal].mean()) if normal.any() else 1.0
    f = c.shot_noise_intensity_factor
    s0 = _shot_s0(c)
    noise = c.shot_noise_rate_hz * w / w_mean * max(s0, f) / s0  # the rate's maximum over intensity
    p_on = a / (a + b)

    cpos[hot] = c.hot_pixel_threshold
    cneg[hot] = c.hot_pixel_threshold
    noise[hot] = c.hot_pixel_rate_hz
    p_on[hot] = 0.5
    noise[dead] = 0.0
    leak[dead] = 0.0
    cpos[dead] = np.inf  # a dead pixel's band is never left
    cneg[dead] = np.inf
    flags = np.zeros(npix, np.uint8)
    flags[dead] |= K.FLAG_DEAD
    flags[hot] |= K.FLAG_HOT
    offset = u_ref if c.random_initial_reference else np.zeros(npix)
    return PixelParams(cpos=cpos.astype(np.float32), cneg=cneg.astype(np.float32),
                       leak_rate=leak.astype(np.float32), noise_rate=noise.astype(np.float32),
                       p_on=p_on.astype(np.float32), flags=flags, ref_offset=offset.astype(np.float64))


def _shot_s0(c: SimulatorConfig) -> float:
    """v2e's shot-noise intensity law s(I) at I = 0."""
    k = float(c.lin_log_threshold)
    return 1.0 - (1.0 - c.shot_noise_intensity_factor) * min(1.0, k / (1.0 + k))


def param_vector(config: SimulatorConfig) -> np.ndarray:
    """The float64 parameter vector of the kernels (see ``_kernels.PRM``)."""
    c = config
    k = float(c.lin_log_threshold)
    v = np.zeros(len(K.PRM), np.float64)
    v[K.PRM["scale"]] = c.intensity_scale
    v[K.PRM["knee"]] = k
    v[K.PRM["log_knee"]] = math.log(k) if k > 0 else 0.0
    v[K.PRM["inv_knee"]] = 1.0 / k if k > 0 else 0.0
    v[K.PRM["omega0"]] = 2.0 * math.pi * c.cutoff_hz
    v[K.PRM["substep_frac"]] = c.filter_substep_fraction
    v[K.PRM["quiet_tol"]] = c.filter_quiet_tolerance
    v[K.PRM["max_substeps"]] = c.max_filter_substeps
    v[K.PRM["shot_k"]] = c.shot_noise_intensity_factor
    v[K.PRM["shot_smax"]] = max(_shot_s0(c), c.shot_noise_intensity_factor)
    v[K.PRM["refractory_s"]] = c.refractory_us * 1e-6
    v[K.PRM["leak_jitter"]] = c.leak_jitter
    v[K.PRM["log_floor"]] = math.log(LOG_FLOOR)
    v[K.PRM["leak_on"]] = 1.0 if c.leak_rate_hz > 0 else 0.0
    v[K.PRM["noise_on"]] = 1.0 if (c.shot_noise_rate_hz > 0 or
                                   (c.hot_pixel_fraction > 0 and c.hot_pixel_rate_hz > 0)) else 0.0
    return v


def new_state(npix: int) -> dict[str, np.ndarray]:
    """Zeroed per-pixel state arrays (initialised from the first frame by ``_kernels.init_pixels``)."""
    return {name: np.zeros(npix, dt) for name, dt in STATE_FIELDS.items()}
