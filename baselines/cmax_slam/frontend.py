"""CMax-SLAM's front-end: one angular velocity per packet of events by contrast maximisation.

A packet is the ``N`` events centred on the event at each reference time ``t_ref = t0 + dt/2 + k dt``
(``dt`` = 10 ms). Its events are warped to ``t_ref`` under a constant angular velocity ``omega`` (camera
frame), in mini-batches of 100 events that share one time offset (the batch's mid time), by the first-order
rotation ``b' = b + (omega dt) x b`` (the original's choice: at 30 deg/s over a 20 ms packet the neglected
second-order term is below 1e-4 rad), projected by the pinhole ``K`` (bearings are undistorted), voted
bilinearly (counts, not polarity) into the image of warped events (IWE), blurred by a Gaussian of sigma 1
and scored by its variance. The variance's gradient is analytic: ``dVar/dI = 2 (I - mean) / Npix``,
pulled back through the (self-adjoint) blur and the bilinear votes (:func:`.kernels.grad_sensor`).
Each packet is solved by L-BFGS (<= 50 iterations) warm-started from the previous packet's omega;
a packet that spans more than ``max_span_factor * dt`` (the camera is nearly still) gets omega = 0. The rule
is on the packet's event rate: a packet cut short by the stream's first or last event (fewer than ``N``
events) is still when it spans more than its share of that limit, ``(n / N) max_span_factor dt``; without
the share, the last packets of a scan that stops (noise only, about half a packet each) were never still
and got the noise's omega.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from baselines.cmax_slam import kernels
from panoscan.errors import PanoScanError

GTOL, FTOL = 1e-5, 1e-6

__all__ = ["FrontEndResult", "iwe", "iwe_variance", "packet_schedule", "minibatch_dt", "estimate_omega",
           "run_frontend"]


def iwe(b: np.ndarray, dt: np.ndarray, omega: np.ndarray, K: np.ndarray, shape: tuple[int, int],
        sigma: float = 1.0) -> np.ndarray:
    """The blurred image of warped events of one packet (float64 ``shape``)."""
    img = kernels.warp_vote_sensor(b, dt, np.asarray(omega, dtype=np.float64), K, int(shape[0]), int(shape[1]))
    return kernels.blur(img, kernels.gaussian_kernel(sigma), False)


def iwe_variance(omega: np.ndarray, b: np.ndarray, dt: np.ndarray, K: np.ndarray, shape: tuple[int, int],
                 taps: np.ndarray) -> tuple[float, np.ndarray]:
    """Variance of the blurred IWE and its analytic gradient with respect to ``omega``.

    Args:
        omega: [3] angular velocity (rad/s).
        b: [N, 3] bearings of the packet's events.
        dt: [N] per-event time offsets (s) from the reference time (mini-batched).
        K: pinhole intrinsics of the IWE.
        shape: (H, W) of the IWE.
        taps: Gaussian taps (:func:`.kernels.gaussian_kernel`).

    Returns:
        (variance, gradient [3]).
    """
    H, W = int(shape[0]), int(shape[1])
    w = np.asarray(omega, dtype=np.float64)
    img = kernels.blur(kernels.warp_vote_sensor(b, dt, w, K, H, W), taps, False)
    npx = H * W
    mu = img.sum() / npx
    var = float(np.mean((img - mu) ** 2))
    A = kernels.blur((2.0 / npx) * (img - mu), taps, False)
    return var, kernels.grad_sensor(b, dt, w, K, A)


def packet_schedule(t_us: np.ndarray, n_events: int, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference times and ``[lo, hi)`` index ranges of the packets (N events centred on each time).

    Returns:
        (t_ref_us int64 [P], lo int64 [P], hi int64 [P]).
    """
    if n_events < 2:
        raise PanoScanError(f"cmax-slam: events per packet must be >= 2, got {n_events}")
    t = np.asarray(t_us)
    step = int(round(dt_s * 1e6))
    t_ref = np.arange(int(t[0]) + step // 2, int(t[-1]) + 1, step, dtype=np.int64)
    centre = np.searchsorted(t, t_ref)
    half = n_events // 2
    lo = np.clip(centre - half, 0, len(t))
    hi = np.clip(centre + half, 0, len(t))
    return t_ref, lo.astype(np.int64), hi.astype(np.int64)


def minibatch_dt(t_us: np.ndarray, t_ref_us: int, batch: int) -> np.ndarray:
    """Per-event time offsets (s) to ``t_ref_us``: each run of ``batch`` events shares its mid time."""
    t = np.asarray(t_us, dtype=np.int64)
    n = len(t)
    starts = np.arange(0, n, batch)
    ends = np.minimum(starts + batch, n) - 1
    mid = 0.5 * (t[starts] + t[ends]).astype(np.float64)
    return np.repeat((mid - float(t_ref_us)) * 1e-6, np.diff(np.append(starts, n)))


def estimate_omega(b: np.ndarray, dt: np.ndarray, K: np.ndarray, shape: tuple[int, int], taps: np.ndarray,
                   omega0: np.ndarray, max_iter: int = 50) -> tuple[np.ndarray, int]:
    """Maximise the IWE variance of one packet from ``omega0`` (L-BFGS, analytic gradient).

    The objective is scaled by the variance at ``omega0`` so the tolerances are relative.

    Returns:
        (omega [3], number of objective evaluations).
    """
    v0, _ = iwe_variance(omega0, b, dt, K, shape, taps)
    scale = 1.0 / v0 if v0 > 0 else 1.0
    # the optimiser's variable is the image motion (pixels) at the packet's edge: unit curvature scale
    px = max(float(K[0, 0]) * float(np.max(np.abs(dt))), 1e-9)

    def f(x: np.ndarray) -> tuple[float, np.ndarray]:
        v, g = iwe_variance(x / px, b, dt, K, shape, taps)
        return -v * scale, -g * (scale / px)

    res = minimize(f, np.asarray(omega0, dtype=np.float64) * px, jac=True, method="L-BFGS-B",
                   options={"maxiter": int(max_iter), "maxfun": int(max_iter), "gtol": GTOL, "ftol": FTOL})
    return np.asarray(res.x, dtype=np.float64) / px, int(res.nfev)


@dataclass(frozen=True)
class FrontEndResult:
    """Angular velocities at the packets' reference times.

    Attributes:
        t_us: [P] int64 reference times.
        omega: [P, 3] camera-frame angular velocity (rad/s).
        still: [P] bool, packets given omega = 0 because they spanned too long.
        n_evals: objective evaluations in all.
        events_warped: sum of the packets' sizes (events warped per evaluation, summed over packets).
    """

    t_us: np.ndarray
    omega: np.ndarray
    still: np.ndarray
    n_evals: int
    events_warped: int


def run_frontend(t_us: np.ndarray, bearings: np.ndarray, K: np.ndarray, shape: tuple[int, int], *,
                 n_events: int, dt_s: float = 0.01, batch: int = 100, sigma: float = 1.0,
                 max_iter: int = 50, max_span_factor: float = 10.0, margin: int = 0,
                 deadline: float | None = None) -> FrontEndResult:
    """Angular velocity of every packet of the event stream (see the module docstring).

    Args:
        t_us: [N] int64 event times, sorted.
        bearings: [N, 3] undistorted camera-frame bearings of the events.
        K: pinhole intrinsics of the IWE (the camera's K).
        shape: (H, W) of the sensor.
        n_events: events per packet.
        dt_s: spacing of the reference times (s).
        batch: events per mini-batch (one time offset each).
        sigma: Gaussian blur of the IWE (pixels).
        max_iter: optimiser iterations per packet.
        max_span_factor: a packet spanning more than this many ``dt_s`` gets omega = 0 (a packet of ``n <
            n_events`` events at the stream's ends: more than ``n / n_events`` of it).
        margin: pixels added on every side of the IWE, so events warped just outside the sensor still vote
            (without it the variance favours keeping the border events in: a bias toward small omega on
            small sensors).
        deadline: ``time.process_time()`` value (CPU seconds of the process) after which a :class:`PanoScanError` is raised.
    """
    t_ref, lo, hi = packet_schedule(np.asarray(t_us), n_events, dt_s)
    if margin < 0:
        raise PanoScanError(f"cmax-slam: IWE margin must be >= 0, got {margin}")
    K = np.array(K, dtype=np.float64)
    K[0, 2] += margin
    K[1, 2] += margin
    shape = (int(shape[0]) + 2 * margin, int(shape[1]) + 2 * margin)
    taps = kernels.gaussian_kernel(sigma)
    omega = np.zeros((len(t_ref), 3))
    still = np.zeros(len(t_ref), dtype=bool)
    w = np.zeros(3)
    evals = 0
    warped = 0
    for k in range(len(t_ref)):
        if deadline is not None and time.process_time() > deadline:
            raise PanoScanError(f"cmax-slam: time budget exceeded in the front-end (packet {k} of {len(t_ref)})")
        a, z = int(lo[k]), int(hi[k])
        if z - a < 2 or (t_us[z - 1] - t_us[a]) * 1e-6 > max_span_factor * dt_s * min(1.0, (z - a) / n_events):
            still[k] = True
            w = np.zeros(3)
            continue
        dt = minibatch_dt(t_us[a:z], int(t_ref[k]), batch)
        w, ne = estimate_omega(bearings[a:z], dt, K, shape, taps, w, max_iter)
        if not np.all(np.isfinite(w)) or np.linalg.norm(w) > 20 * math.pi:  # a diverged solve: restart at 0
            w, ne2 = estimate_omega(bearings[a:z], dt, K, shape, taps, np.zeros(3), max_iter)
            ne += ne2
        omega[k] = w
        evals += ne
        warped += (z - a) * ne
    return FrontEndResult(t_us=t_ref, omega=omega, still=still, n_evals=evals, events_warped=warped)
