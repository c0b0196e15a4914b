"""Test doubles and tiny data: methods that fail on purpose, test metrics, a tiny dataset builder.

The methods and metrics are not in the built-in registry (the method contract test and ``panoscan ls``
do not see them); :func:`register_test_methods` adds them at run time under ``test-*`` names. They live in
this importable module because the harness runs every method in a child process that must import it.
:func:`make_tiny_dataset` writes a dataset folder of tiny scenes (64 x 48 sensor, 64 x 128 panorama, 1 s
yaw sweep) with a simple DVS model, for tests and examples, until ``panoscan generate --preset tiny``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmark.api import Method, Reconstruction, Scene

__all__ = ["FailingMethod", "SlowMethod", "BadShapeMethod", "PeekingMethod", "StagedMethod", "MemoryMethod",
           "EchoTrajectoryMethod", "OwnFrameGTMethod", "TEST_METHODS", "TEST_METRICS", "FLAKY_ENV", "flaky_metric", "undefined_metric",
           "register_test_methods", "unregister_test_methods", "make_tiny_dataset", "tiny_events"]


class FailingMethod(Method):
    """Raises ValueError on every scene."""

    name = "test-fail"

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Fail."""
        raise ValueError(f"deliberate failure on {scene.scene_id}")


@dataclass(frozen=True)
class SlowConfig:
    """Attributes: seconds: how long to sleep before answering."""

    seconds: float = 60.0


