"""Contract of every registered method, and of the Method / Scene / Reconstruction API."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from benchmark import Method, Reconstruction, ReconstructionError, Scene
from benchmark.api import GT_POSE_ATTRS, PUBLIC_ATTRS, GTPoseAccessError, timer
from benchmark.gauge import align_to_gt
from benchmark.testing import PeekingMethod, make_tiny_dataset
from panoscan import registry
from panoscan.errors import PanoScanError
from panoscan.format import Scene as SceneFile

PANO = (64, 128)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n_scenes=1, seed=7)
    path = root / "scenes" / "tiny0000.h5"
    with SceneFile(path) as f:
        gt_mask = f.gt_mask.astype(bool)
        n_events = f.num_events
    assert n_events > 1000  # the builder made a scan with events
    return path, gt_mask


def test_tiny_scene_is_what_the_tests_assume(tiny):
    path, gt_mask = tiny
    with SceneFile(path) as f:
        assert (f.width, f.height) == (64, 48)
        assert f.gt_luma.shape == PANO
        assert 0.01 < gt_mask.mean() < 0.5
        assert 0.9e6 < f.t_range_us[1] - f.t_range_us[0] <= 1.0e6


@pytest.mark.parametrize("name", registry.names("methods"))
def test_registered_method_contract(name, tiny):
    path, gt_mask = tiny
    cls = registry.get("methods", name)
    assert isinstance(cls, type) and issubclass(cls, Method)
    assert cls.name == name
    assert isinstance(cls.uses_gt_poses, bool)
    assert isinstance(cls.requires, tuple) and all(isinstance(r, str) for r in cls.requires)
    assert isinstance(cls.version, str) and cls.version
    assert cls.cost in ("fast", "slow")  # make demo benches the fast ones
    assert dataclasses.is_dataclass(cls.Config)
    assert cls.Config.__dataclass_params__.frozen
    method = cls()
    assert cls(dataclasses.asdict(method.config)).config == method.config  # dict configs round-trip
    json.dumps(method.describe())

    with Scene(path, pano_shape=PANO, allow_gt_poses=cls.uses_gt_poses, method_name=name) as scene:
        assert not hasattr(scene, "gt_luma") and not hasattr(scene, "gt_mask")
        method.setup()
        recon = method.reconstruct(scene)
        method.teardown()
    assert isinstance(recon, Reconstruction)
    out = recon.validated(PANO)
    assert out.luma.shape == PANO and out.luma.dtype == np.float32
    assert np.isfinite(out.luma).all() and out.luma.min() >= 0 and out.luma.max() <= 1
    assert out.mask.shape == PANO and out.mask.dtype == bool and out.mask.any()
    # a method's valid region must overlap the scanned region, in the ground truth's frame: a method that
    # returns its own trajectory (and no GT poses) is gauge-aligned first, as the harness scores it
    mask = out.mask
    if out.trajectory is not None and not cls.uses_gt_poses:
        with SceneFile(path) as f:
            _, mask, fit = align_to_gt(out.luma, out.mask, out.trajectory, f.trajectory)
        assert fit.n_poses > 0
    assert (mask & gt_mask).sum() >= 0.5 * gt_mask.sum()
    for k, v in {**method.stage_timings, **out.timings}.items():
        assert isinstance(k, str) and v >= 0
    json.dumps(out.extra)


@pytest.mark.parametrize("name", registry.names("methods"))
def test_methods_without_gt_poses_never_read_them(name, tiny):
    """A method that does not declare uses_gt_poses must run on a scene that hides the poses."""
    cls = registry.get("methods", name)
    if cls.uses_gt_poses:
        return
    with Scene(tiny[0], pano_shape=PANO, allow_gt_poses=False, method_name=name) as scene:
        cls().reconstruct(scene).validated(PANO)


def test_gt_pose_access_is_refused_without_declaration(tiny):
    with Scene(tiny[0], pano_shape=PANO, allow_gt_poses=False, method_name="method 'x'") as scene:
        with pytest.raises(GTPoseAccessError, match="uses_gt_poses"):
            _ = scene.trajectory
        with pytest.raises(GTPoseAccessError):
            scene.rotations_at(np.array([0]))
        with pytest.raises(GTPoseAccessError):
            PeekingMethod().reconstruct(scene)
        assert len(scene.events()) > 0 and scene.event_io_s > 0
    with Scene(tiny[0], pano_shape=PANO, allow_gt_poses=True) as scene:
        t, q = scene.trajectory
        assert t.dtype == np.int64 and q.shape == (len(t), 4)
        assert scene.rotations_at(t[:3]).shape == (3, 3, 3)


def _leaves(value, seen=None):
    """Every dict, list and array inside a value (camera-like objects through to_dict / __dict__)."""
    seen = [] if seen is None else seen
    if hasattr(value, "to_dict") and callable(value.to_dict):
        value = value.to_dict()
    elif hasattr(value, "__dict__") and not isinstance(value, type):
        value = dict(vars(value))
    seen.append(value)
    if isinstance(value, dict):
        for k, v in value.items():
            seen.append(k)
            _leaves(v, seen)
    elif isinstance(value, (list, tuple)):
        for v in value:
            _leaves(v, seen)
    return seen


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.size > 1 and np.allclose(a, b)
    try:
        return bool(a == b)
    except Exception:
        return False


def test_scene_without_gt_poses_hides_scan_trajectory_and_ground_truth(tiny):
    """No public attribute of a non-GT method's Scene holds scan parameters, generation config or GT."""
    path, _ = tiny
    with SceneFile(path) as f:
        raw = f.attrs
        t_us, q = f.trajectory
        gt, gm = f.gt_luma, f.gt_mask
    secrets = {k: raw[k] for k in ("scan", "scan_preset", "generate_config", "simulator", "seed", "source",
                                   "scene_index", "git_hash", "created")}
    assert isinstance(secrets["scan"], dict) and secrets["scan"]["params"]  # the tiny scene carries them
    with Scene(path, pano_shape=PANO, allow_gt_poses=False) as scene:
        assert set(scene.attrs) <= set(PUBLIC_ATTRS) and scene.attrs["scene_id"] == "tiny0000"
        scene.attrs["split"] = "changed"  # a copy
        assert scene.attrs["split"] == "test"
        visible = []
        for name in dir(scene):
            if name.startswith("_"):
                continue
            try:
                value = getattr(scene, name)
            except GTPoseAccessError:
                continue
            if callable(value):
                if name == "rotations_at":
                    with pytest.raises(GTPoseAccessError):
                        value(t_us[:2])
                continue
            visible += _leaves(value)
    for name, secret in secrets.items():
        if isinstance(secret, (dict, list, str)):  # small numbers (an index, a seed) may match by chance
            assert not any(_same(v, secret) for v in visible), name
        assert name not in [v for v in visible if isinstance(v, str)], name  # nor under its key
    for array in (t_us, q, gt, gm):
        assert not any(_same(v, array) for v in visible)
    # a GT-pose method sees the scan too, but still no generation config, seed or source
    with Scene(path, pano_shape=PANO, allow_gt_poses=True) as scene:
        assert set(scene.attrs) <= set(PUBLIC_ATTRS + GT_POSE_ATTRS) and scene.attrs["scan"] == secrets["scan"]
        assert "generate_config" not in scene.attrs and "seed" not in scene.attrs


