"""EPBA and EMBA solvers: problem setup, Levenberg-Marquardt, the Poisson solve and the display mapping.

Pure functions on arrays (no I/O, inputs never written); the plugins in :mod:`baselines.epba.plugin` wrap
them. See :mod:`baselines.epba` for the formulation and :mod:`baselines.epba.kernels` for the conventions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft
import scipy.linalg
import scipy.sparse.linalg as spla

from baselines.epba import kernels as K
from baselines.epba.events import EventSet, batch_times
from baselines.epba.spline import retract, spline_eval
from panoscan.errors import PanoScanError

__all__ = ["Problem", "LMOptions", "LMResult", "make_problem", "project_events", "active_pixels",
           "robust_weights", "epba_evaluate", "epba_solve", "emba_evaluate", "emba_solve", "poisson_periodic",
           "to_display", "ROBUST"]

ROBUST: tuple[str, ...] = ("none", "huber", "cauchy")


@dataclass(frozen=True)
class Problem:
    """Everything fixed during the optimisation.

    Attributes:
        ev: the events (:class:`baselines.epba.events.EventSet`).
        bear: [P, 3] unit bearings of the sensor pixels (flat ``y * width + x``).
        knots_us: [K] knot times (int64).
        tb: [B] mini-batch mid times (float us).
        shape: panorama (H, W).
        C: contrast threshold (log-intensity step per event).
        gate: outlier gate on ``|dp|`` (panorama pixels).
    """

    ev: EventSet
    bear: np.ndarray
    knots_us: np.ndarray
    tb: np.ndarray
    shape: tuple[int, int]
    C: float
    gate: float


def make_problem(ev: EventSet, bearings: np.ndarray, knots_us: np.ndarray, shape: tuple[int, int], C: float,
                 gate: float) -> Problem:
    """Bundle the fixed inputs (bearings ``[h, w, 3]`` or ``[P, 3]``)."""
    bear = np.ascontiguousarray(np.asarray(bearings, dtype=np.float64).reshape(-1, 3))
    if len(knots_us) < 2:
        raise PanoScanError(f"the spline needs at least 2 knots, got {len(knots_us)}")
    return Problem(ev=ev, bear=bear, knots_us=np.asarray(knots_us, dtype=np.int64),
                   tb=batch_times(ev.t, ev.batch), shape=(int(shape[0]), int(shape[1])), C=float(C),
                   gate=float(gate))


def project_events(pb: Problem, R: np.ndarray) -> tuple[np.ndarray, ...]:
    """Batch rotations, spline Jacobians and the events' panorama coordinates for control rotations R.

    Returns:
        (uv [N, 2], Jp [N, 2, 3], seg [B], A [B, 3, 3], B [B, 3, 3]).
    """
    Rb, seg, A, B = spline_eval(pb.knots_us, R, pb.tb)
    n = pb.ev.n
    uv = np.empty((n, 2))
    Jp = np.empty((n, 2, 3))
    K.project(pb.bear, pb.ev.pix, np.ascontiguousarray(Rb), pb.ev.batch, pb.shape[0], pb.shape[1], uv, Jp)
    return uv, Jp, seg, np.ascontiguousarray(A), np.ascontiguousarray(B)


def active_pixels(uv: np.ndarray, shape: tuple[int, int], min_hits: int) -> np.ndarray:
    """Active map pixels: ``act`` [H, W] int64, a variable index per pixel hit by >= ``min_hits`` events.

    Hits count at the nearest pixel; indices run in row-major order; inactive pixels get -1.
    """
    counts = K.nearest_counts(uv, shape[0], shape[1])
    on = counts >= max(int(min_hits), 1)
    act = np.full(shape, -1, dtype=np.int64)
    act[on] = np.arange(int(on.sum()))
    return act


def robust_weights(r: np.ndarray, kind: str, scale: float) -> tuple[np.ndarray, float]:
    """IRLS weights ``rho'(r) / r`` and the robust cost ``sum rho(r)`` (rho(r) = r^2 / 2 for ``none``)."""
    if kind == "none":
        return np.ones_like(r), 0.5 * float(np.dot(r, r))
    a = np.abs(r)
    if kind == "huber":
        w = np.where(a <= scale, 1.0, scale / np.maximum(a, 1e-300))
        cost = np.where(a <= scale, 0.5 * r * r, scale * a - 0.5 * scale * scale)
        return w, float(cost.sum())
    if kind == "cauchy":
        z = (r / scale) ** 2
        return 1.0 / (1.0 + z), float(0.5 * scale * scale * np.log1p(z).sum())
    raise PanoScanError(f"robust loss must be one of {', '.join(ROBUST)}, got {kind!r}")


