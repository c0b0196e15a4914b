"""CMax-SLAM's back-end: a rotation spline refined by maximising the contrast of the panoramic IWE.

The spline's controls are initialised by integrating the front-end's angular velocities (trapezoid rule),
each new control continuing the latest refined one by the front-end's relative rotation. A window
initialises a control past those its events touch; after each solve the controls past the solved ones
take the last solved correction, so they too continue the refined chain (before, they kept the chain they
were started on, and each window had to pull its newest control back by the refined chain's whole
departure from the front-end's: 1.6 deg 5 s and 3 deg 7 s into quick20 scene_000000; the few events of
that scan's stop could not, leaving 5-7 deg errors in its last 0.5 s). A time window of
``window_s`` (0.2 s) slides by ``stride_s`` (0.1 s); in each window the controls the window's events
depend on (all but the first ``degree`` controls of the whole spline, which fix the gauge) are refined by
maximising the variance of the blurred panoramic image ``I = blur(I_L + alpha I_G)``:

- ``I_L``: bilinear count votes of the window's events, mapped to world directions by the spline
  (``d = R(t) b``, one rotation per mini-batch of 100 events) and then to equirectangular coordinates;
- ``I_G``: the global map of the events already left behind by earlier windows, frozen at pixels that were
  in the field of view more than ``max_update_times`` times (checked every 0.05 s, as the original);
- ``alpha = rho(I_L) / rho(I_G)``, ``rho(I) = sum I / sum (1 - exp(-I))`` (event density on the occupied
  area), computed at the window's initial poses.

The variables are small world-frame changes of the controls, ``R_c <- exp([delta_c]x) R_c``, acting on a
mini-batch as ``d <- d + phi_b x d`` with ``phi_b = sum_c w_c(t_b) delta_c`` (:mod:`.spline`); the
objective and its analytic gradient are exact for that model (:func:`panoramic_variance`). After each
solve the deltas are folded into the controls exactly. Only a crop of the panorama around the window's
events is computed; the pixels outside it enter the variance as constants.

Still controls: a control whose support (the times its basis weight is non-zero, ``(degree + 1) dt_knot``
long) holds events at a rate below ``still_rate`` (the front-end's still-packet rate) is where the camera
stands still: it starts as its predecessor (no rotation between them, whatever the front-end's packets
there said) and has no variable of its own: it shares its predecessor's correction (``delta_c =
delta_{c-1}``, which keeps them equal) or, when the predecessor is not refined in this window, keeps its
value. When a scan stops, the last events are the sensor's noise, whose contrast says nothing about the
motion; refining controls that only such events touch moved them to wherever the noise lined up with the
global map (the stopping 64 x 48 scan of tests/baselines/test_cmax_slam_stop.py: 6.8 deg of error once
still, 0.47 deg with this rule).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from baselines.cmax_slam import kernels, spline
from panoscan.errors import PanoScanError
from panoscan.geometry import (
    interpolate_quats,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rotvec_to_quat,
)

__all__ = ["BackEndResult", "integrate_omega", "Crop", "panoramic_variance", "event_density", "moving_controls",
           "run_backend"]


def integrate_omega(t_us: np.ndarray, omega: np.ndarray, t_start_us: int) -> tuple[np.ndarray, np.ndarray]:
    """Integrate body angular velocities (trapezoid rule) from the identity at ``t_start_us``.

    Returns:
        (t_us [P + 1] int64 starting at ``t_start_us``, q [P + 1, 4]).
    """
    t = np.concatenate([[int(t_start_us)], np.asarray(t_us, dtype=np.int64)])
    w = np.concatenate([np.asarray(omega[:1], dtype=np.float64), np.asarray(omega, dtype=np.float64)])
    dt = np.diff(t).astype(np.float64) * 1e-6
    steps = rotvec_to_quat(0.5 * (w[1:] + w[:-1]) * dt[:, None])
    q = np.empty((len(t), 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    for k in range(len(steps)):
        q[k + 1] = quat_multiply(q[k], steps[k])
    keep = np.concatenate([[True], np.diff(t) > 0])
    return t[keep], quat_normalize(q[keep])


@dataclass(frozen=True)
class Crop:
    """A window of the panorama: first column ``j0`` (columns wrap), first row ``h0``, size ``ws x hs``."""

    j0: int
    h0: int
    ws: int
    hs: int


def crop_for(d: np.ndarray, H: int, W: int, margin: int) -> Crop:
    """The smallest column arc and row band holding the directions ``d`` [N, 3], grown by ``margin``."""
    u, v = _uv(d, H, W)
    cols = np.zeros(W, dtype=bool)
    cols[np.clip(np.floor(u).astype(np.int64), 0, W - 1)] = True
    occ = np.flatnonzero(cols)
    if len(occ) == 0:
        return Crop(0, 0, min(W, 2), min(H, 2))
    gaps = np.diff(np.concatenate([occ, [occ[0] + W]]))
    g = int(np.argmax(gaps))
    start = int(occ[(g + 1) % len(occ)])
    width = W - int(gaps[g]) + 1
    ws = width + 2 * margin
    if ws >= W:
        j0, ws = 0, W
    else:
        j0 = (start - margin) % W
    h0 = max(0, int(np.floor(v.min())) - margin)
    h1 = min(H, int(np.floor(v.max())) + 1 + margin)
    return Crop(j0, h0, ws, max(h1 - h0, 2))


def _uv(d: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    phi = np.arctan2(d[:, 0], d[:, 2])
    theta = np.arctan2(d[:, 1], np.hypot(d[:, 0], d[:, 2]))
    return (phi / (2 * math.pi) + 0.5) * W, (theta / math.pi + 0.5) * H


def event_density(img: np.ndarray) -> float:
    """``rho(I) = sum I / sum (1 - exp(-I))``: the mean count over the occupied area (0 for an empty image)."""
    area = float(np.sum(1.0 - np.exp(-img)))
    return float(img.sum()) / area if area > 0 else 0.0


def _crop_of(full: np.ndarray, c: Crop) -> np.ndarray:
    cols = (c.j0 + np.arange(c.ws)) % full.shape[1]
    return full[c.h0:c.h0 + c.hs][:, cols]


def panoramic_variance(phi: np.ndarray, d: np.ndarray, batch_of: np.ndarray, shape: tuple[int, int], crop: Crop,
                       taps: np.ndarray, alpha: float, bg_crop: np.ndarray, s1_out: float, s2_out: float
                       ) -> tuple[float, np.ndarray]:
    """Variance of the whole blurred panoramic IWE and its gradient with respect to the batch corrections.

    Args:
        phi: [B, 3] world-frame corrections of the mini-batches.
        d: [N, 3] world directions of the events under the current trajectory.
        batch_of: [N] mini-batch of each event.
        shape: the panorama's (H, W).
        crop: where the window's votes are computed.
        taps: Gaussian taps.
        alpha: weight of the global map.
        bg_crop: the blurred global map on the crop (``hs x ws``).
        s1_out: ``sum alpha IGb`` outside the crop.
        s2_out: ``sum (alpha IGb)^2`` outside the crop.

    Returns:
        (variance, gradient [B, 3]).
    """
    H, W = int(shape[0]), int(shape[1])
    wrap = crop.ws == W
    raw = kernels.pano_vote(d, batch_of, phi, H, W, crop.j0, crop.h0, crop.ws, crop.hs)
    img = kernels.blur(raw, taps, wrap) + alpha * bg_crop
    npx = float(H * W)
    mu = (img.sum() + s1_out) / npx
    var = (float(np.sum(img * img)) + s2_out) / npx - mu * mu
    A = kernels.blur((2.0 / npx) * (img - mu), taps, wrap)
    return var, kernels.pano_grad(d, batch_of, phi, H, W, crop.j0, crop.h0, A)


@dataclass(frozen=True)
class BackEndResult:
    """The refined spline and the back-end's global map.

    Attributes:
        ctrl_q: [M, 4] control rotations.
        t0_s: time (s) of the knot grid's origin (the first event).
        dt_knot: knot spacing (s).
        degree: spline degree.
        global_map: the panoramic IWE ``I_G`` (counts) at the back-end's resolution.
        windows: windows processed; ``windows_refined``: those with enough events to refine.
        n_evals: objective evaluations in all.
    """

    ctrl_q: np.ndarray
    t0_s: float
    dt_knot: float
    degree: int
    global_map: np.ndarray
    windows: int
    windows_refined: int
    n_evals: int

    def rotations(self, t_s: np.ndarray) -> np.ndarray:
        """The spline's quaternions at times ``t_s`` (s)."""
        return spline.evaluate(self.ctrl_q, np.asarray(t_s, dtype=np.float64), self.t0_s, self.dt_knot,
                               self.degree)