class SlowMethod(Method):
    """Sleeps ``seconds`` (to run past a time-out), then returns mid-grey."""

    name = "test-slow"
    Config = SlowConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Sleep, then answer."""
        time.sleep(self.config.seconds)
        return Reconstruction(luma=np.full(scene.pano_shape, 0.5, dtype=np.float32))


class BadShapeMethod(Method):
    """Returns a panorama of the wrong shape (the contract check must catch it)."""

    name = "test-badshape"

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Answer with half the rows."""
        h, w = scene.pano_shape
        return Reconstruction(luma=np.zeros((h // 2, w), dtype=np.float32))


class PeekingMethod(Method):
    """Reads the ground-truth trajectory without declaring ``uses_gt_poses`` (must be refused)."""

    name = "test-peek"
    uses_gt_poses = False

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Touch the trajectory."""
        _ = scene.trajectory
        return Reconstruction(luma=np.zeros(scene.pano_shape, dtype=np.float32))


@dataclass(frozen=True)
class StagedConfig:
    """Attributes: seconds: sleep per stage; value: the returned constant."""

    seconds: float = 0.05
    value: float = 0.25


class StagedMethod(Method):
    """Reads the events, times two stages with :meth:`Method.stage`, returns a constant with a partial mask."""

    name = "test-staged"
    Config = StagedConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Two timed stages."""
        with self.stage("read"):
            n = len(scene.events())
            time.sleep(self.config.seconds)
        with self.stage("think"):
            time.sleep(self.config.seconds)
        h, w = scene.pano_shape
        mask = np.zeros((h, w), dtype=bool)
        mask[:, ::2] = True  # every other column: half the pixels, overlapping any scan
        return Reconstruction(luma=np.full((h, w), self.config.value, dtype=np.float32), mask=mask,
                              timings={"reported": 0.125}, extra={"events": n})


@dataclass(frozen=True)
class MemoryConfig:
    """Attributes: mib: how much memory to allocate and touch."""

    mib: int = 200


class MemoryMethod(Method):
    """Allocates and touches ``mib`` MiB (to check the peak-memory measurement), returns mid-grey."""

    name = "test-memory"
    Config = MemoryConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Allocate, touch, free."""
        block = np.ones(self.config.mib * (1 << 20) // 8, dtype=np.float64)
        total = float(block.sum())
        del block
        return Reconstruction(luma=np.full(scene.pano_shape, 0.5, dtype=np.float32), extra={"sum": total})


class EchoTrajectoryMethod(Method):
    """Declares ``uses_gt_poses`` and returns the ground-truth trajectory as its estimate, and mid-grey."""

    name = "test-echo"
    uses_gt_poses = True

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """Echo the trajectory."""
        t_us, q = scene.trajectory
        return Reconstruction(luma=np.full(scene.pano_shape, 0.5, dtype=np.float32), trajectory=(t_us, q))


@dataclass(frozen=True)
class OwnFrameConfig:
    """Attributes: mask: return the (rotated) coverage mask; False: every pixel valid."""

    mask: bool = True


class OwnFrameGTMethod(Method):
    """A perfect self-localising method in its own world frame (first pose = identity), for gauge tests.

    Cheats on purpose, behind the API: it opens the scene file for the ground-truth luma, mask and
    trajectory, and returns them in the frame ``d_own = R0 d_gt`` with ``R0 = R_gt(t_0)^T`` (luma cubic,
    mask conservatively re-sampled) with the trajectory ``R0 R_gt(t)``. It declares no GT poses, so the
    harness gauge-aligns it; unaligned, it scores badly.
    """

    name = "test-ownframe"
    uses_gt_poses = False
    Config = OwnFrameConfig

    def reconstruct(self, scene: Scene) -> Reconstruction:
        """The ground truth in the method's own frame."""
        from panoscan.format import Scene as SceneFile
        from panoscan.geometry import matrix_to_quat, quat_to_matrix, rotate_mask, rotate_pano, so3_log

        with SceneFile(scene._path) as f:
            gt, gm, (t_us, q) = np.asarray(f.gt_luma, np.float64), f.gt_mask.astype(bool), f.trajectory
        Rg = quat_to_matrix(q)
        R0 = Rg[0].T
        luma = np.clip(rotate_pano(gt, R0, order=3), 0.0, 1.0).astype(np.float32)
        mask = rotate_mask(gm, R0) if self.config.mask else None
        return Reconstruction(luma=luma, mask=mask, trajectory=(t_us, matrix_to_quat(R0[None] @ Rg)),
                              extra={"R0_rotvec_deg": [float(x) for x in np.degrees(so3_log(R0))]})


#: name -> ``module:attr`` of every test double.
TEST_METHODS: dict[str, str] = {cls.name: f"{__name__}:{cls.__name__}" for cls in
                                (FailingMethod, SlowMethod, BadShapeMethod, PeekingMethod, StagedMethod,
                                 MemoryMethod, EchoTrajectoryMethod, OwnFrameGTMethod)}


# ------------------------------------------------------------------------------------------- test metrics
def mean_abs_error(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean absolute error over the masked pixels (a full-reference test metric)."""
    d = np.abs(np.asarray(pred, dtype=np.float64) - np.asarray(gt, dtype=np.float64))
    return float(d[mask].mean() if mask is not None else d.mean())


def masked_fraction(pred: np.ndarray, context: Any, mask: np.ndarray | None = None) -> float:
    """Fraction of valid pixels (a reference-free test metric; ignores the context)."""
    return 1.0 if mask is None else float(np.mean(mask))


def trajectory_length_gap(t_us: np.ndarray, q: np.ndarray, t_ref_us: np.ndarray, q_ref: np.ndarray) -> float:
    """Largest angle (deg) between the estimate and the reference at the estimate's times (a test metric)."""
    from panoscan.geometry import interpolate_quats, quat_angle

    ref = interpolate_quats(t_ref_us, q_ref, t_us)
    return float(np.rad2deg(np.max(quat_angle(ref, q))))


#: Environment variable that makes :func:`flaky_metric` fail (as a metric without its weights would).
FLAKY_ENV = "PANOSCAN_TEST_METRIC_FAIL"


def flaky_metric(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean prediction over the mask (full reference); raises while ``$PANOSCAN_TEST_METRIC_FAIL`` is set.

    Stands in for a metric whose weights are missing: it fails with an install hint until "installed".
    """
    import os

    from panoscan.errors import MissingDependencyError

    if os.environ.get(FLAKY_ENV):
        raise MissingDependencyError("test-flaky weights missing: run panoscan weights install test-flaky")
    p = np.asarray(pred, dtype=np.float64)
    return float(p[mask].mean() if mask is not None else p.mean())


def undefined_metric(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Always NaN with a :class:`MetricWarning` saying why (as BRISQUE without a large enough rectangle)."""
    import math
    import warnings

    from benchmark.metrics.full_reference import MetricWarning

    warnings.warn("test-undefined: no region of 10**9 pixels in the mask; the value is NaN", MetricWarning,
                  stacklevel=2)
    return math.nan


def _metric(name: str, fn: Any, higher: bool, rng: tuple[float, float], kind: str) -> Any:
    from benchmark.metrics.base import Metric

    return Metric(name=name, fn=fn, higher_is_better=higher, range=rng, kind=kind)  # type: ignore[arg-type]


TEST_MAE = _metric("test-mae", mean_abs_error, False, (0.0, 1.0), "full_reference")
TEST_VALID = _metric("test-valid", masked_fraction, True, (0.0, 1.0), "reference_free")
TEST_TRAJ = _metric("test-traj", trajectory_length_gap, False, (0.0, 180.0), "trajectory")
TEST_FLAKY = _metric("test-flaky", flaky_metric, True, (0.0, 1.0), "full_reference")
TEST_UNDEFINED = _metric("test-undefined", undefined_metric, False, (0.0, 1.0), "full_reference")
#: ``test-mae`` after a change of its values (register it as "test-mae" to see stored results scored again)
TEST_MAE_V2 = dataclasses.replace(TEST_MAE, version="2")

#: name -> ``module:attr`` of every test metric.
TEST_METRICS: dict[str, str] = {"test-mae": f"{__name__}:TEST_MAE", "test-valid": f"{__name__}:TEST_VALID",
                                "test-traj": f"{__name__}:TEST_TRAJ", "test-flaky": f"{__name__}:TEST_FLAKY",
                                "test-undefined": f"{__name__}:TEST_UNDEFINED"}


def register_test_methods(metrics: bool = True) -> list[str]:
    """Register every test double (and, with ``metrics``, the test metrics), replacing earlier ones."""
    from panoscan import registry

    for name, ref in TEST_METHODS.items():
        registry.register("methods", name, ref, replace=True)
    if metrics:
        for name, ref in TEST_METRICS.items():
            registry.register("metrics", name, ref, replace=True)
    return list(TEST_METHODS)


def unregister_test_methods() -> None:
    """Remove the test doubles and test metrics from the registry."""
    from panoscan import registry

    for name in TEST_METHODS:
        registry.unregister("methods", name)
    for name in TEST_METRICS:
        registry.unregister("metrics", name)


# ---------------------------------------------------------------------------------------------- tiny data
def _tiny_trajectory(rng: np.random.Generator, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A 1 kHz yaw sweep of ``duration_s``.

    ``panoscan.trajectories.sample_scan("yaw-sweep")`` when that module exists, else a constant 20-40 deg/s
    yaw with a small pitch offset drawn from ``rng``.
    """
    try:
        from panoscan.trajectories import sample_scan
    except ImportError:
        sample_scan = None
    if sample_scan is not None:
        traj = sample_scan("yaw-sweep", rng, duration_s=duration_s)
        return np.asarray(traj.t_us, dtype=np.int64), np.asarray(traj.q, dtype=np.float64)
    from panoscan.geometry import axis_angle_quat, quat_multiply

    t_us = np.arange(0, int(round(duration_s * 1e6)) + 1, 1000, dtype=np.int64)
    speed = np.deg2rad(rng.uniform(20.0, 40.0))
    yaw = axis_angle_quat(np.array([0.0, 1.0, 0.0]), speed * t_us * 1e-6 - 0.5 * speed * duration_s)
    pitch = axis_angle_quat(np.array([1.0, 0.0, 0.0]), np.full(t_us.shape, np.deg2rad(rng.uniform(-5, 5))))
    return t_us, quat_multiply(yaw, pitch)


def _tiny_panorama(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Smooth random texture in [0.05, 0.95] that wraps in longitude (display luma)."""
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    img = np.zeros((h, w))
    for _ in range(8):
        ku, kv = int(rng.integers(1, 9)), rng.uniform(0.5, 6.0)
        img += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * (ku * u + kv * v) + rng.uniform(0, 2 * np.pi))
    img = (img - img.min()) / max(img.max() - img.min(), 1e-9)
    return (0.05 + 0.9 * img).astype(np.float32)


def _sample_bilinear(pano: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    h, w = pano.shape
    x, y = u - 0.5, np.clip(v - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    y1 = np.minimum(y0 + 1, h - 1)
    x0w, x1w = x0 % w, (x0 + 1) % w
    top = pano[y0, x0w] * (1 - fx) + pano[y0, x1w] * fx
    bot = pano[y1, x0w] * (1 - fx) + pano[y1, x1w] * fx
    return top * (1 - fy) + bot * fy


def tiny_events(pano_luma: np.ndarray, camera: Any, t_us: np.ndarray, q: np.ndarray, *,
                threshold: float = 0.15, rate_hz: float = 2000.0) -> np.ndarray:
    """A simple DVS model for tests (not the simulator): log-intensity threshold crossings between frames.

    Frames of the panorama are sampled (bilinear, wrapping in longitude) at ``rate_hz`` along the
    trajectory; each pixel emits one event per ``threshold`` of log-intensity change, at times linearly
    interpolated between the two frames; the reference starts at a random phase so that first events are
    not synchronous. Deterministic for given inputs.
    """
    from panoscan.events import EVENT_DTYPE
    from panoscan.geometry import dir_to_equirect, interpolate_quats, quat_to_matrix

    h, w = pano_luma.shape
    lin = np.clip(pano_luma.astype(np.float64), 0, 1) ** 2.2 + 1e-3
    bear = camera.bearings().reshape(-1, 3)
    t_frames = np.arange(int(t_us[0]), int(t_us[-1]) + 1, int(round(1e6 / rate_hz)), dtype=np.int64)
    Rs = quat_to_matrix(interpolate_quats(t_us, q, t_frames))
    phase = np.random.default_rng(0).uniform(0, threshold, bear.shape[0])
    ref = None
    xs, ys, ts, ps = [], [], [], []
    prev_log = None
    pix = np.arange(bear.shape[0])
    for k, R in enumerate(Rs):
        u, v = dir_to_equirect(bear @ R.T, h, w)
        logi = np.log(_sample_bilinear(lin, u, v))
        if ref is None:
            ref = logi - phase
            prev_log = logi
            continue
        d = logi - ref
        n = np.floor(np.abs(d) / threshold).astype(np.int64)
        hit = n > 0
        if hit.any():
            sign = np.sign(d[hit]).astype(np.int8)
            counts = n[hit]
            idx = np.repeat(pix[hit], counts)
            j = np.concatenate([np.arange(1, c + 1) for c in counts])
            level = ref[idx] + np.repeat(sign, counts) * j * threshold
            a, b = prev_log[idx], logi[idx]
            frac = np.clip(np.where(b != a, (level - a) / np.where(b != a, b - a, 1), 1.0), 0, 1)
            t0, t1 = t_frames[k - 1], t_frames[k]
            ts.append(t0 + np.round(frac * (t1 - t0)).astype(np.int64))
            xs.append(idx % camera.width)
            ys.append(idx // camera.width)
            ps.append(np.repeat(sign, counts))
            ref[hit] += sign * counts * threshold
        prev_log = logi
    ev = np.zeros(sum(len(t) for t in ts), dtype=EVENT_DTYPE)
    if len(ev):
        ev["x"], ev["y"], ev["t"], ev["p"] = (np.concatenate(a) for a in (xs, ys, ts, ps))
        ev = ev[np.argsort(ev["t"], kind="stable")]
    return ev


def make_tiny_dataset(root: str | Any, n_scenes: int = 2, *, seed: int = 0, real: tuple[int, ...] = (),
                      pano_shape: tuple[int, int] = (64, 128), sensor: tuple[int, int] = (64, 48),
                      hfov_deg: float = 60.0, duration_s: float = 1.0, name: str = "tiny",
                      val: tuple[int, ...] = ()) -> Any:
    """Write a tiny dataset folder (docs/FORMAT.md layout) for tests and examples; returns its path.

    Each scene: a ``sensor`` (width, height) pinhole camera, a smooth random ``pano_shape`` panorama as
    ground truth, a ``duration_s`` yaw sweep and events from :func:`tiny_events`; the GT mask is the scan's
    coverage. Scenes whose index is in ``val`` are in the ``val`` split, the others in ``test`` (``train``
    is empty). Scenes whose index is in ``real`` are flagged as real captures (root attribute ``real``).
    ``manifest.json`` lists every scene as ``complete`` with its file's sha256, as ``panoscan generate`` does.
    The root attributes mimic ``panoscan generate``'s (scan parameters, simulator parameters, generation
    config, source metadata), so tests can check what a method may see of them.
    """
    import json
    from pathlib import Path

    from panoscan.format import SceneWriter
    from panoscan.geometry import Camera, coverage_mask

    root = Path(root)
    (root / "scenes").mkdir(parents=True, exist_ok=True)
    (root / "splits").mkdir(exist_ok=True)
    camera = Camera.pinhole(sensor[0], sensor[1], hfov_deg)
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    seeds = np.random.SeedSequence(seed).spawn(n_scenes)
    for k in range(n_scenes):
        rng = np.random.default_rng(seeds[k])
        sid = f"tiny{k:04d}"
        split = "val" if k in val else "test"
        pano = _tiny_panorama(rng, *pano_shape)
        t_us, q = _tiny_trajectory(rng, duration_s)
        ev = tiny_events(pano, camera, t_us, q)
        mask = coverage_mask(camera, q, *pano_shape)
        with SceneWriter(root / "scenes" / f"{sid}.h5", width=camera.width, height=camera.height) as wr:
            wr.write_events(ev)
            wr.write_trajectory(t_us, q)
            wr.write_calibration(camera)
            wr.write_gt(pano, mask)
            wr.set_attrs(scene_id=sid, split=split, seed=int(seeds[k].generate_state(1)[0]), scene_index=k,
                         real=bool(k in real), scan_preset="yaw-sweep", sensor_preset="pinhole-tiny",
                         sensor="pinhole-tiny",
                         scan={"preset": "yaw-sweep", "params": {"duration_s": float(duration_s),
                                                                 "t0_us": int(t_us[0]), "t1_us": int(t_us[-1])}},
                         simulator={"pos_threshold": 0.15, "neg_threshold": 0.15, "model": "tiny_events"},
                         generate_config={"seed": int(seed), "n_scenes": int(n_scenes), "scan": "yaw-sweep"},
                         source={"kind": "tiny", "id": sid, "sha256": "", "meta": {"pano_mean": float(pano.mean())}})
        splits[split].append(sid)
    for split, ids in splits.items():
        (root / "splits" / f"{split}.txt").write_text("".join(f"{i}\n" for i in ids))
    from panoscan.format import file_sha256

    scenes = {i: {"scene_id": i, "split": k, "status": "complete", "file": f"scenes/{i}.h5",
                  "sha256": file_sha256(root / "scenes" / f"{i}.h5")} for k, v in splits.items() for i in v}
    (root / "manifest.json").write_text(json.dumps(
        {"schema_version": 1, "name": name, "seed": seed, "config_hash": f"tiny-{seed}-{n_scenes}",
         "counts": {k: len(v) for k, v in splits.items()}, "scenes": dict(sorted(scenes.items()))}, indent=2))
    return root