@dataclass(frozen=True)
class LMOptions:
    """Levenberg-Marquardt settings (the plugins' configs fill these in).

    Attributes:
        lambda0: initial damping (Marquardt: ``H + lambda diag(H)``).
        max_iter: the most iterations (accepted or not).
        rel_tol: converged when the relative cost decrease of an accepted step is below this twice running.
        time_budget_s: stop (keeping the best state) once this much wall time has passed (<= 0: no limit).
        robust: ``none``, ``huber`` or ``cauchy`` (IRLS).
        robust_scale: the robust loss's scale (log-intensity units).
        fix_rotations: optimise the map only (the front-end's rotations stay).
        cg_tol: relative residual of the CG solve (EPBA).
        cg_maxiter: the most CG iterations per step (EPBA).
        precond: EPBA's CG preconditioner: ``lu`` (block-diagonal: the inverse 3 x 3 block of every knot and
            the whole damped map block ``H_MM`` by a sparse LU factorisation, the gauge's rank-one term by
            Sherman-Morrison) or ``jacobi`` (3 x 3 per knot, 1 x 1 per pixel: cheap, but the map block is a
            graph Laplacian and plain Jacobi-CG needs hundreds of iterations).
        max_step_deg: a step that turns any knot by more than this is rejected like a cost increase (a
            trust limit: the linearisation holds for small rotations; <= 0: none).
        abs_tol: converged once the cost falls below ``abs_tol`` times the initial cost (noise-free data).
        verbose: print one line per iteration.
    """

    lambda0: float = 1e-3
    max_iter: int = 50
    rel_tol: float = 1e-3
    time_budget_s: float = 0.0
    robust: str = "none"
    robust_scale: float = 0.1
    fix_rotations: bool = False
    cg_tol: float = 1e-4
    cg_maxiter: int = 200
    precond: str = "lu"
    max_step_deg: float = 2.0
    abs_tol: float = 1e-20
    verbose: bool = False


@dataclass
class LMResult:
    """What an LM run returns: the final state, the per-iteration log and why it stopped."""

    R: np.ndarray
    map: np.ndarray
    act: np.ndarray
    cost: float
    log: list[dict[str, Any]] = field(default_factory=list)
    stop: str = ""
    rms: float = float("nan")
    n_pairs: int = 0

    def summary(self) -> dict[str, Any]:
        """JSON-able facts of the run."""
        acc = [e for e in self.log if e["accepted"]]
        return {"cost": float(self.cost), "rms": float(self.rms), "pairs": int(self.n_pairs),
                "iterations": len(self.log), "accepted": len(acc), "stop": self.stop,
                "active_pixels": int((self.act >= 0).sum()),
                "s_per_iteration": float(np.mean([e["s"] for e in self.log])) if self.log else 0.0,
                "cg_iterations": [e.get("cg", 0) for e in self.log]}


def _kvar(n_knots: int, fix_rotations: bool) -> tuple[np.ndarray, int]:
    """First variable index of every knot (knot 0 is the gauge: fixed), and the number of rotation unknowns."""
    kvar = np.full(n_knots, -1, dtype=np.int64)
    if not fix_rotations:
        kvar[1:] = 3 * np.arange(n_knots - 1)
    return kvar, int(3 * (n_knots - 1) if not fix_rotations else 0)


