"""The ``epba`` and ``emba`` method plugins: front-end, event budget, LM refinement, display panorama.

Stages (timed): ``front_end`` (ES-ICP or CMax-SLAM: the initial rotations; neither reads GT poses),
``load_events`` (the budget: whole sensor pixels), ``setup`` (knots, projection, active pixels), ``optimise``
(the LM), ``render`` (EPBA: exp(M) normalised; EMBA: Poisson solve, then the same normalisation).
The refined trajectory is the spline's control rotations (first knot = identity, every ``knot_dt_s``);
luma and mask are in this world frame (the harness gauge-aligns before scoring).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines.epba import solve as S
from baselines.epba.events import load_events
from baselines.epba.spline import knot_times, knots_from_trajectory, knots_to_trajectory
from benchmark.api import Method, Reconstruction, Scene
from panoscan.errors import MissingDependencyError, PanoScanError

__all__ = ["Epba", "Emba", "EpbaConfig", "EmbaConfig", "FRONT_ENDS", "front_end_trajectory", "GATE_REF_WIDTH"]

#: front-end name -> module with ``estimate(scene_or_events, camera=None, config=None) -> (t_us, q)``.
FRONT_ENDS: dict[str, str] = {"cmax-slam": "baselines.cmax_slam", "es-icp": "baselines.es_icp"}
#: The panorama width the 10-pixel outlier gate refers to when ``gate_scales`` (EMBA's 1024 x 512 maps).
GATE_REF_WIDTH = 1024


def front_end_trajectory(name: str, scene: Any) -> tuple[np.ndarray, np.ndarray]:
    """The named front-end's trajectory of a scene (never the ground truth).

    Raises:
        PanoScanError: unknown name; MissingDependencyError: its module or ``estimate`` is not there.
    """
    if name not in FRONT_ENDS:
        raise PanoScanError(f"front_end must be one of {', '.join(sorted(FRONT_ENDS))}, got {name!r}")
    try:
        mod = importlib.import_module(FRONT_ENDS[name])
    except ImportError as exc:
        raise MissingDependencyError(f"front-end {name!r} needs the module {FRONT_ENDS[name]} ({exc})") from exc
    fn = getattr(mod, "estimate", None)
    if fn is None:
        raise MissingDependencyError(f"front-end {name!r}: {FRONT_ENDS[name]} has no estimate(scene) yet")
    t_us, q = fn(scene)
    return np.asarray(t_us, dtype=np.int64), np.asarray(q, dtype=np.float64)


@dataclass(frozen=True)
class _Common:
    """Settings shared by EPBA and EMBA (see the subclasses for the defaults' rationale).

    Attributes:
        front_end: ``es-icp`` (the paper's initialisation) or ``cmax-slam``.
        C: contrast threshold (log-intensity step per event). A config value, not estimated: the map's scale
            is unobservable jointly with C (M -> aM, C -> aC gives the same residuals up to the
            regularisers) and the display normalisation removes it; C only sets the units of M.
        batch: events sharing one rotation.
        knot_dt_s: spacing of the spline's control rotations.
        gate_px: pairs with ``|dp|`` above this many panorama pixels are outliers.
        gate_scales: scale the gate with the working map's width (``gate_px * W / 1024``).
        min_hits: a map pixel is active (a variable, and in the mask) when this many events hit it.
        event_budget: the most events used (whole sensor pixels; <= 0: all).
        seed: the seed of the budget's pixel choice.
        map_scale: working map size relative to the output panorama (1 or 2); the result is block-averaged.
        lambda0, max_iter, rel_tol: LM damping, iteration cap, relative-decrease tolerance (twice running).
        time_budget_s: the LM stops after this much wall time (<= 0: no limit).
        robust: ``none``, ``huber`` or ``cauchy`` (IRLS).
        robust_scale: scale of the robust loss (log-intensity units).
        anchor: the display normalisation's anchor (:func:`baselines.epba.solve.to_display`): ``median``
            (the masked median of the log map at luma ``mid``) or ``percentile`` (``percentile`` at 1).
        mid: the median anchor's luma.
        percentile: the percentile anchor's percentile.
        gamma: display encoding of the normalised ``exp`` map (``E^(1/gamma)``).
        verbose: print the LM's iterations.
    """

    front_end: str = "es-icp"
    C: float = 0.2
    batch: int = 100
    knot_dt_s: float = 0.05
    gate_px: float = 10.0
    gate_scales: bool = False
    min_hits: int = 5
    event_budget: int = 1_000_000
    seed: int = 0
    map_scale: int = 1
    lambda0: float = 1e-3
    max_iter: int = 50
    rel_tol: float = 1e-3
    time_budget_s: float = 300.0
    robust: str = "none"
    robust_scale: float = 0.1
    anchor: str = "median"
    mid: float = 0.5
    percentile: float = 99.0
    gamma: float = 2.2
    verbose: bool = False

    def __post_init__(self) -> None:
        if self.front_end not in FRONT_ENDS:
            raise PanoScanError(f"front_end must be one of {', '.join(sorted(FRONT_ENDS))}, got {self.front_end!r}")
        if self.robust not in S.ROBUST:
            raise PanoScanError(f"robust must be one of {', '.join(S.ROBUST)}, got {self.robust!r}")
        if self.map_scale not in (1, 2):
            raise PanoScanError(f"map_scale must be 1 or 2, got {self.map_scale!r}")
        for name in ("C", "knot_dt_s", "gate_px", "robust_scale", "gamma"):
            if not float(getattr(self, name)) > 0:
                raise PanoScanError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("batch", "min_hits", "max_iter"):
            if int(getattr(self, name)) < 1:
                raise PanoScanError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.anchor not in ("median", "percentile") or not 0 < self.mid <= 1:
            raise PanoScanError(f"anchor must be 'median' or 'percentile' and mid in (0, 1], got {self.anchor!r}, "
                                f"{self.mid!r}")
        if getattr(self, "precond", "lu") not in ("lu", "jacobi"):
            raise PanoScanError(f"precond must be 'lu' or 'jacobi', got {self.precond!r}")
        if not 0 < self.percentile <= 100:
            raise PanoScanError(f"percentile must be in (0, 100], got {self.percentile!r}")

    def lm_options(self, **kw: Any) -> S.LMOptions:
        """The LM settings of this config."""
        base = {"lambda0": self.lambda0, "max_iter": self.max_iter, "rel_tol": self.rel_tol,
                "time_budget_s": self.time_budget_s, "robust": self.robust, "robust_scale": self.robust_scale,
                "verbose": self.verbose}
        base.update(kw)
        return S.LMOptions(**base)


@dataclass(frozen=True)
class EpbaConfig(_Common):
    """EPBA settings (plus the shared ones of :class:`_Common`).

    Attributes:
        gauge: weight (per pair) of the term on the map's mean that fixes its free offset.
        smooth: weight of a weak smoothness term ``smooth / 2 (M_a - M_b)^2`` between 4-neighbouring active
            pixels (0: pure EPBA). Not in the paper: a yaw sweep ties map pixels mostly along rows, so
            without it rows drift apart and weakly observed pixels run off (on scene_000000 of quick20,
            map-only at 500k events, the log map spanned -99..62 and the display PSNR was 7.7 dB; 0.01 gave
            14.1 dB, affine 14.96 dB).
        cg_tol: relative residual of each step's CG solve.
        cg_maxiter: CG iterations per step at most.
        precond: ``lu`` (map block factorised exactly by scipy's sparse LU) or ``jacobi`` (diagonal only).
    """

    gauge: float = 1.0
    smooth: float = 0.01
    cg_tol: float = 1e-4
    cg_maxiter: int = 100
    precond: str = "lu"


@dataclass(frozen=True)
class EmbaConfig(_Common):
    """EMBA settings (plus the shared ones of :class:`_Common`).

    Attributes:
        alpha: weight of ``alpha / 2 |G|^2`` (EMBA: 5, with every event of the scene).
        alpha_per_event: scale alpha by the share of the scene's events the budget kept, so the balance
            between the data (one term per pair) and the prior stays that of the full event stream.
    """

    alpha: float = 5.0
    alpha_per_event: bool = True


def _downsample(a: np.ndarray, f: int) -> np.ndarray:
    if f == 1:
        return a
    H, W = a.shape[0] // f, a.shape[1] // f
    return a.reshape(H, f, W, f, *a.shape[2:]).mean(axis=(1, 3))


class _Base(Method):
    """Shared pipeline of EPBA and EMBA."""

    requires = ()
    uses_gt_poses = False
    version = "1"

    def _prepare(self, scene: Scene) -> tuple[S.Problem, np.ndarray, np.ndarray, dict[str, Any]]:
        cfg = self.config
        H, W = scene.pano_shape
        Hm, Wm = H * cfg.map_scale, W * cfg.map_scale
        with self.stage("front_end"):
            t_fe, q_fe = front_end_trajectory(cfg.front_end, scene)
        with self.stage("load_events"):
            h, w = scene.sensor_shape
            ev = load_events(scene, w, h, budget=cfg.event_budget, batch=cfg.batch, seed=cfg.seed)
        with self.stage("setup"):
            knots = knot_times(int(ev.t[0]), int(ev.t[-1]), cfg.knot_dt_s)
            R0 = knots_from_trajectory(t_fe, q_fe, knots)
            gate = cfg.gate_px * (Wm / GATE_REF_WIDTH if cfg.gate_scales else 1.0)
            pb = S.make_problem(ev, scene.camera.bearings(), knots, (Hm, Wm), cfg.C, gate)
            uv = S.project_events(pb, R0)[0]
            act = S.active_pixels(uv, (Hm, Wm), cfg.min_hits)
        extra = {"events": ev.summary(), "knots": int(len(knots)), "gate_px": float(gate),
                 "map_shape": [Hm, Wm], "front_end": cfg.front_end, "front_end_poses": int(len(t_fe))}
        return pb, R0, act, extra

    def _finish(self, scene: Scene, pb: S.Problem, res: S.LMResult, logmap: np.ndarray, extra: dict[str, Any]
                ) -> Reconstruction:
        cfg = self.config
        with self.stage("render"):
            f = cfg.map_scale
            mask_m = res.act >= 0
            if f > 1:
                filled = np.where(mask_m, logmap, 0.0)
                cnt = _downsample(mask_m.astype(np.float64), f)
                logmap = np.where(cnt > 0, _downsample(filled, f) / np.maximum(cnt, 1e-12), 0.0)
                mask = cnt >= 0.5
            else:
                mask = mask_m
            luma = S.to_display(logmap, mask, anchor=cfg.anchor, percentile=cfg.percentile, gamma=cfg.gamma,
                                mid=cfg.mid)
        t_us, q = knots_to_trajectory(pb.knots_us, res.R)
        extra = {**extra, "lm": res.summary(), "photometric_rms": float(res.rms)}
        return Reconstruction(luma=luma, mask=mask, trajectory=(t_us, q), extra=extra)


class Epba(_Base):
    """EPBA: photometric bundle adjustment of the log-brightness map and the rotations (sparse LM, PCG)."""

    name = "epba"
    cost = "slow"
    Config = EpbaConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Front-end, then EPBA's joint refinement; the display luma of exp(M) on the active pixels."""
        cfg = self.config
        pb, R0, act, extra = self._prepare(scene)
        with self.stage("optimise"):
            res = S.epba_solve(pb, R0, act, cfg.lm_options(cg_tol=cfg.cg_tol, cg_maxiter=cfg.cg_maxiter,
                                                           precond=cfg.precond),
                               gauge=cfg.gauge, smooth=cfg.smooth)
        return self._finish(scene, pb, res, res.map, extra)


class Emba(_Base):
    """EMBA: linearised EPBA on a gradient map (LM with the 2 x 2-block Schur complement), Poisson image."""

    name = "emba"
    cost = "slow"
    Config = EmbaConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Front-end, then EMBA's joint refinement; the Poisson-integrated map's display luma."""
        cfg = self.config
        pb, R0, act, extra = self._prepare(scene)
        alpha = cfg.alpha * (pb.ev.n / max(pb.ev.n_total, 1) if cfg.alpha_per_event else 1.0)
        extra["alpha"] = float(alpha)
        with self.stage("optimise"):
            res = S.emba_solve(pb, R0, act, cfg.lm_options(), alpha=alpha)
        with self.stage("poisson"):
            L = S.poisson_periodic(res.map)
        return self._finish(scene, pb, res, L, extra)


