"""Scan trajectories: pure camera rotations like a gimbal or a hand scanning a scene.

Every preset composes ``R(t) = R_y(yaw(t)) R_x(pitch(t)) R_z(roll(t))`` (camera-to-world, docs/FORMAT.md frames:
yaw about the world's vertical +y axis, positive turning toward +x, i.e. toward larger panorama u;
pitch about the camera's x axis, positive looking UP; roll about the optical axis) from smooth,
analytic angle profiles, so the world-frame angular velocity is exact:
``omega = yaw' e_y + pitch' R_y e_x + roll' R_y R_x e_z``.

Motion profiles are velocity trapezoids with raised-cosine ramps (continuous acceleration). Presets:

- ``yaw-sweep``: one yaw sweep (a full turn by default) at a drawn speed, ramps at both ends, a constant
  pitch offset, no roll.
- ``yaw-pitch-rows``: k yaw sweeps at pitch offsets spread over about +-25 deg, alternating direction
  (boustrophedon); between rows the pitch moves smoothly while the yaw decelerates and reverses.
- ``handheld``: a yaw sweep plus band-limited wobble on all three axes (a few sinusoids per axis).
- ``mixed``: draws one of the above with weights (mostly yaw sweeps).

Every drawn parameter has a ``(low, high)`` range in the preset's frozen config and is drawn from the
caller's ``np.random.Generator``; ``sample_scan(preset, rng, **overrides)`` sets config fields (a number for a
range field means ``(x, x)``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from panoscan.config import apply_overrides
from panoscan.errors import PanoScanError, unknown_name
from panoscan.geometry.rotations import (
    axis_angle_quat,
    interpolate_quats,
    quat_multiply,
    quat_to_matrix,
)

__all__ = ["Trajectory", "SCAN_PRESETS", "YawSweepConfig", "YawPitchRowsConfig", "HandheldConfig", "MixedConfig",
           "scan_config", "sample_scan", "trajectory_from_angles", "trajectory_angles"]

Range = tuple[float, float]


# ------------------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class YawSweepConfig:
    """One yaw sweep.

    Attributes:
        duration_s: total duration; None = set by the extent, speed and ramps (then the extent is derived).
        yaw_extent_deg: yaw turned over the whole sweep (ramps included).
        speed_dps: cruise yaw speed.
        ramp_s: duration of each acceleration / deceleration ramp (at most a quarter of the scan).
        pitch_deg: constant pitch offset (positive looks up).
        roll_deg: constant roll.
        yaw_start_deg: yaw at t = 0.
        reverse_prob: probability of sweeping toward negative yaw.
    """

    duration_s: float | None = None
    yaw_extent_deg: Range = (360.0, 360.0)
    speed_dps: Range = (10.0, 30.0)
    ramp_s: Range = (0.5, 1.5)
    pitch_deg: Range = (-10.0, 10.0)
    roll_deg: Range = (0.0, 0.0)
    yaw_start_deg: Range = (-180.0, 180.0)
    reverse_prob: float = 0.5


@dataclass(frozen=True)
class YawPitchRowsConfig:
    """Rows of yaw sweeps at several pitch offsets, alternating direction.

    Attributes:
        duration_s: total duration; None = set by the rows' extent and speed (split equally over rows).
        rows: number of rows (integers, inclusive range).
        pitch_span_deg: pitch distance between the first and the last row.
        pitch_center_deg: mean pitch of the rows (positive looks up).
        top_first_prob: probability that the first row is the top one.
        yaw_extent_deg: yaw turned per row (ramps included).
        speed_dps: cruise yaw speed (same for all rows).
        ramp_s: yaw ramp duration at each end of a row.
        turn_speed_dps: peak pitch speed of the move between rows; the move is centred on the yaw reversal
            and lasts ``2 * |pitch step| / turn_speed`` (at most half a row).
        roll_deg: constant roll.
        yaw_start_deg: yaw at t = 0.
        reverse_prob: probability that the first row sweeps toward negative yaw.
    """

    duration_s: float | None = None
    rows: tuple[int, int] = (2, 3)
    pitch_span_deg: Range = (40.0, 50.0)
    pitch_center_deg: Range = (-5.0, 5.0)
    top_first_prob: float = 0.5
    yaw_extent_deg: Range = (360.0, 360.0)
    speed_dps: Range = (10.0, 30.0)
    ramp_s: Range = (0.5, 1.5)
    turn_speed_dps: Range = (10.0, 30.0)
    roll_deg: Range = (0.0, 0.0)
    yaw_start_deg: Range = (-180.0, 180.0)
    reverse_prob: float = 0.5


@dataclass(frozen=True)
class HandheldConfig:
    """A yaw sweep with smooth band-limited wobble on yaw, pitch and roll.

    Each axis gets ``wobble_terms`` sinusoids with frequencies in ``wobble_freq_hz`` and random phases; a
    term's amplitude is drawn in the axis's range and scaled by ``min(1, wobble_ref_hz / f)`` so fast terms
    are small (the wobble's angular speed stays comparable to the sweep's).

    Attributes:
        duration_s: total duration; None = set by the extent, speed and ramps.
        yaw_extent_deg: yaw turned by the underlying sweep.
        speed_dps: cruise yaw speed of the underlying sweep.
        ramp_s: ramp duration at each end.
        pitch_deg: mean pitch (positive looks up).
        yaw_start_deg: yaw at t = 0.
        reverse_prob: probability of sweeping toward negative yaw.
        wobble_terms: sinusoids per axis (integers, inclusive).
        wobble_freq_hz: frequency range of the sinusoids.
        wobble_ref_hz: above this frequency amplitudes shrink as 1 / f.
        wobble_yaw_deg: amplitude range of each yaw term.
        wobble_pitch_deg: amplitude range of each pitch term.
        wobble_roll_deg: amplitude range of each roll term.
    """

    duration_s: float | None = None
    yaw_extent_deg: Range = (360.0, 360.0)
    speed_dps: Range = (10.0, 30.0)
    ramp_s: Range = (0.5, 1.5)
    pitch_deg: Range = (-10.0, 10.0)
    yaw_start_deg: Range = (-180.0, 180.0)
    reverse_prob: float = 0.5
    wobble_terms: tuple[int, int] = (2, 4)
    wobble_freq_hz: Range = (0.2, 3.0)
    wobble_ref_hz: float = 1.0
    wobble_yaw_deg: Range = (0.2, 1.5)
    wobble_pitch_deg: Range = (0.2, 1.5)
    wobble_roll_deg: Range = (0.1, 1.0)


@dataclass(frozen=True)
class MixedConfig:
    """Draw one preset per scan.

    Attributes:
        weights: relative probabilities of ``yaw-sweep``, ``yaw-pitch-rows``, ``handheld``.
    """

    weights: tuple[float, float, float] = (0.7, 0.2, 0.1)


_CONFIGS: dict[str, type] = {"yaw-sweep": YawSweepConfig, "yaw-pitch-rows": YawPitchRowsConfig,
                             "handheld": HandheldConfig, "mixed": MixedConfig}
SCAN_PRESETS: tuple[str, ...] = tuple(_CONFIGS)
_MIXABLE: tuple[str, ...] = ("yaw-sweep", "yaw-pitch-rows", "handheld")


def scan_config(preset: str) -> Any:
    """The default (frozen dataclass) config of a scan preset.

    Raises:
        UnknownNameError: unknown preset.
    """
    if preset not in _CONFIGS:
        raise unknown_name("scan preset", preset, SCAN_PRESETS)
    return _CONFIGS[preset]()


# ---------------------------------------------------------------------------------------- trajectory
@dataclass(frozen=True, eq=False)
class Trajectory:
    """A sampled rotation trajectory.

    Attributes:
        t_us: int64 [N] sample times from 0, strictly increasing.
        q: float64 [N, 4] camera-to-world unit quaternions (w, x, y, z).
        omega: float64 [N, 3] analytic world-frame angular velocity (rad/s).
        preset: the motion kind that generated it (for ``mixed``, the drawn kind).
        params: the drawn parameters (JSON-able).
    """

    t_us: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    preset: str = "custom"
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.array(self.t_us, dtype=np.int64)
        q = np.array(self.q, dtype=np.float64)
        w = np.array(self.omega, dtype=np.float64)
        if t.ndim != 1 or len(t) < 2 or q.shape != (len(t), 4) or w.shape != (len(t), 3):
            raise PanoScanError(f"trajectory needs t [N >= 2], q [N, 4], omega [N, 3]; got {t.shape}, {q.shape}, "
                                f"{w.shape}")
        if np.any(np.diff(t) <= 0):
            raise PanoScanError("trajectory times must be strictly increasing")
        for a, name in ((t, "t_us"), (q, "q"), (w, "omega")):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def quats(self, t_us: np.ndarray) -> np.ndarray:
        """Slerped quaternions [M, 4] at times ``t_us`` (clamped to the ends)."""
        return interpolate_quats(self.t_us, self.q, t_us)

    def rotations(self, t_us: np.ndarray) -> np.ndarray:
        """Slerped rotation matrices [M, 3, 3] at times ``t_us``."""
        return quat_to_matrix(self.quats(t_us))

    @property
    def duration_us(self) -> int:
        """Last sample time minus first."""
        return int(self.t_us[-1] - self.t_us[0])

    @property
    def max_speed_dps(self) -> float:
        """Largest angular speed along the trajectory (deg/s)."""
        return float(np.degrees(np.linalg.norm(self.omega, axis=1).max()))


# -------------------------------------------------------------------------------------------- profiles
def _trapezoid(t: np.ndarray, t0: float, t1: float, ramp: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Angle and rate of a motion from t0 to t1 at peak ``rate`` with raised-cosine ramps of ``ramp`` s.

    The rate rises as ``(1 - cos(pi tau / ramp)) / 2``, so the acceleration is continuous and zero at
    both ends of each ramp. Total angle ``rate * (t1 - t0 - ramp)``. Requires ``t1 - t0 >= 2 ramp``.
    """
    T = t1 - t0
    tau = t - t0
    total = rate * (T - ramp)
    ang = np.zeros_like(t)
    vel = np.zeros_like(t)
    if ramp > 0:
        up = (tau >= 0) & (tau < ramp)
        x = tau[up]
        ang[up] = 0.5 * rate * (x - ramp / math.pi * np.sin(math.pi * x / ramp))
        vel[up] = 0.5 * rate * (1.0 - np.cos(math.pi * x / ramp))
        down = (tau >= T - ramp) & (tau < T)
        s = T - tau[down]
        ang[down] = total - 0.5 * rate * (s - ramp / math.pi * np.sin(math.pi * s / ramp))
        vel[down] = 0.5 * rate * (1.0 - np.cos(math.pi * s / ramp))
    mid = (tau >= ramp) & (tau < T - ramp)
    ang[mid] = rate * (tau[mid] - 0.5 * ramp)
    vel[mid] = rate
    ang[tau >= T] = total
    return ang, vel