def _lm(linearise, step, retract_state, state, opts: LMOptions, tag: str, rot_step=None
        ) -> tuple[Any, Any, list, str]:
    """The shared Levenberg-Marquardt loop.

    ``linearise(state) -> lin`` (with ``lin['cost']``), ``step(lin, lam) -> (dx, info)``,
    ``retract_state(state, dx) -> state``; ``rot_step(dx)`` is the largest knot rotation of a step
    (degrees) for the trust limit. One linearisation per iteration evaluates the trial.
    """
    t_start = time.perf_counter()
    lam = float(opts.lambda0)
    lin = linearise(state)
    cost0 = lin["cost"]
    log: list[dict[str, Any]] = []
    small = 0
    stop = "max_iter"
    for it in range(int(opts.max_iter)):
        t0 = time.perf_counter()
        dx, info = step(lin, lam)
        big = rot_step(dx) if rot_step is not None else 0.0
        if opts.max_step_deg > 0 and big > opts.max_step_deg:
            trial_state, trial = state, {"cost": math.inf}
        else:
            trial_state = retract_state(state, dx)
            trial = linearise(trial_state)
        info = {**info, "max_rot_deg": round(float(big), 4)}
        accepted = trial["cost"] < lin["cost"]
        rel = (lin["cost"] - trial["cost"]) / max(lin["cost"], 1e-300)
        entry = {"it": it, "cost": float(trial["cost"] if accepted else lin["cost"]), "trial": float(trial["cost"]),
                 "lambda": lam, "accepted": bool(accepted), "rel": float(rel), "s": time.perf_counter() - t0,
                 **info}
        log.append(entry)
        if opts.verbose:
            print(f"[{tag}] it {it:2d} cost {entry['cost']:.6g} trial {trial['cost']:.6g} lam {lam:.1e} "
                  f"{'ok ' if accepted else 'rej'} {entry['s']:.2f}s {info}", flush=True)
        if accepted:
            state, lin = trial_state, trial
            lam = max(lam / 10.0, 1e-12)
            small = small + 1 if rel < opts.rel_tol else 0
            if small >= 2 or lin["cost"] <= opts.abs_tol * cost0:
                stop = "converged"
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                stop = "lambda"
                break
        if opts.time_budget_s > 0 and time.perf_counter() - t_start > opts.time_budget_s:
            stop = "time_budget"
            break
    return state, lin, log, stop