def test_scene_exposes_events_and_calibration(tiny):
    path, _ = tiny
    with Scene(path, pano_shape=PANO) as scene, SceneFile(path) as f:
        assert scene.scene_id == "tiny0000"
        assert scene.pano_shape == PANO
        assert scene.sensor_shape == (48, 64)
        assert scene.num_events == f.num_events
        assert abs(scene.duration - (f.t_range_us[1] - f.t_range_us[0]) * 1e-6) < 1e-9
        assert scene.camera.width == 64
        chunks = list(scene.iter_events(1000))
        assert sum(len(c) for c in chunks) == scene.num_events
        t0, t1 = f.t_range_us
        mid = (t0 + t1) // 2
        part = scene.events(t0, mid)
        assert len(part) and part["t"].max() < mid


def test_accumulate_is_an_event_image_of_the_scan(tiny):
    path, gt_mask = tiny
    cls = registry.get("methods", "accumulate")
    with Scene(path, pano_shape=PANO, allow_gt_poses=True) as scene:
        recon = cls().reconstruct(scene)
        out = recon.validated(PANO)
        assert recon.extra["events_mapped"] == scene.num_events  # events, not pixels
        assert recon.extra["pixels_with_events"] == int((out.luma > 0).sum()) < scene.num_events
        out_ev = cls({"mask": "events"}).reconstruct(scene).validated(PANO)
        signed = cls({"signed": True}).reconstruct(scene).validated(PANO)
    inter = (out.mask & gt_mask).sum() / (out.mask | gt_mask).sum()
    assert inter > 0.9  # mask=coverage is the scan's coverage
    near = binary_dilation(gt_mask, iterations=2)  # bilinear votes spill over the boundary by a pixel
    assert out.luma[~near].max() == 0  # no events land outside what the camera saw
    assert out.luma.max() == 1.0 and 0.5 < (out.luma >= 1).sum() / (out.luma > 0).sum() * 100 < 2.5
    assert out_ev.mask.sum() < out.mask.sum() + 1 and (out_ev.luma[out_ev.mask] > 0).all()
    assert abs(float(np.median(signed.luma[~signed.mask | (signed.luma == 0.5)])) - 0.5) < 1e-6
    with pytest.raises(PanoScanError, match="percentile"):
        cls({"percentile": 0})
    with pytest.raises(PanoScanError, match="mask"):
        cls({"mask": "nope"})