def trajectory_from_angles(t_us: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray,
                           yaw_rate: np.ndarray, pitch_rate: np.ndarray, roll_rate: np.ndarray,
                           preset: str = "custom", params: dict[str, Any] | None = None) -> Trajectory:
    """Build a :class:`Trajectory` from yaw / pitch / roll profiles (rad) and their rates (rad/s).

    ``R = R_y(yaw) R_x(pitch) R_z(roll)`` (right-handed rotations; ``R_x(pitch)`` turns +z toward -y, so
    pitch > 0 looks up); the angular velocity is computed analytically from the rates.
    """
    ey, ex, ez = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    q = quat_multiply(quat_multiply(axis_angle_quat(ey, yaw), axis_angle_quat(ex, pitch)),
                      axis_angle_quat(ez, roll))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    omega = (yaw_rate[:, None] * ey
             + pitch_rate[:, None] * np.stack([cy, np.zeros_like(cy), -sy], -1)
             + roll_rate[:, None] * np.stack([cp * sy, -sp, cp * cy], -1))
    return Trajectory(t_us, q, omega, preset, params or {})


def _times(duration_s: float, rate_hz: float) -> np.ndarray:
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    t = np.round(np.arange(n) * (1e6 / rate_hz)).astype(np.int64)
    end = int(round(duration_s * 1e6))
    if t[-1] < end:
        t = np.append(t, end)
    return t