# ------------------------------------------------------------------------------------------------ EPBA
def _epba_regularisers(act: np.ndarray, smooth: float) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour pairs (variable indices) of the smoothness term: horizontal (wrapping) and vertical."""
    if smooth <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    right = np.roll(act, -1, axis=1)
    down = act[1:]
    a = np.concatenate([act[act >= 0], act[:-1][act[:-1] >= 0]])
    b = np.concatenate([right[act >= 0], down[act[:-1] >= 0]])
    ok = b >= 0
    return a[ok], b[ok]


def epba_evaluate(pb: Problem, R: np.ndarray, M: np.ndarray, act: np.ndarray, *, robust: str = "none",
                  robust_scale: float = 0.1, gauge: float = 1.0, smooth: float = 0.0,
                  edges: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """Residuals, IRLS weights, robust cost and the linearisation of EPBA at (R, M).

    ``r_k = M(p_k) - M(p_prev(k)) - s_k C`` over the valid pairs; cost = sum rho(r) + gauge / 2 (n_pairs)
    mean(M)^2 + smooth / 2 sum over neighbouring active pixels of (M_a - M_b)^2.
    """
    H, W = pb.shape
    uv, Jp, seg, A, B = project_events(pb, R)
    n = pb.ev.n
    base = np.empty(n, dtype=np.int64)
    frac = np.empty((n, 2))
    val = np.empty(n)
    g = np.empty((n, 3))
    K.epba_linearise(uv, Jp, M, act, base, frac, val, g)
    pairs = K.epba_pairs(pb.ev.prev, base, uv, W, pb.gate)
    prev = pb.ev.prev
    r = val[pairs] - val[prev[pairs]] - pb.ev.s[pairs] * pb.C
    w, cost = robust_weights(r, robust, robust_scale)
    mvals = M[act >= 0]
    n_act = mvals.shape[0]
    wg = gauge * max(len(pairs), 1)
    cost += 0.5 * wg * (mvals.mean() if n_act else 0.0) ** 2
    if edges is None:
        edges = _epba_regularisers(act, smooth)
    if smooth > 0 and len(edges[0]):
        d = mvals[edges[0]] - mvals[edges[1]]
        cost += 0.5 * smooth * float(np.dot(d, d))
    return {"cost": float(cost), "r": r, "w": w, "pairs": pairs, "base": base, "frac": frac, "g": g,
            "seg": seg, "A": A, "B": B, "uv": uv, "R": R, "M": M, "mvals": mvals, "wg": wg, "edges": edges,
            "n_act": n_act}


def _epba_ops(pb: Problem, lin: dict[str, Any], act: np.ndarray, kvar: np.ndarray, nr: int, smooth: float):
    """Gradient, block-Jacobi diagonal and the Gauss-Newton matvec of one EPBA linearisation."""
    H, W = pb.shape
    act_flat = np.flatnonzero(act.ravel() >= 0)
    n_act = act_flat.shape[0]
    n_knots = len(pb.knots_us)
    seg, A, B = lin["seg"], lin["A"], lin["B"]
    nb_ = A.shape[0]
    free = kvar >= 0
    ea, eb = lin["edges"]

    def knots_to_batches(vk: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.einsum("bij,bj->bi", A, vk[seg]) + np.einsum("bij,bj->bi", B, vk[seg + 1]))

    def batches_to_knots(yb: np.ndarray) -> np.ndarray:
        out = np.zeros((n_knots, 3))
        np.add.at(out, seg, np.einsum("bji,bj->bi", A, yb))
        np.add.at(out, seg + 1, np.einsum("bji,bj->bi", B, yb))
        return out

    def split(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vk = np.zeros((n_knots, 3))
        if nr:
            vk[free] = x[:nr].reshape(-1, 3)
        vm = np.zeros(H * W)
        vm[act_flat] = x[nr:]
        return vk, vm

    def join(ok: np.ndarray, om: np.ndarray) -> np.ndarray:
        return np.concatenate([ok[free].ravel() if nr else np.zeros(0), om[act_flat]])

    def reg_apply(xm: np.ndarray) -> np.ndarray:
        out = np.full(n_act, lin["wg"] / max(n_act, 1) ** 2 * xm.sum())
        if smooth > 0 and len(ea):
            d = smooth * (xm[ea] - xm[eb])
            out += np.bincount(ea, d, minlength=n_act) - np.bincount(eb, d, minlength=n_act)
        return out

    pairs, prev_, wts, base, frac, gg = lin["pairs"], pb.ev.prev, lin["w"], lin["base"], lin["frac"], lin["g"]

    def gn_matvec(x: np.ndarray) -> np.ndarray:
        out = K.epba_gn_matvec(x, nr, kvar, act_flat, seg, A, B, pairs, prev_, wts, base, frac, gg, pb.ev.batch,
                               W, H * W)
        out[nr:] += reg_apply(x[nr:])
        return out

    # gradient J^T W r (+ regularisers)
    om = np.zeros(H * W)
    ob = np.zeros((nb_, 3))
    K.epba_apply(lin["pairs"], pb.ev.prev, lin["w"], lin["base"], lin["frac"], lin["g"], pb.ev.batch, W,
                 np.zeros((nb_, 3)), np.zeros(H * W), om, ob, lin["w"] * lin["r"], 1)
    grad = join(batches_to_knots(ob) if nr else np.zeros((n_knots, 3)), om)
    mv = lin["mvals"]
    grad[nr:] += lin["wg"] / max(n_act, 1) * (mv.mean() if n_act else 0.0)
    if smooth > 0 and len(ea):
        d = smooth * (mv[ea] - mv[eb])
        grad[nr:] += np.bincount(ea, d, minlength=n_act) - np.bincount(eb, d, minlength=n_act)
    # block diagonal
    dm = np.zeros(H * W)
    blocks = np.zeros((n_knots, 3, 3))
    K.epba_diag(lin["pairs"], pb.ev.prev, lin["w"], lin["base"], lin["frac"], lin["g"], pb.ev.batch, W, seg, A, B,
                dm, blocks)
    dmap = dm[act_flat] + lin["wg"] / max(n_act, 1) ** 2
    if smooth > 0 and len(ea):
        dmap += smooth * (np.bincount(ea, minlength=n_act) + np.bincount(eb, minlength=n_act))
    return grad, gn_matvec, dmap, blocks[free] if nr else np.zeros((0, 3, 3))


def _map_block_solver(pb: Problem, lin: dict[str, Any], act: np.ndarray, shift: np.ndarray, smooth: float):
    """``x -> (H_MM + R + diag(shift))^-1 x`` by a sparse LU of the assembled map block.

    R holds the regularisers: the smoothness Laplacian (assembled) and the gauge's rank-one
    ``wg / n^2 1 1^T`` (by Sherman-Morrison).
    """
    import scipy.sparse as sp

    n = int(lin["n_act"])
    data, indices, indptr = K.epba_map_block(lin["pairs"], pb.ev.prev, lin["w"], lin["base"], lin["frac"],
                                             pb.shape[1], act.ravel().astype(np.int64), n)
    A = sp.csc_matrix((data, indices, indptr), shape=(n, n))  # symmetric: its CSR arrays are its CSC arrays
    ea, eb = lin["edges"]
    if smooth > 0 and len(ea):
        ones = np.full(len(ea), smooth)
        L = sp.csc_matrix((np.concatenate([ones, ones, -ones, -ones]),
                           (np.concatenate([ea, eb, ea, eb]), np.concatenate([ea, eb, eb, ea]))), shape=(n, n))
        A = A + L
    A = (A + sp.diags(shift, format="csc")).tocsc()
    lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A")
    u = np.full(n, math.sqrt(lin["wg"]) / max(n, 1))
    Au = lu.solve(u)
    den = 1.0 + float(u @ Au)

    def solve(x: np.ndarray) -> np.ndarray:
        y = lu.solve(x)
        return y - Au * (float(u @ y) / den)

    return solve


def epba_step(pb: Problem, lin: dict[str, Any], act: np.ndarray, kvar: np.ndarray, nr: int, lam: float,
              opts: LMOptions, smooth: float, ops=None) -> tuple[np.ndarray, dict[str, Any]]:
    """One damped Gauss-Newton step of EPBA by preconditioned CG (scipy.sparse.linalg.cg).

    System ``(J^T W J + R + lam D) dx = -g`` with D the diagonal of ``J^T W J + R`` (floored), solved
    matrix-free; the preconditioner is block-diagonal (``opts.precond``): the inverse 3 x 3 block of every
    knot, and the map block either factorised exactly (sparse LU) or by its diagonal, damped alike.
    """
    grad, matvec, dmap, blocks = ops if ops is not None else _epba_ops(pb, lin, act, kvar, nr, smooth)
    floor_m = 1e-9 * max(float(dmap.max()) if dmap.size else 1.0, 1e-12)
    dmap_d = np.maximum(dmap, floor_m)
    bd = np.einsum("kii->ki", blocks) if nr else np.zeros((0, 3))
    floor_r = 1e-9 * max(float(bd.max()) if bd.size else 1.0, 1e-12)
    bd_d = np.maximum(bd, floor_r)
    D = np.concatenate([bd_d.ravel(), dmap_d])
    n = D.shape[0]
    pre_blocks = blocks + (lam * bd_d + 1e-12)[:, :, None] * np.eye(3)[None] if nr else blocks
    inv_blocks = np.linalg.inv(pre_blocks) if nr else pre_blocks
    if opts.precond == "lu":
        solve_map = _map_block_solver(pb, lin, act, lam * dmap_d + 1e-12 * float(dmap_d.max()), smooth)
    elif opts.precond == "jacobi":
        inv_map = 1.0 / (dmap + lam * dmap_d + 1e-300)

        def solve_map(x: np.ndarray) -> np.ndarray:
            return inv_map * x
    else:
        raise PanoScanError(f"precond must be 'lu' or 'jacobi', got {opts.precond!r}")

    def prec(x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        if nr:
            out[:nr] = np.einsum("kij,kj->ki", inv_blocks, x[:nr].reshape(-1, 3)).ravel()
        out[nr:] = solve_map(x[nr:])
        return out

    counter = {"n": 0}

    def op(x: np.ndarray) -> np.ndarray:
        counter["n"] += 1
        return matvec(x) + lam * D * x

    A_op = spla.LinearOperator((n, n), matvec=op, dtype=np.float64)
    P_op = spla.LinearOperator((n, n), matvec=prec, dtype=np.float64)
    dx, info = spla.cg(A_op, -grad, rtol=opts.cg_tol, maxiter=opts.cg_maxiter, M=P_op)
    return dx, {"cg": counter["n"], "cg_info": int(info)}


def epba_solve(pb: Problem, R0: np.ndarray, act: np.ndarray, opts: LMOptions, *, M0: np.ndarray | None = None,
               gauge: float = 1.0, smooth: float = 0.0) -> LMResult:
    """EPBA: sparse LM over the control rotations (knot 0 fixed) and the log-brightness map M.

    Args:
        pb: the problem.
        R0: [K, 3, 3] initial control rotations (the front-end's).
        act: active pixels (:func:`active_pixels`).
        opts: LM settings.
        M0: initial map (H x W; default zero: no map initialisation needed).
        gauge: weight of the gauge term on M's mean (per pair): fixes the offset M is blind to.
        smooth: weight of the optional smoothness term between neighbouring active pixels (0: none).
    """
    H, W = pb.shape
    kvar, nr = _kvar(len(pb.knots_us), opts.fix_rotations)
    act_flat = np.flatnonzero(act.ravel() >= 0)
    edges = _epba_regularisers(act, smooth)
    M = np.zeros((H, W)) if M0 is None else np.asarray(M0, dtype=np.float64).copy()
    M[act < 0] = 0.0

    def linearise(state):
        R, Mx = state
        return epba_evaluate(pb, R, Mx, act, robust=opts.robust, robust_scale=opts.robust_scale, gauge=gauge,
                             smooth=smooth, edges=edges)

    def step(lin, lam):
        return epba_step(pb, lin, act, kvar, nr, lam, opts, smooth)

    def retract_state(state, dx):
        R, Mx = state
        if nr:
            d = np.zeros((len(pb.knots_us), 3))
            d[kvar >= 0] = dx[:nr].reshape(-1, 3)
            R = retract(R, d)
        Mn = Mx.copy().ravel()
        Mn[act_flat] += dx[nr:]
        return R, Mn.reshape(H, W)

    def rot_step(dx):
        return float(np.degrees(np.linalg.norm(dx[:nr].reshape(-1, 3), axis=1).max())) if nr else 0.0

    (R, M), lin, log, stop = _lm(linearise, step, retract_state, (np.asarray(R0, dtype=np.float64), M), opts,
                                 "epba", rot_step)
    rms = float(np.sqrt(np.mean(lin["r"] ** 2))) if len(lin["r"]) else float("nan")
    return LMResult(R=R, map=M, act=act, cost=lin["cost"], log=log, stop=stop, rms=rms, n_pairs=len(lin["r"]))


# ------------------------------------------------------------------------------------------------ EMBA
def emba_evaluate(pb: Problem, R: np.ndarray, G: np.ndarray, act: np.ndarray, *, alpha: float = 5.0,
                  robust: str = "none", robust_scale: float = 0.1) -> dict[str, Any]:
    """Residuals ``e_k = s_k C - G(round(p_k)) . dp_k``, weights and cost ``sum rho(e) + alpha/2 |G|^2``."""
    uv, Jp, seg, A, B = project_events(pb, R)
    ks, nn, ee, dps, gks, gps = K.emba_pairs(pb.ev.prev, pb.ev.s, pb.C, uv, Jp, G, act, pb.gate)
    w, cost = robust_weights(ee, robust, robust_scale)
    Gv = G[act >= 0]
    cost += 0.5 * alpha * float(np.sum(Gv * Gv))
    return {"cost": float(cost), "r": ee, "w": w, "ks": ks, "nn": nn, "dps": dps, "gks": gks, "gps": gps,
            "seg": seg, "A": A, "B": B, "Gv": np.ascontiguousarray(Gv)}


def emba_normal_system(pb: Problem, lin: dict[str, Any], kvar: np.ndarray, nr: int, alpha: float, lam: float):
    """The Schur-reduced system of one damped EMBA step: ``(S, b, Hinv, gG)`` (see kernels.emba_schur)."""
    n_act = lin["Gv"].shape[0]
    order = np.argsort(lin["nn"], kind="stable")
    starts = np.searchsorted(lin["nn"][order], np.arange(n_act + 1))
    S, b, Hinv, gG = K.emba_schur(order, starts, lin["ks"], pb.ev.prev, lin["nn"], lin["r"], lin["w"], lin["dps"],
                                  lin["gks"], lin["gps"], pb.ev.batch, lin["seg"], lin["A"], lin["B"], kvar, nr,
                                  lin["Gv"], alpha, lam)
    if nr:
        dRR = K.emba_hrr_diag(lin["ks"], pb.ev.prev, lin["w"], lin["gks"], lin["gps"], pb.ev.batch, lin["seg"],
                              lin["A"], lin["B"], kvar, nr)
        S[np.diag_indices(nr)] += lam * np.maximum(dRR, 1e-9 * max(float(dRR.max()), 1e-12))
    return S, b, Hinv, gG


def emba_step(pb: Problem, lin: dict[str, Any], kvar: np.ndarray, nr: int, alpha: float, lam: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """One damped EMBA step by the 2 x 2-block Schur complement: ``(dR [nr], dG [n_act, 2])``."""
    S, b, Hinv, gG = emba_normal_system(pb, lin, kvar, nr, alpha, lam)
    if nr:
        try:
            dR = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S, lower=True), -b)
        except np.linalg.LinAlgError:
            dR = np.linalg.lstsq(S, -b, rcond=None)[0]
    else:
        dR = np.zeros(0)
    dG = K.emba_backsub(lin["ks"], pb.ev.prev, lin["nn"], lin["w"], lin["dps"], lin["gks"], lin["gps"],
                        pb.ev.batch, lin["seg"], lin["A"], lin["B"], kvar, dR, Hinv, gG)
    return dR, dG


def emba_solve(pb: Problem, R0: np.ndarray, act: np.ndarray, opts: LMOptions, *, alpha: float = 5.0,
               G0: np.ndarray | None = None) -> LMResult:
    """EMBA: LM over the control rotations (knot 0 fixed) and the gradient map G [H, W, 2] (Schur)."""
    H, W = pb.shape
    kvar, nr = _kvar(len(pb.knots_us), opts.fix_rotations)
    on = act >= 0
    G = np.zeros((H, W, 2)) if G0 is None else np.asarray(G0, dtype=np.float64).copy()
    G[~on] = 0.0

    def linearise(state):
        return emba_evaluate(pb, state[0], state[1], act, alpha=alpha, robust=opts.robust,
                             robust_scale=opts.robust_scale)

    def step(lin, lam):
        dR, dG = emba_step(pb, lin, kvar, nr, alpha, lam)
        return (dR, dG), {}

    def retract_state(state, dx):
        R, Gx = state
        dR, dG = dx
        if nr:
            d = np.zeros((len(pb.knots_us), 3))
            d[kvar >= 0] = dR.reshape(-1, 3)
            R = retract(R, d)
        Gn = Gx.copy()
        Gn[on] += dG
        return R, Gn

    def rot_step(dx):
        return float(np.degrees(np.linalg.norm(dx[0].reshape(-1, 3), axis=1).max())) if nr else 0.0

    (R, G), lin, log, stop = _lm(linearise, step, retract_state, (np.asarray(R0, dtype=np.float64), G), opts,
                                 "emba", rot_step)
    rms = float(np.sqrt(np.mean(lin["r"] ** 2))) if len(lin["r"]) else float("nan")
    return LMResult(R=R, map=G, act=act, cost=lin["cost"], log=log, stop=stop, rms=rms, n_pairs=len(lin["r"]))


# ------------------------------------------------------------------------------------------- image
def poisson_periodic(G: np.ndarray) -> np.ndarray:
    """Log intensity L [H, W] whose forward differences best match the gradient map G [H, W, 2] (pixels).

    Least squares over every forward difference, ``sum (L[i, j+1] - L[i, j] - Gu)^2 + (L[i+1, j] - L[i, j]
    - Gv)^2`` with the targets at the half-pixel positions (the mean of G at the two pixels), columns
    periodic (longitude wraps), rows with no flux across the top and bottom (Neumann). The normal
    equations are the discrete Poisson equation ``lap L = div G``, solved exactly by an FFT along the
    columns and a DCT-II along the rows; L has zero mean (the offset is free).
    """
    G = np.asarray(G, dtype=np.float64)
    if G.ndim != 3 or G.shape[2] != 2:
        raise PanoScanError(f"gradient map must be [H, W, 2], got shape {G.shape}")
    H, W, _ = G.shape
    fu = 0.5 * (G[:, :, 0] + np.roll(G[:, :, 0], -1, axis=1))  # between j and j+1 (periodic)
    fv = np.zeros((H, W))
    fv[:-1] = 0.5 * (G[:-1, :, 1] + G[1:, :, 1])  # between i and i+1; no flux out of the last row
    div = fu - np.roll(fu, 1, axis=1)
    div[0] += fv[0]
    div[1:] += fv[1:] - fv[:-1]
    div = -div  # (-lap) L = -div f: the normal equations of the least squares
    # eigenvalues of the (negative) Laplacian: periodic columns, Neumann rows
    lu = 2.0 - 2.0 * np.cos(2.0 * np.pi * np.arange(W) / W)
    lv = 2.0 - 2.0 * np.cos(np.pi * np.arange(H) / H)
    D = scipy.fft.dct(scipy.fft.fft(div, axis=1), type=2, axis=0, norm="ortho")
    den = lv[:, None] + lu[None, :]
    den[0, 0] = 1.0
    D = D / den
    D[0, 0] = 0.0
    return np.real(scipy.fft.ifft(scipy.fft.idct(D, type=2, axis=0, norm="ortho"), axis=1))


def to_display(logmap: np.ndarray, mask: np.ndarray, *, anchor: str = "median", percentile: float = 99.0,
               gamma: float = 2.2, mid: float = 0.5) -> np.ndarray:
    """Display luma of a log-brightness map (documented normalisation).

    The log map's offset is arbitrary (EPBA/EMBA see only brightness *changes*); an anchor removes it.
    ``anchor="median"``: ``luma = mid * exp((L - median(L)) / gamma)``, the masked median at ``mid``;
    ``anchor="percentile"``: ``luma = exp((L - L_p) / gamma)``, the ``percentile`` of L at full scale. Both
    are clipped to [0, 1]; ``exp(L / gamma)`` is the display encoding of the linear ``exp(L)`` (gamma 1:
    linear). The median anchor is robust to a heavy tail of a few bright pixels, which with the percentile
    anchor darkens the whole image (scene_000000 of quick20: median luma 0.43 before and 0.22 after the
    refinement, for maps that differ little). Pixels outside the mask get the masked median.
    """
    L = np.asarray(logmap, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return np.full(L.shape, 0.5, dtype=np.float32)
    if anchor == "median":
        E = mid * np.exp(np.minimum((L - float(np.median(L[m]))) / gamma, 50.0))
    elif anchor == "percentile":
        E = np.exp(np.minimum(L - float(np.percentile(L[m], percentile)), 0.0) / gamma)
    else:
        raise PanoScanError(f"anchor must be 'median' or 'percentile', got {anchor!r}")
    E = np.clip(E, 0.0, 1.0)
    out = np.where(m, E, float(np.median(E[m])))
    return out.astype(np.float32)


def photometric_rms(r: np.ndarray) -> float:
    """RMS of residuals (NaN when empty)."""
    return float(np.sqrt(np.mean(np.square(r)))) if len(r) else math.nan