def test_gray_is_constant():
    cls = registry.get("methods", "gray")
    assert cls.uses_gt_poses is False
    with pytest.raises(PanoScanError, match="value"):
        cls({"value": 1.5})


# ------------------------------------------------------------------------------- Reconstruction contract
def _r(luma, mask=None, **kw):
    return Reconstruction(luma=luma, mask=mask, **kw)


def test_reconstruction_validation_rejects_bad_output():
    ok = np.full(PANO, 0.5, np.float32)
    with pytest.raises(ReconstructionError, match="shape"):
        _r(ok[:10]).validated(PANO)
    with pytest.raises(ReconstructionError, match="float"):
        _r(np.zeros(PANO, np.uint8)).validated(PANO)
    bad = ok.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ReconstructionError, match="non-finite"):
        _r(bad).validated(PANO)
    with pytest.raises(ReconstructionError, match=r"\[0, 1\]"):
        _r(ok * 3).validated(PANO)
    with pytest.raises(ReconstructionError, match="mask"):
        _r(ok, np.ones((3, 3), bool)).validated(PANO)
    with pytest.raises(ReconstructionError, match="mask"):
        _r(ok, np.full(PANO, 0.5)).validated(PANO)
    with pytest.raises(ReconstructionError, match="trajectory"):
        _r(ok, trajectory=(np.array([0, 1]), np.ones((2, 3)))).validated(PANO)
    with pytest.raises(ReconstructionError, match="unit"):
        _r(ok, trajectory=(np.array([0, 1]), np.ones((2, 4)))).validated(PANO)
    with pytest.raises(ReconstructionError, match="timing"):
        _r(ok, timings={"x": -1}).validated(PANO)


def test_reconstruction_validation_normalises():
    luma = np.linspace(-1e-6, 1 + 1e-6, PANO[0] * PANO[1]).reshape(PANO)  # float64, tiny excursions
    out = _r(luma, np.ones(PANO, np.uint8), trajectory=(np.array([0, 5], np.int32),
                                                       np.array([[2.0, 0, 0, 0], [1.0, 0, 0, 0]]) / [[2], [1]]),
             timings={"a": 1}).validated(PANO)
    assert out.luma.dtype == np.float32 and out.luma.min() == 0 and out.luma.max() == 1
    assert out.mask.dtype == bool and out.mask.all()
    assert out.trajectory[0].dtype == np.int64 and out.timings == {"a": 1.0}
    assert _r(luma.clip(0, 1)).validated(PANO).mask.all()  # no mask = all valid
    assert luma.min() < 0  # the caller's array is untouched


def test_method_config_handling():
    cls = registry.get("methods", "gray")
    assert cls().config.value == 0.5
    assert cls({"value": "0.25"}).config.value == 0.25
    assert cls(cls.Config(value=0.75)).config.value == 0.75
    with pytest.raises(PanoScanError, match="valu"):
        cls({"valeu": 0.3})
    with pytest.raises(PanoScanError, match="config"):
        cls(42)


def test_timer_and_stage_accumulate():
    into: dict[str, float] = {}
    with timer("a", into):
        pass
    with timer("a", into):
        sum(range(10000))
    assert set(into) == {"a"} and into["a"] > 0
    m = registry.get("methods", "gray")()
    with m.stage("x"):
        pass
    assert "x" in m.stage_timings