# ----------------------------------------------------------------------------------------------- draws
def _deg(rad: float) -> float:
    """Degrees for the JSON record, rounded to 12 significant digits (a pinned 12 deg/s reads back as 12)."""
    return float(f"{math.degrees(rad):.12g}")


def _u(rng: np.random.Generator, r: Range, name: str) -> float:
    lo, hi = float(r[0]), float(r[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise PanoScanError(f"{name} must be a finite (low, high) range with low <= high, got {tuple(r)}")
    return lo if lo == hi else float(rng.uniform(lo, hi))


def _i(rng: np.random.Generator, r: tuple[int, int], name: str) -> int:
    lo, hi = int(r[0]), int(r[1])
    if lo > hi:
        raise PanoScanError(f"{name} must be a (low, high) range with low <= high, got {tuple(r)}")
    return int(rng.integers(lo, hi + 1))


def _positive(value: float, name: str) -> float:
    if not value > 0:
        raise PanoScanError(f"{name} must be > 0, got {value}")
    return value


def _prob(p: float, name: str) -> float:
    if not 0.0 <= p <= 1.0:
        raise PanoScanError(f"{name} must be a probability in [0, 1], got {p}")
    return p


def _sweep_timing(cfg: Any, rng: np.random.Generator, duration_s: float | None, prefix: str = ""
                  ) -> tuple[float, float, float, float]:
    """Draw (speed rad/s, ramp s, duration s, extent rad) of one sweep."""
    speed = math.radians(_positive(_u(rng, cfg.speed_dps, prefix + "speed_dps"), prefix + "speed_dps"))
    ramp = _u(rng, cfg.ramp_s, prefix + "ramp_s")
    if ramp < 0:
        raise PanoScanError(f"{prefix}ramp_s must be >= 0, got {cfg.ramp_s}")
    extent = math.radians(_u(rng, cfg.yaw_extent_deg, prefix + "yaw_extent_deg"))
    if duration_s is None:
        _positive(extent, prefix + "yaw_extent_deg")
        ramp = min(ramp, extent / speed)  # cruise at least as long as one ramp
        duration = extent / speed + ramp
    else:
        duration = _positive(float(duration_s), prefix + "duration_s")
        ramp = min(ramp, duration / 4)
        extent = speed * (duration - ramp)
    return speed, ramp, duration, extent


def _yaw_sweep(cfg: YawSweepConfig | HandheldConfig, rng: np.random.Generator, rate_hz: float
               ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, Any]]:
    speed, ramp, duration, extent = _sweep_timing(cfg, rng, cfg.duration_s)
    pitch = math.radians(_u(rng, cfg.pitch_deg, "pitch_deg"))
    roll = math.radians(_u(rng, cfg.roll_deg, "roll_deg")) if hasattr(cfg, "roll_deg") else 0.0
    yaw0 = math.radians(_u(rng, cfg.yaw_start_deg, "yaw_start_deg"))
    sign = -1.0 if rng.random() < _prob(cfg.reverse_prob, "reverse_prob") else 1.0
    t_us = _times(duration, rate_hz)
    t = t_us * 1e-6
    ang, vel = _trapezoid(t, 0.0, duration, ramp, speed)
    zeros = np.zeros_like(t)
    prof = {"yaw": yaw0 + sign * ang, "yaw_rate": sign * vel, "pitch": zeros + pitch, "pitch_rate": zeros.copy(),
            "roll": zeros + roll, "roll_rate": zeros.copy()}
    params = {"duration_s": duration, "speed_dps": _deg(speed), "ramp_s": ramp,
              "yaw_extent_deg": _deg(extent), "pitch_deg": _deg(pitch),
              "roll_deg": _deg(roll), "yaw_start_deg": _deg(yaw0), "direction": int(sign),
              "cruise_intervals_s": [[ramp, duration - ramp]]}
    return t_us, prof, params


def _rows(cfg: YawPitchRowsConfig, rng: np.random.Generator, rate_hz: float
          ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, Any]]:
    k = _i(rng, cfg.rows, "rows")
    if k < 1:
        raise PanoScanError(f"rows must be >= 1, got {cfg.rows}")
    span = math.radians(_u(rng, cfg.pitch_span_deg, "pitch_span_deg"))
    centre = math.radians(_u(rng, cfg.pitch_center_deg, "pitch_center_deg"))
    top_first = bool(rng.random() < _prob(cfg.top_first_prob, "top_first_prob"))
    row_dur = None if cfg.duration_s is None else _positive(float(cfg.duration_s), "duration_s") / k
    speed, ramp, t_row, extent = _sweep_timing(cfg, rng, row_dur)
    turn_speed = math.radians(_positive(_u(rng, cfg.turn_speed_dps, "turn_speed_dps"), "turn_speed_dps"))
    roll = math.radians(_u(rng, cfg.roll_deg, "roll_deg"))
    yaw0 = math.radians(_u(rng, cfg.yaw_start_deg, "yaw_start_deg"))
    sign = -1.0 if rng.random() < _prob(cfg.reverse_prob, "reverse_prob") else 1.0
    frac = np.linspace(0.5, -0.5, k) if k > 1 else np.zeros(1)
    pitches = centre + span * (frac if top_first else -frac)  # pitch > 0 is up: top row = largest pitch
    step = span / (k - 1) if k > 1 else 0.0
    turn = min(2.0 * step / turn_speed, t_row / 2)  # a pitch move stays within its two neighbouring rows
    duration = k * t_row
    t_us = _times(duration, rate_hz)
    t = t_us * 1e-6
    yaw = np.full_like(t, yaw0)
    yaw_rate = np.zeros_like(t)
    pitch = np.full_like(t, pitches[0])
    pitch_rate = np.zeros_like(t)
    cruise = []
    for i in range(k):
        s = sign * (-1.0) ** i
        a, v = _trapezoid(t, i * t_row, (i + 1) * t_row, ramp, speed)
        yaw += s * a
        yaw_rate += s * v
        c0 = i * t_row + max(ramp, turn / 2 if i > 0 else 0.0)
        c1 = (i + 1) * t_row - max(ramp, turn / 2 if i < k - 1 else 0.0)
        if c1 > c0:
            cruise.append([c0, c1])
        if i > 0 and turn > 0:
            dp = pitches[i] - pitches[i - 1]
            tc = i * t_row
            a, v = _trapezoid(t, tc - turn / 2, tc + turn / 2, turn / 2, 2 * dp / turn)
            pitch += a
            pitch_rate += v
        elif i > 0:
            pitch[t >= i * t_row] += pitches[i] - pitches[i - 1]
    prof = {"yaw": yaw, "yaw_rate": yaw_rate, "pitch": pitch, "pitch_rate": pitch_rate,
            "roll": np.full_like(t, roll), "roll_rate": np.zeros_like(t)}
    params = {"duration_s": duration, "rows": k, "row_pitch_deg": [_deg(p) for p in pitches],
              "pitch_span_deg": _deg(span), "pitch_center_deg": _deg(centre),
              "top_first": top_first, "speed_dps": _deg(speed), "ramp_s": ramp, "turn_s": turn,
              "turn_speed_dps": _deg(turn_speed),
              "row_duration_s": t_row, "yaw_extent_deg": _deg(extent), "roll_deg": _deg(roll),
              "yaw_start_deg": _deg(yaw0), "direction": int(sign), "cruise_intervals_s": cruise}
    return t_us, prof, params