def _batch_times(t_s: np.ndarray, batch: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(t_s)
    starts = np.arange(0, n, batch)
    ends = np.minimum(starts + batch, n) - 1
    mid = 0.5 * (t_s[starts] + t_s[ends])
    batch_of = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, n)))
    return mid, batch_of


def _directions(ctrl_q: np.ndarray, t_mid: np.ndarray, batch_of: np.ndarray, b: np.ndarray, t0: float,
                dt_knot: float, degree: int) -> np.ndarray:
    R = quat_to_matrix(spline.evaluate(ctrl_q, t_mid, t0, dt_knot, degree))
    return np.einsum("nij,nj->ni", R[batch_of], b)


def run_backend(t_us: np.ndarray, bearings: np.ndarray, fe_t_us: np.ndarray, fe_omega: np.ndarray,
                footprint: np.ndarray, shape: tuple[int, int], *, dt_knot: float = 0.05, degree: int = 1,
                window_s: float = 0.2, stride_s: float = 0.1, batch: int = 100, sigma: float = 1.0,
                sample: int = 1, max_iter: int = 50, min_rate: float = 10_000.0, max_update_times: int = 200,
                refine: bool = True, still_rate: float = 0.0, deadline: float | None = None) -> BackEndResult:
    """Refine the rotation spline window by window (see the module docstring).

    Args:
        t_us: [N] event times (int64 us, sorted).
        bearings: [N, 3] camera-frame bearings of the events.
        fe_t_us: the front-end's reference times (us).
        fe_omega: the front-end's angular velocities [P, 3] (rad/s, camera frame).
        footprint: [F, 3] bearings of a subsampled sensor grid (the field of view for the update counts).
        shape: the back-end panorama's (H, W).
        dt_knot: knot spacing (s).
        degree: 1 (linear) or 3 (cubic).
        window_s: the sliding window's size (s).
        stride_s: the sliding window's stride (s).
        batch: events per mini-batch (one rotation each).
        sigma: blur of the panoramic IWE (pixels).
        sample: use every ``sample``-th event of a window.
        max_iter: optimiser iterations per window.
        min_rate: windows with fewer than ``min_rate * window_s`` events are not refined (camera still).
        max_update_times: a global-map pixel stops accumulating after this many field-of-view checks.
        refine: False keeps the integrated front-end trajectory (the map is still built).
        still_rate: a control whose support's events came slower than this (events/s) follows its
            predecessor (see the module docstring; 0: every control is refined).
        deadline: ``time.process_time()`` value (CPU seconds of the process) after which a :class:`PanoScanError` is raised.
    """
    if stride_s <= 0 or window_s < stride_s:
        raise PanoScanError(f"cmax-slam: need 0 < stride_s <= window_s, got {stride_s}, {window_s}")
    if sample < 1:
        raise PanoScanError(f"cmax-slam: backend sample must be >= 1, got {sample}")
    if not (math.isfinite(still_rate) and still_rate >= 0):
        raise PanoScanError(f"cmax-slam: still_rate must be a finite number >= 0, got {still_rate!r}")
    H, W = int(shape[0]), int(shape[1])
    t_s = (np.asarray(t_us, dtype=np.int64) - int(t_us[0])) * 1e-6
    t_end = float(t_s[-1])
    fe_t, fe_q = integrate_omega(fe_t_us, fe_omega, int(t_us[0]))
    fe_ts = (fe_t - int(t_us[0])) * 1e-6
    n_ctrl = spline.n_controls(t_end, 0.0, dt_knot, degree)
    c_times = spline.control_times(n_ctrl, 0.0, dt_knot, degree)
    # front-end poses at the control times (clamped to the integrated range), as relative increments
    fe_c = interpolate_quats(fe_t, fe_q, (np.clip(c_times, fe_ts[0], fe_ts[-1]) * 1e6).astype(np.int64) + int(t_us[0]))
    ctrl = np.empty((n_ctrl, 4))
    ctrl[0] = fe_c[0]
    free = moving_controls(t_s, c_times, dt_knot, degree, still_rate)
    n_init = 1
    taps = kernels.gaussian_kernel(sigma)
    margin = len(taps) // 2 + 8
    IG = np.zeros((H, W))
    counts = np.zeros((H, W), dtype=np.int32)
    n_fixed = degree  # the first control(s): the gauge
    su = W / (2 * math.pi)
    evals = 0
    n_win = 0
    n_ref = 0
    k = 0
    while True:
        t_beg = k * stride_s
        if t_beg > t_end:
            break
        t_win_end = t_beg + window_s
        if deadline is not None and time.process_time() > deadline:
            raise PanoScanError(f"cmax-slam: time budget exceeded in the back-end (window {k})")
        # controls touched by the window: initialise the new ones from the front-end's increments
        last_c = min(n_ctrl - 1, int(np.searchsorted(c_times, min(t_win_end, t_end), side="right")) + degree)
        while n_init <= last_c:
            ctrl[n_init] = _continue(ctrl[n_init - 1], fe_c, n_init, free[n_init])
            n_init += 1
        a, z = np.searchsorted(t_s, [t_beg, t_win_end])
        idx = np.arange(a, z, sample)
        n_win += 1
        commit_to = min(t_beg + stride_s, t_win_end)
        if len(idx) >= 2:
            tw = t_s[idx]
            bw = bearings[idx]
            t_mid, batch_of = _batch_times(tw, batch)
            if refine and (z - a) >= min_rate * window_s:
                ctrl, ne = _refine_window(ctrl, n_init, n_fixed, free, tw, bw, t_mid, batch_of, H, W, dt_knot,
                                          degree, taps, margin, IG, su, max_iter)
                evals += ne
                n_ref += int(ne > 0)
            # commit the events leaving the window to the global map (where it is not frozen)
            old = tw < commit_to
            if old.any():
                d = _directions(ctrl[:n_init], t_mid, batch_of, bw, 0.0, dt_knot, degree)[old]
                add = kernels.pano_vote_full(d, H, W)
                IG = IG + np.where(counts <= max_update_times, add, 0.0)
        for t_chk in np.arange(t_beg, commit_to, 0.05):
            R = quat_to_matrix(spline.evaluate(ctrl[:n_init], np.array([t_chk]), 0.0, dt_knot, degree))[0]
            counts = counts + kernels.mark_footprint(footprint, R, H, W, 3)
        k += 1
    while n_init < n_ctrl:  # controls past the last window (never touched by events)
        ctrl[n_init] = _continue(ctrl[n_init - 1], fe_c, n_init, free[n_init])
        n_init += 1
    return BackEndResult(ctrl_q=ctrl, t0_s=float(t_us[0]) * 1e-6, dt_knot=dt_knot, degree=degree,
                         global_map=IG, windows=n_win, windows_refined=n_ref, n_evals=evals)


