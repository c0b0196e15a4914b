"""Configuration of the DVS pixel model: one frozen dataclass, its presets, and per-scene randomisation.

Units used everywhere in the simulator:

- **Intensity**: the frames are linear luminance. They are multiplied by ``intensity_scale`` to give
  *sensor units*, in which ``1.0`` is the sensor's "white": the level at which the photoreceptor reaches
  its full bandwidth ``cutoff_hz`` and the shot-noise rate has fallen to ``shot_noise_intensity_factor``
  of its dark value. Renderers produce relative luminance with white near 1, so the default scale is 1;
  for HDR sources pass ``1 / Y_white``. (This mirrors v2e, whose 0-255 DN inputs map to sensor units as
  ``DN / 255``.)
- **Log intensity and thresholds**: natural log units (a threshold of 0.2 is a 22 % change in intensity).
- **Time**: int64 microseconds at the API, float64 seconds inside the maths.

The conversion from intensity to the photoreceptor signal is *lin-log*: ``log(I)`` above the knee
``lin_log_threshold`` (sensor units) and the tangent line ``log(k) + (I - k) / k`` below it, so the curve is
continuous with a continuous slope and monotonic in any unit. (v2e uses the chord ``I * log(k) / k`` in
0-255 DN units instead; the two agree above the knee.) ``lin_log_threshold = 0`` means a pure log, with
intensities floored at 1e-6 (a 120 dB range).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError, unknown_name

__all__ = ["SimulatorConfig", "RandomizationRanges", "PRESET_NAMES", "LOG_FLOOR"]

#: Intensities (sensor units) are floored here before a pure log (``lin_log_threshold == 0``): 120 dB.
LOG_FLOOR = 1e-6

#: Allowed ranges of the numeric fields: (low, high, low inclusive, high inclusive).
_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "pos_threshold": (0.0, math.inf, False, False),
    "neg_threshold": (0.0, math.inf, False, False),
    "threshold_sigma": (0.0, math.inf, True, False),
    "threshold_min": (0.0, math.inf, False, False),
    "cutoff_hz": (0.0, math.inf, True, False),
    "filter_substep_fraction": (0.0, math.inf, False, False),
    "filter_quiet_tolerance": (0.0, math.inf, True, False),
    "max_filter_substeps": (1, 1 << 16, True, True),
    "leak_rate_hz": (0.0, math.inf, True, False),
    "leak_jitter": (0.0, math.inf, True, False),
    "leak_rate_spread_decades": (0.0, math.inf, True, False),
    "shot_noise_rate_hz": (0.0, math.inf, True, False),
    "shot_noise_intensity_factor": (0.0, math.inf, True, False),
    "refractory_us": (0.0, math.inf, True, False),
    "lin_log_threshold": (0.0, math.inf, True, False),
    "intensity_scale": (0.0, math.inf, False, False),
    "hot_pixel_fraction": (0.0, 1.0, True, True),
    "hot_pixel_threshold": (0.0, math.inf, False, False),
    "hot_pixel_rate_hz": (0.0, math.inf, True, False),
    "dead_pixel_fraction": (0.0, 1.0, True, True),
}


def _range_text(lo: float, hi: float, lo_inc: bool, hi_inc: bool) -> str:
    if hi == math.inf:
        return f"{'>=' if lo_inc else '>'} {lo:g}"
    return f"in {'[' if lo_inc else '('}{lo:g}, {hi:g}{']' if hi_inc else ')'}"


def _check_field(owner: str, name: str, value: Any, rng: tuple[float, float, bool, bool]) -> None:
    lo, hi, lo_inc, hi_inc = rng
    allowed = _range_text(lo, hi, lo_inc, hi_inc)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PanoScanError(f"{owner}.{name} must be a number {allowed}, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise PanoScanError(f"{owner}.{name} must be a finite number {allowed}, got {value!r}")
    ok_lo = v >= lo if lo_inc else v > lo
    ok_hi = v <= hi if hi_inc else v < hi
    if not (ok_lo and ok_hi):
        raise PanoScanError(f"{owner}.{name} must be {allowed}, got {value!r}")


@dataclass(frozen=True)
class SimulatorConfig:
    """Parameters of the DVS pixel model (change fields with :func:`dataclasses.replace`).

    The defaults are v2e's command-line defaults (REFERENCES.md section 3); :meth:`preset` gives the named
    sets and :meth:`randomized` draws one scene's set.

    Attributes:
        pos_threshold: nominal ON contrast threshold C+ (log units).
        neg_threshold: nominal OFF contrast threshold C- (log units).
        threshold_sigma: standard deviation of the per-pixel thresholds, each drawn once from
            N(C, sigma) and clamped at ``threshold_min`` (fixed-pattern mismatch).
        threshold_min: lower clamp of the per-pixel thresholds (v2e: 0.01).
        cutoff_hz: photoreceptor 3 dB bandwidth at and above white (sensor unit 1.0); below white it falls
            in proportion to ``(I + k) / (1 + k)`` with k = ``lin_log_threshold`` (v2e's intensity-dependent
            bandwidth). 0 disables the low-pass filter.
        filter_substep_fraction: a frame interval longer than this fraction of the pixel's time constant is
            split into equal sub-steps (v2e keeps steps below tau/3), so tau follows the intensity inside it
            and the signal's course through the interval, which times the events, is resolved.
        max_filter_substeps: cap on those sub-steps (the exponential update is exact for a constant tau,
            so beyond a few sub-steps the remaining error is negligible and only costs time: against 64
            sub-steps, 4 and 8 both change 0.05-0.08 % of the per-pixel event counts; tests/perf/perf_substeps.py).
        filter_quiet_tolerance: a pixel that cannot fire in an interval (the range its signal cannot leave
            is inside its threshold band) needs only its signal at the interval's end: it advances in one
            step where that step's first-order error bound (change of the exponent x change of the input /
            (12 + 2 a^2), log units) is within this tolerance, instead of its sub-steps. 0: never (every
            pixel takes its sub-steps: the previous model exactly, ~5x slower). Against a fine reference
            (tests/perf/perf_substeps.py) 1e-3 and 1e-2 time the events as 0 does.
        leak_rate_hz: mean rate of leak ON events: the reference drifts down by C+ every 1/rate seconds.
        leak_jitter: spread of each leak interval: at every event of a pixel its drift speed is redrawn as
            ``rate * C+ / m`` with m log-normal of mean 1 and this log standard deviation.
        leak_rate_spread_decades: per-pixel leak rates are log-normal around ``leak_rate_hz`` with this
            standard deviation in decades, normalised so the sensor mean is ``leak_rate_hz``.
        shot_noise_rate_hz: mean shot-noise event rate of a pixel in the dark (sensor intensity 0); see
            ``shot_noise_intensity_factor`` for the intensity law.
        shot_noise_intensity_factor: the shot-noise rate at intensity I is
            ``shot_noise_rate_hz * s(I) / s(0)`` with ``s(I) = 1 - (1 - f) * min(1, (I + k) / (1 + k))``, so at
            and above white it is f / s(0) times the dark rate (v2e's law, with f = 0.25).
        refractory_us: refractory period: after an event a pixel is blind for this long, then its reference is
            set to the photoreceptor signal at the end of the period (IEBCS). 0 means none; then the reference
            moves by exactly one threshold per event.
        random_initial_reference: start each pixel's reference at ``L0 - u * C+`` with u uniform in [0, 1)
            (a random phase of the leak cycle, so first events are not synchronous); False: at the first
            frame exactly (v2e).
        lin_log_threshold: the lin-log knee in sensor units (v2e: 20 DN of 255); 0 means pure log.
        intensity_scale: multiplies the input frames to give sensor units (1.0 = white).
        hot_pixel_fraction: fraction of pixels that are hot: threshold ``hot_pixel_threshold`` and an
            intensity-independent noise rate ``hot_pixel_rate_hz``.
        hot_pixel_threshold: the contrast threshold of a hot pixel (Prophesee: 1e-3).
        hot_pixel_rate_hz: the noise event rate of a hot pixel.
        dead_pixel_fraction: fraction of pixels that never fire (no signal, no noise).
    """

    pos_threshold: float = 0.2
    neg_threshold: float = 0.2
    threshold_sigma: float = 0.03
    threshold_min: float = 0.01
    cutoff_hz: float = 300.0
    filter_substep_fraction: float = 1.0 / 3.0
    filter_quiet_tolerance: float = 1e-3
    max_filter_substeps: int = 4
    leak_rate_hz: float = 0.01
    leak_jitter: float = 0.1
    leak_rate_spread_decades: float = 0.1
    shot_noise_rate_hz: float = 0.001
    shot_noise_intensity_factor: float = 0.25
    refractory_us: float = 500.0
    random_initial_reference: bool = True
    lin_log_threshold: float = 20.0 / 255.0
    intensity_scale: float = 1.0
    hot_pixel_fraction: float = 0.0
    hot_pixel_threshold: float = 1e-3
    hot_pixel_rate_hz: float = 100.0
    dead_pixel_fraction: float = 0.0

    def __post_init__(self) -> None:
        for name, rng in _RANGES.items():
            _check_field("SimulatorConfig", name, getattr(self, name), rng)
        if not float(self.max_filter_substeps).is_integer():
            raise PanoScanError(f"SimulatorConfig.max_filter_substeps must be an integer >= 1, "
                                f"got {self.max_filter_substeps!r}")
        if not isinstance(self.random_initial_reference, (bool, np.bool_)):
            raise PanoScanError(f"SimulatorConfig.random_initial_reference must be true or false, "
                                f"got {self.random_initial_reference!r}")
        if self.hot_pixel_fraction + self.dead_pixel_fraction > 1.0:
            raise PanoScanError(f"SimulatorConfig.hot_pixel_fraction + dead_pixel_fraction must be <= 1, got "
                                f"{self.hot_pixel_fraction} + {self.dead_pixel_fraction}")

    @classmethod
    def presets(cls) -> tuple[str, ...]:
        """The preset names."""
        return tuple(_PRESETS)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> SimulatorConfig:
        """A named parameter set (see :data:`PRESET_NAMES` and the module notes), optionally with overrides.

        Raises:
            UnknownNameError: ``name`` is not a preset.
            PanoScanError: an override is not a field or has a bad value.
        """
        if name not in _PRESETS:
            raise unknown_name("simulator preset", name, list(_PRESETS))
        fields = {f.name for f in dataclasses.fields(cls)}
        for key in overrides:
            if key not in fields:
                raise unknown_name("SimulatorConfig field", key, sorted(fields))
        return cls(**{**_PRESETS[name], **overrides})

    @classmethod
    def randomized(cls, rng: np.random.Generator, ranges: RandomizationRanges | None = None,
                   base: SimulatorConfig | None = None) -> SimulatorConfig:
        """Draw one scene's parameters (threshold diversity and noise) from ``ranges``.

        Args:
            rng: the scene's generator (the draws use it in a fixed order).
            ranges: the ranges to draw from; :class:`RandomizationRanges` defaults when None.
            base: the config whose other fields are kept (``SimulatorConfig()`` when None).
        """
        return (ranges or RandomizationRanges()).draw(rng, base or cls())

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict of the fields."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


#: The presets. ``ideal`` is the mathematical model; ``clean`` and ``noisy`` are v2e's presets
#: (``EventEmulator.set_dvs_params``); ``davis346`` and ``dvxplorer`` are plausible sensor settings (see
#: the notes on each).
_PRESETS: dict[str, dict[str, Any]] = {
    # Pure log, no mismatch, no filter, no noise, no refractory period, reference = the first frame.
    "ideal": dict(pos_threshold=0.2, neg_threshold=0.2, threshold_sigma=0.0, cutoff_hz=0.0, leak_rate_hz=0.0,
                  leak_jitter=0.0, leak_rate_spread_decades=0.0, shot_noise_rate_hz=0.0, refractory_us=0.0,
                  random_initial_reference=False, lin_log_threshold=0.0),
    # v2e "clean": C 0.2, sigma 0.02, no filter, no leak, no shot noise, no refractory period.
    "clean": dict(pos_threshold=0.2, neg_threshold=0.2, threshold_sigma=0.02, cutoff_hz=0.0, leak_rate_hz=0.0,
                  leak_jitter=0.0, leak_rate_spread_decades=0.0, shot_noise_rate_hz=0.0, refractory_us=0.0),
    # v2e "noisy": C 0.2, sigma 0.05, 30 Hz cutoff, 0.1 Hz leak, 5 Hz shot noise, jitter 0.1, 0.1 decades.
    "noisy": dict(pos_threshold=0.2, neg_threshold=0.2, threshold_sigma=0.05, cutoff_hz=30.0, leak_rate_hz=0.1,
                  leak_jitter=0.1, leak_rate_spread_decades=0.1, shot_noise_rate_hz=5.0, refractory_us=0.0),
    # DAVIS346 (iniVation): spec-sheet contrast sensitivity 14.3 % ON / 22.5 % OFF -> ln(1.143), ln(1.225);
    # threshold mismatch ~3 % (v2e's default, DVS128 paper: 2.1 % contrast FPN); photoreceptor bandwidth a
    # few hundred Hz at indoor light (v2e's 300 Hz default); background activity ~0.1 Hz/pixel; refractory
    # period of a few hundred us at default biases. Plausible, not calibrated on a real sensor.
    "davis346": dict(pos_threshold=0.134, neg_threshold=0.203, threshold_sigma=0.03, cutoff_hz=300.0,
                     leak_rate_hz=0.1, leak_jitter=0.1, leak_rate_spread_decades=0.1, shot_noise_rate_hz=0.1,
                     refractory_us=300.0),
    # DVXplorer (iniVation, Samsung Gen3 VGA DVS): higher thresholds and mismatch than the DAVIS346 at
    # default biases (~0.25 log units, as estimated in event-SLAM papers using it), faster front end
    # (500 Hz), shorter refractory period (100 us), more background activity in the dark.
    # Plausible, not calibrated on a real sensor.
    "dvxplorer": dict(pos_threshold=0.25, neg_threshold=0.25, threshold_sigma=0.04, cutoff_hz=500.0,
                      leak_rate_hz=0.05, leak_jitter=0.1, leak_rate_spread_decades=0.1, shot_noise_rate_hz=0.5,
                      refractory_us=100.0),
}

#: Names accepted by :meth:`SimulatorConfig.preset`.
PRESET_NAMES: tuple[str, ...] = tuple(_PRESETS)


def _check_pair(owner: str, name: str, pair: Any, lo: float, hi: float) -> tuple[float, float]:
    if not (isinstance(pair, (tuple, list)) and len(pair) == 2):
        raise PanoScanError(f"{owner}.{name} must be a (low, high) pair, got {pair!r}")
    a, b = (float(v) for v in pair)
    if not (math.isfinite(a) and math.isfinite(b)) or a > b or a < lo or b > hi:
        raise PanoScanError(f"{owner}.{name} must be a (low, high) pair with {lo:g} <= low <= high <= {hi:g}, "
                            f"got {pair!r}")
    return a, b


@dataclass(frozen=True)
class RandomizationRanges:
    """Ranges from which :meth:`SimulatorConfig.randomized` draws one scene's parameters (uniform unless noted).

    Sources (REFERENCES.md section 3): Stoffregen et al. 2020 ("Reducing the sim-to-real gap") draw the
    threshold mean per sequence (0.1 to 1.1) and ``C- = C+ * N(1, 0.1)`` clamped to [0.01, 8]; Prophesee's
    simulator draws per video the per-pixel sigma, cutoff 0-900 Hz, leak 0-1 Hz, shot 0-1 Hz, refractory
    10-1000 us, and in 1 % of videos makes 5e-4 of the pixels hot and 5e-3 dead.

    Attributes:
        pos_threshold: mean C+. Stoffregen's lower end; the upper end is cut at 0.5 because above it a
            short rotational scan leaves too few events for a panorama (their 1.1 targets E2VID robustness).
        neg_ratio_std: C- = C+ * N(1, std), clamped to ``neg_threshold_clamp`` (Stoffregen).
        neg_threshold_clamp: clamp of the drawn C- (Stoffregen).
        threshold_sigma: per-pixel threshold spread: from Prophesee's upper end to v2e's noisy preset.
        cutoff_hz: photoreceptor bandwidth: from v2e's noisy preset (30 Hz) to Prophesee's maximum (900 Hz);
            0 (no filter) is left out, a real pixel always has a finite bandwidth.
        leak_rate_hz: leak event rate (Prophesee).
        shot_noise_rate_hz: shot-noise rate in the dark (Prophesee).
        refractory_us: refractory period (Prophesee).
        hot_dead_probability: probability that a scene has hot and dead pixels (Prophesee: 1 %).
        hot_pixel_fraction: fraction of hot pixels in such a scene (Prophesee).
        dead_pixel_fraction: fraction of dead pixels in such a scene (Prophesee).
    """

    pos_threshold: tuple[float, float] = (0.1, 0.5)
    neg_ratio_std: float = 0.1
    neg_threshold_clamp: tuple[float, float] = (0.01, 8.0)
    threshold_sigma: tuple[float, float] = (0.01, 0.05)
    cutoff_hz: tuple[float, float] = (30.0, 900.0)
    leak_rate_hz: tuple[float, float] = (0.0, 1.0)
    shot_noise_rate_hz: tuple[float, float] = (0.0, 1.0)
    refractory_us: tuple[float, float] = (10.0, 1000.0)
    hot_dead_probability: float = 0.01
    hot_pixel_fraction: float = 5e-4
    dead_pixel_fraction: float = 5e-3

    def __post_init__(self) -> None:
        own = "RandomizationRanges"
        _check_pair(own, "pos_threshold", self.pos_threshold, 1e-9, math.inf)
        if self.pos_threshold[0] <= 0:
            raise PanoScanError(f"{own}.pos_threshold low must be > 0, got {self.pos_threshold!r}")
        _check_pair(own, "neg_threshold_clamp", self.neg_threshold_clamp, 1e-9, math.inf)
        _check_pair(own, "threshold_sigma", self.threshold_sigma, 0.0, math.inf)
        _check_pair(own, "cutoff_hz", self.cutoff_hz, 0.0, math.inf)
        _check_pair(own, "leak_rate_hz", self.leak_rate_hz, 0.0, math.inf)
        _check_pair(own, "shot_noise_rate_hz", self.shot_noise_rate_hz, 0.0, math.inf)
        _check_pair(own, "refractory_us", self.refractory_us, 0.0, math.inf)
        _check_field(own, "neg_ratio_std", self.neg_ratio_std, (0.0, math.inf, True, False))
        for name in ("hot_dead_probability", "hot_pixel_fraction", "dead_pixel_fraction"):
            _check_field(own, name, getattr(self, name), (0.0, 1.0, True, True))

    def draw(self, rng: np.random.Generator, base: SimulatorConfig) -> SimulatorConfig:
        """One scene's config: ``base`` with the randomised fields drawn from ``rng`` (fixed draw order)."""
        c_pos = float(rng.uniform(*self.pos_threshold))
        ratio = float(rng.normal(1.0, self.neg_ratio_std)) if self.neg_ratio_std > 0 else 1.0
        c_neg = float(np.clip(c_pos * ratio, *self.neg_threshold_clamp))
        sigma = float(rng.uniform(*self.threshold_sigma))
        cutoff = float(rng.uniform(*self.cutoff_hz))
        leak = float(rng.uniform(*self.leak_rate_hz))
        shot = float(rng.uniform(*self.shot_noise_rate_hz))
        refr = float(rng.uniform(*self.refractory_us))
        defects = bool(rng.random() < self.hot_dead_probability)
        return dataclasses.replace(
            base, pos_threshold=c_pos, neg_threshold=c_neg, threshold_sigma=sigma, cutoff_hz=cutoff,
            leak_rate_hz=leak, shot_noise_rate_hz=shot, refractory_us=refr,
            hot_pixel_fraction=self.hot_pixel_fraction if defects else 0.0,
            dead_pixel_fraction=self.dead_pixel_fraction if defects else 0.0)