def _handheld(cfg: HandheldConfig, rng: np.random.Generator, rate_hz: float
              ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, Any]]:
    t_us, prof, params = _yaw_sweep(cfg, rng, rate_hz)
    t = t_us * 1e-6
    ref = _positive(float(cfg.wobble_ref_hz), "wobble_ref_hz")
    wobble: dict[str, list[list[float]]] = {}
    for axis, amp_range in (("yaw", cfg.wobble_yaw_deg), ("pitch", cfg.wobble_pitch_deg),
                            ("roll", cfg.wobble_roll_deg)):
        n = _i(rng, cfg.wobble_terms, "wobble_terms")
        terms = []
        for _ in range(max(n, 0)):
            f = _positive(_u(rng, cfg.wobble_freq_hz, "wobble_freq_hz"), "wobble_freq_hz")
            a = math.radians(_u(rng, amp_range, f"wobble_{axis}_deg")) * min(1.0, ref / f)
            ph = float(rng.uniform(0.0, 2 * math.pi))
            prof[axis] = prof[axis] + a * np.sin(2 * math.pi * f * t + ph)
            prof[axis + "_rate"] = prof[axis + "_rate"] + a * 2 * math.pi * f * np.cos(2 * math.pi * f * t + ph)
            terms.append([f, _deg(a), ph])
        wobble[axis] = terms
    params["wobble"] = wobble  # per axis: [frequency Hz, amplitude deg, phase rad]
    return t_us, prof, params