def _continue(prev: np.ndarray, fe_c: np.ndarray, c: int, moving: bool) -> np.ndarray:
    """Control ``c`` initialised from control ``c - 1``: by the front-end's relative rotation, or none if still."""
    if not moving:
        return prev.copy()
    inc = quat_multiply(quat_conjugate(fe_c[c - 1]), fe_c[c])
    return quat_normalize(quat_multiply(prev, inc))


def moving_controls(t_s: np.ndarray, c_times: np.ndarray, dt_knot: float, degree: int, still_rate: float
                    ) -> np.ndarray:
    """Which controls get their own variable: those whose support's event rate is ``>= still_rate``.

    A control's support is ``c_time +- (degree + 1) dt_knot / 2`` clipped to the events' time range
    ``[t_s[0], t_s[-1]]``; a support with no length there (a control past the last event) is not moving.

    Args:
        t_s: [N] sorted event times (s).
        c_times: [M] the controls' times (:func:`.spline.control_times`).
        dt_knot: knot spacing (s).
        degree: spline degree.
        still_rate: events per second; 0 makes every control moving.

    Returns:
        bool [M].
    """
    if still_rate <= 0:
        return np.ones(len(c_times), dtype=bool)
    half = 0.5 * (degree + 1) * dt_knot
    a = np.clip(c_times - half, t_s[0], t_s[-1])
    z = np.clip(c_times + half, t_s[0], t_s[-1])
    n = np.searchsorted(t_s, z, side="right") - np.searchsorted(t_s, a, side="left")
    return (z > a) & (n >= still_rate * (z - a))