_BUILDERS = {"yaw-sweep": _yaw_sweep, "yaw-pitch-rows": _rows, "handheld": _handheld}


def _configure(preset: str, overrides: dict[str, Any]) -> Any:
    cfg = scan_config(preset)
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for key in overrides:
        if key not in fields:
            raise unknown_name(f"{preset} scan parameter", key, list(fields))
    fixed = {}
    for key, value in overrides.items():
        default = getattr(cfg, key)
        if isinstance(default, tuple) and len(default) == 2:
            if isinstance(value, str) and "," not in value and not value.strip().startswith("["):
                try:
                    value = float(value)
                except ValueError:
                    pass
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                value = (value, value)  # a single number pins a range
        fixed[key] = value
    return apply_overrides(cfg, fixed)


def sample_scan(preset: str, rng: np.random.Generator, *, rate_hz: float = 1000.0, **overrides: Any) -> Trajectory:
    """Draw a scan trajectory.

    Args:
        preset: one of :data:`SCAN_PRESETS`.
        rng: the generator every parameter is drawn from (the draw order is fixed, so a seed reproduces).
        rate_hz: sampling rate (>= 1000 Hz, docs/FORMAT.md).
        **overrides: config fields to set, e.g. ``duration_s=1.0``, ``speed_dps=(20, 20)`` or ``speed_dps=20``.
            For ``mixed``, keys other than ``weights`` go to the drawn preset (each must belong to at least
            one of them; presets lacking it ignore it).

    Returns:
        The trajectory; ``preset`` is the drawn kind, ``params`` the drawn values.

    Raises:
        UnknownNameError: unknown preset or override key.
        PanoScanError: an invalid range or rate.
    """
    if preset not in _CONFIGS:
        raise unknown_name("scan preset", preset, SCAN_PRESETS)
    if not isinstance(rng, np.random.Generator):
        raise PanoScanError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not (math.isfinite(rate_hz) and rate_hz >= 1000.0):
        raise PanoScanError(f"rate_hz must be >= 1000 (trajectories are sampled at >= 1 kHz), got {rate_hz}")
    via = None
    if preset == "mixed":
        mine = {k: v for k, v in overrides.items() if k == "weights"}
        mcfg = _configure("mixed", mine)
        weights = np.asarray(mcfg.weights, dtype=np.float64)
        if weights.shape != (len(_MIXABLE),) or np.any(weights < 0) or not weights.sum() > 0:
            raise PanoScanError(f"mixed weights must be {len(_MIXABLE)} non-negative numbers (for "
                                f"{', '.join(_MIXABLE)}) with a positive sum, got {mcfg.weights}")
        rest = {k: v for k, v in overrides.items() if k != "weights"}
        known = {f.name for p in _MIXABLE for f in dataclasses.fields(_CONFIGS[p])}
        for key in rest:
            if key not in known:
                raise unknown_name("mixed scan parameter", key, sorted(known | {"weights"}))
        preset = _MIXABLE[int(rng.choice(len(_MIXABLE), p=weights / weights.sum()))]
        fields = {f.name for f in dataclasses.fields(_CONFIGS[preset])}
        overrides = {k: v for k, v in rest.items() if k in fields}
        via = {"weights": [float(w) for w in mcfg.weights]}
    cfg = _configure(preset, overrides)
    t_us, prof, params = _BUILDERS[preset](cfg, rng, float(rate_hz))
    params = {"preset": preset, **params, "rate_hz": float(rate_hz)}
    if via is not None:
        params["mixed"] = via
    return trajectory_from_angles(t_us, prof["yaw"], prof["pitch"], prof["roll"], prof["yaw_rate"],
                                  prof["pitch_rate"], prof["roll_rate"], preset, params)


def trajectory_angles(q: np.ndarray) -> dict[str, np.ndarray]:
    """Yaw (unwrapped), pitch and roll in degrees of camera-to-world quaternions (the presets' sign convention).

    Yaw is the optical axis's longitude, pitch its elevation (positive looking up), roll the tilt of the camera's
    x axis (positive when it points below the horizon).
    """
    R = quat_to_matrix(np.asarray(q, dtype=np.float64))
    z = R[..., :, 2]
    x = R[..., :, 0]
    yaw = np.unwrap(np.arctan2(z[..., 0], z[..., 2]))
    pitch = -np.arcsin(np.clip(z[..., 1], -1, 1))
    roll = np.arcsin(np.clip(x[..., 1], -1, 1))
    return {"yaw": np.rad2deg(yaw), "pitch": np.rad2deg(pitch), "roll": np.rad2deg(roll)}