def _refine_window(ctrl: np.ndarray, n_init: int, n_fixed: int, free: np.ndarray, tw: np.ndarray,
                   bw: np.ndarray, t_mid: np.ndarray, batch_of: np.ndarray, H: int, W: int, dt_knot: float,
                   degree: int, taps: np.ndarray, margin: int, IG: np.ndarray, su: float, max_iter: int
                   ) -> tuple[np.ndarray, int]:
    """Refine the controls one window's events depend on; returns (new controls, evaluations).

    ``free`` [M] marks the moving controls; a still one shares its predecessor's variable (none when the
    predecessor has none: it keeps its value). No variable at all: nothing is solved (0 evaluations).
    """
    cq = ctrl[:n_init]
    d = _directions(cq, t_mid, batch_of, bw, 0.0, dt_knot, degree)
    j, wts = spline.correction_weights(t_mid, 0.0, dt_knot, n_init, degree)
    cidx = j[:, None] + np.arange(degree + 1)[None, :]  # [B, degree+1] control of each weight
    lo = max(int(cidx.min()), n_fixed)
    hi = int(cidx.max()) + 1
    if hi <= lo:
        return ctrl, 0
    var_of = np.full(hi - lo, -1)  # the variable of each control lo..hi-1 (-1: held)
    n_var = 0
    for c in range(lo, hi):
        if free[c]:
            var_of[c - lo] = n_var
            n_var += 1
        elif c > lo:
            var_of[c - lo] = var_of[c - lo - 1]
    if n_var == 0:
        return ctrl, 0
    # weight matrix M [B, n_var]: phi = M delta
    M = np.zeros((len(t_mid), n_var))
    for k in range(degree + 1):
        c = cidx[:, k] - lo
        ok = c >= 0
        v = var_of[c[ok]]
        has = v >= 0
        np.add.at(M, (np.flatnonzero(ok)[has], v[has]), wts[ok, k][has])
    crop = crop_for(d, H, W, margin)
    wrap = crop.ws == W
    IGb = kernels.blur(IG, taps, True)
    IL0 = kernels.pano_vote(d, batch_of, np.zeros((len(t_mid), 3)), H, W, crop.j0, crop.h0, crop.ws, crop.hs)
    rho_g = event_density(IG)
    alpha = event_density(IL0) / rho_g if rho_g > 0 else 0.0
    bg = alpha * _crop_of(IGb, crop)
    s1_out = alpha * float(IGb.sum()) - float(bg.sum())
    s2_out = alpha * alpha * float(np.sum(IGb * IGb)) - float(np.sum(bg * bg))
    shape = (H, W)
    v0, _ = panoramic_variance(np.zeros((len(t_mid), 3)), d, batch_of, shape, crop, taps, 1.0, bg, s1_out, s2_out)
    scale = 1.0 / v0 if v0 > 0 else 1.0
    del wrap

    def f(x: np.ndarray) -> tuple[float, np.ndarray]:
        delta = x.reshape(n_var, 3) / su
        v, g = panoramic_variance(M @ delta, d, batch_of, shape, crop, taps, 1.0, bg, s1_out, s2_out)
        return -v * scale, -(M.T @ g).ravel() * (scale / su)

    res = minimize(f, np.zeros(3 * n_var), jac=True, method="L-BFGS-B",
                   options={"maxiter": int(max_iter), "maxfun": int(max_iter), "gtol": 1e-6, "ftol": 1e-7})
    delta = np.asarray(res.x).reshape(n_var, 3) / su
    per_ctrl = np.where((var_of >= 0)[:, None], delta[np.maximum(var_of, 0)], 0.0)
    out = ctrl.copy()
    out[lo:hi] = quat_normalize(quat_multiply(rotvec_to_quat(per_ctrl), ctrl[lo:hi]))
    # controls already initialised past the window's events continue the refined chain: the last correction
    # carries over (their relative rotations stay the front-end's), instead of the stale chain they began on
    if n_init > hi:
        last = np.repeat(rotvec_to_quat(per_ctrl[-1:]), n_init - hi, axis=0)
        out[hi:n_init] = quat_normalize(quat_multiply(last, ctrl[hi:n_init]))
    return out, max(int(res.nfev), 1)
