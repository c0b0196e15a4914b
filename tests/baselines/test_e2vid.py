"""E2VID+ baselines: voxel grid, network, checkpoint loading (ours and the official layouts), stitching."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

torch = pytest.importorskip("torch")
cv2 = pytest.importorskip("cv2")

from baselines.e2vid.checkpoint import CheckpointLoadError, load_model, map_official_keys  # noqa: E402
from baselines.e2vid.model import E2VIDNet, NetConfig  # noqa: E402
from baselines.e2vid.voxel import count_windows, normalise_voxel, voxel_grid  # noqa: E402
from panoscan.errors import PanoScanError  # noqa: E402

EV = np.dtype([("x", np.uint16), ("y", np.uint16), ("t", np.int64), ("p", np.int8)])


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _events(rows):
    ev = np.zeros(len(rows), EV)
    for k, (x, y, t, p) in enumerate(rows):
        ev[k] = (x, y, t, p)
    return ev


# ------------------------------------------------------------------------------------------------- voxel
def test_voxel_grid_matches_a_hand_computed_case():
    # B = 3 over t in [0, 10]: tau = 2 t / 10 -> 0, 0.6, 2.0, 1.5
    ev = _events([(0, 0, 0, 1), (1, 1, 3, -1), (2, 0, 10, 1), (2, 1, 7.5, 1)][:2] + [(2, 1, 8, 1), (2, 0, 10, 1)])
    # tau: 0 -> bin 0 (+1); 0.6 -> bins 0/1 (-0.4, -0.6); 1.6 -> bins 1/2 (+0.4, +0.6); 2 -> bin 2 (+1)
    v = voxel_grid(ev, 3, 2, 3)
    want = np.zeros((3, 2, 3), np.float32)
    want[0, 0, 0] = 1
    want[0, 1, 1], want[1, 1, 1] = -0.4, -0.6
    want[1, 1, 2], want[2, 1, 2] = 0.4, 0.6
    want[2, 0, 2] = 1
    np.testing.assert_allclose(v, want, atol=1e-6)
    assert v.dtype == np.float32
    # every event's polarity is spread, never lost: the bins sum to the polarity sum
    assert v.sum() == pytest.approx(float(ev["p"].sum()))
    np.testing.assert_allclose(voxel_grid(ev, 1, 2, 3)[0].sum(), 2.0)
    assert not voxel_grid(ev[:0], 5, 2, 3).any()
    with pytest.raises(PanoScanError, match="outside"):
        voxel_grid(ev, 3, 2, 2)
    with pytest.raises(PanoScanError, match="num_bins"):
        voxel_grid(ev, 0, 2, 3)


def test_normalise_voxel_and_windows():
    v = np.zeros((2, 2, 2), np.float32)
    v[0, 0, 0], v[1, 1, 1] = 1.0, 3.0
    n = normalise_voxel(v)
    assert n[v != 0].mean() == pytest.approx(0) and n[v != 0].std() == pytest.approx(1) and not n[v == 0].any()
    assert v[1, 1, 1] == 3.0  # the input is untouched
    np.testing.assert_array_equal(count_windows(10, 4), [0, 4, 8, 10])
    np.testing.assert_array_equal(count_windows(100, 4, max_windows=5), [0, 20, 40, 60, 80, 100])
    assert len(count_windows(0, 4)) == 1
    with pytest.raises(PanoScanError):
        count_windows(10, 0)


# ---------------------------------------------------------------------------------------------- network
def test_recurrent_forward_and_backward_on_tiny_data():
    torch.manual_seed(0)
    net = E2VIDNet(NetConfig(base_channels=4, num_encoders=3))
    x = torch.randn(2, 5, 13, 21)  # not a multiple of 8: padded inside, cropped back
    out, st = net(x)
    assert out.shape == (2, 1, 13, 21) and len(st) == 3
    out2, st2 = net(x, st)
    assert not torch.allclose(out, out2)  # the state carries over
    loss = (out2 - 0.5).pow(2).mean()
    loss.backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert net.encoders[0].lstm.gates.weight.grad.abs().sum() > 0  # gradients reach the recurrent gates
    with pytest.raises(PanoScanError, match="N x 5"):
        net(torch.zeros(1, 3, 8, 8))
    sig = E2VIDNet(NetConfig(base_channels=4, final_activation="sigmoid"))(x)[0]
    assert sig.min() >= 0 and sig.max() <= 1


# ------------------------------------------------------------------------------------------ checkpoints
def _official_names(state):
    """Our keys renamed by hand into the official layout (rpg_e2vid / event_cnn_minimal)."""
    out = {}
    for k, v in state.items():
        parts = k.split(".")
        if parts[0] == "head":
            name = f"head.conv2d.{parts[1]}"
        elif parts[0] == "encoders" and parts[2] == "down":
            name = f"encoders.{parts[1]}.conv.conv2d.{parts[3]}"
        elif parts[0] == "encoders":
            name = f"encoders.{parts[1]}.recurrent_block.Gates.{parts[4]}"
        elif parts[0] == "decoders":
            name = f"decoders.{parts[1]}.conv2d.{parts[3]}"
        elif parts[0] == "pred":
            name = f"pred.conv2d.{parts[1]}"
        else:
            name = k
        out["unetrecurrent." + name] = v.clone()
    return out


def _same_output(a, b):
    x = torch.randn(1, a.cfg.num_bins, 16, 24, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        return torch.allclose(a(x)[0], b(x)[0], atol=1e-6)


def test_our_checkpoint_round_trips(tmp_path):
    from benchmark.training.checkpoints import save_checkpoint

    torch.manual_seed(0)
    cfg = NetConfig(base_channels=4, num_encoders=2, num_residual_blocks=1)
    net = E2VIDNet(cfg)
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, net.state_dict(), {"checkpoint_config": {"net": cfg.to_dict()}})
    model, info = load_model(path)
    assert info["format"] == "panoscan" and model.cfg == cfg and _same_output(net, model)
    from panoscan.errors import MissingDependencyError

    with pytest.raises(MissingDependencyError, match="checkpoint=PATH"):
        load_model(tmp_path / "missing.safetensors")


def test_official_rpg_layout_loads_with_weights_only(tmp_path):
    torch.manual_seed(0)
    ours = E2VIDNet(NetConfig(base_channels=4, num_encoders=3, final_activation="sigmoid", normalise_input=True))
    sd = _official_names(ours.state_dict())
    assert "unetrecurrent.encoders.1.recurrent_block.Gates.weight" in sd
    assert set(map_official_keys(sd)) == set(ours.state_dict())
    path = tmp_path / "E2VID_lightweight.pth.tar"
    torch.save({"arch": "E2VIDRecurrent", "model": {"num_bins": 5, "num_encoders": 3}, "state_dict": sd}, path)
    model, info = load_model(path)
    assert info["format"] == "rpg_e2vid"
    assert model.cfg.final_activation == "sigmoid" and model.cfg.normalise_input
    assert model.cfg.base_channels == 4 and model.cfg.num_encoders == 3 and _same_output(ours, model)


def test_official_event_cnn_minimal_layout_with_a_pickled_config(tmp_path, monkeypatch):
    # E2VID+ checkpoints pickle the trainer's ConfigParser: it must be read as data, never run
    mod = types.ModuleType("parse_config")

    class ConfigParser:
        def __init__(self, config):
            self._config = config

    ConfigParser.__module__ = "parse_config"
    ConfigParser.__qualname__ = "ConfigParser"
    mod.ConfigParser = ConfigParser
    monkeypatch.setitem(sys.modules, "parse_config", mod)
    torch.manual_seed(0)
    ours = E2VIDNet(NetConfig(base_channels=4, num_bins=5))
    cfg = ConfigParser({"arch": {"type": "E2VIDRecurrent", "args": {"unet_kwargs": {"final_activation": ""}}}})
    path = tmp_path / "e2vid_plus.pth"
    torch.save({"arch": "E2VIDRecurrent", "epoch": 3, "config": cfg,
                "state_dict": {"module." + k: v for k, v in _official_names(ours.state_dict()).items()}}, path)
    monkeypatch.delitem(sys.modules, "parse_config")  # the loader cannot import the class: inert stand-in
    model, info = load_model(path)
    assert info["format"] == "event_cnn_minimal" and model.cfg.final_activation == "none"
    assert not model.cfg.normalise_input and _same_output(ours, model)
    bad = dict(_official_names(ours.state_dict()))
    bad["unetrecurrent.encoders.0.recurrent_block.reset_gate.weight"] = torch.zeros(1)
    torch.save({"arch": "x", "model": {}, "state_dict": bad}, tmp_path / "gru.pth")
    with pytest.raises(CheckpointLoadError, match="reset_gate"):
        load_model(tmp_path / "gru.pth")


# ------------------------------------------------------------------------------------------- stitching
def _textured_pano(h=256, w=512, seed=0):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    img = gaussian_filter(rng.random((h, w)), 2.0, mode="wrap")
    blocks = np.kron(rng.random((h // 16, w // 16)), np.ones((16, 16)))
    img = 0.5 * (img - img.min()) / np.ptp(img) + 0.5 * blocks
    return (img / img.max()).astype(np.float32)


def _views(pano, cam, Rs):
    from baselines.e2vid.project import _bilinear
    from panoscan.geometry import dir_to_equirect

    b = cam.bearings().reshape(-1, 3)
    out = []
    for R in Rs:
        u, v = dir_to_equirect(b @ R.T, *pano.shape)
        out.append(_bilinear(pano.astype(np.float64), u - 0.5, v - 0.5).reshape(cam.height, cam.width))
    return out


@pytest.mark.parametrize("matcher", ["range", pytest.param("all", marks=pytest.mark.slow)])
def test_stitching_recovers_a_known_panorama_after_the_gauge_fit(matcher):
    from baselines.e2vid.project import render_equirect
    from baselines.e2vid.stitch import register_views
    from benchmark.gauge import fit_gauge, to_gt_frame
    from panoscan.geometry import Camera, axis_angle_quat, matrix_to_quat, quat_multiply, quat_to_matrix

    pano = _textured_pano()
    cam = Camera.pinhole(120, 90, 62)
    n = 6
    yaw = np.deg2rad(-20 + 9.0 * np.arange(n))
    q_gt = quat_multiply(axis_angle_quat(np.array([0.0, 1.0, 0.0]), yaw),
                         axis_angle_quat(np.array([1.0, 0.0, 0.0]), np.full(n, 0.1)))
    R_gt = quat_to_matrix(q_gt)
    res = register_views(_views(pano, cam, R_gt), matcher=matcher)
    assert len(res.indices) == n
    s = res.scale
    cams = []
    for K in res.K:
        Ks = K.copy()
        Ks[:2, :2] /= s
        Ks[:2, 2] = (Ks[:2, 2] + 0.5) / s - 0.5
        cams.append(Camera(cam.width, cam.height, Ks))
        assert Ks[0, 0] == pytest.approx(cam.fx, rel=0.03)  # the stitcher's focal is the true one
    R = np.einsum("ji,njk->nik", res.R[0], res.R)
    luma, mask = render_equirect(_views(pano, cam, R_gt), cams, R, pano.shape)
    t = np.arange(n, dtype=np.int64) * 100_000
    fit = fit_gauge(t, matrix_to_quat(R), t, q_gt)
    al, am = to_gt_frame(luma, mask, fit.R0)
    assert am.mean() > 0.06  # ~107 x 50 deg of the sphere
    mse = float(np.mean((al[am] - pano[am]) ** 2))
    assert 10 * np.log10(1 / mse) > 22.0
    flat = float(np.mean((pano[am] - pano[am].mean()) ** 2))
    assert mse < 0.2 * flat


def test_stitch_failure_names_the_status():
    from baselines.e2vid.stitch import StitchError, register_views

    with pytest.raises(StitchError, match="ERR_NEED_MORE_IMGS") as info:
        register_views([np.zeros((48, 64))])
    assert info.value.status == "ERR_NEED_MORE_IMGS"
    with pytest.raises(StitchError, match="ERR_NEED_MORE_IMGS"):  # featureless views
        register_views([np.full((48, 64), 0.5), np.full((48, 64), 0.5), np.full((48, 64), 0.5)])


def test_ecc_registration_of_smooth_small_views():
    from baselines.e2vid.plugin import ecc_register
    from panoscan.geometry import Camera, axis_angle_quat, quat_to_matrix

    rng = np.random.default_rng(3)
    from scipy.ndimage import gaussian_filter

    pano = gaussian_filter(rng.random((64, 128)), 3.0, mode="wrap").astype(np.float32)
    cam = Camera.pinhole(64, 48, 60)
    R_gt = quat_to_matrix(axis_angle_quat(np.array([0.0, 1.0, 0.0]), np.deg2rad([0.0, 4.0, 8.0])))
    rel = np.einsum("ji,njk->nik", R_gt[0], R_gt)
    for model in ("translation", "homography"):
        R = ecc_register(_views(pano, cam, R_gt), cam.K, model=model)
        err = [np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))) for a, b in zip(R, rel)]
        assert max(err) < 1.0, model


# ------------------------------------------------------------------------------------------ the plugins
@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from benchmark.testing import make_tiny_dataset

    root = make_tiny_dataset(tmp_path_factory.mktemp("e2vid"), n_scenes=1, seed=7)
    return root / "scenes" / "tiny0000.h5"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from benchmark.training.checkpoints import save_checkpoint

    torch.manual_seed(0)
    cfg = NetConfig(base_channels=4)
    path = tmp_path_factory.mktemp("ck") / "net.safetensors"
    save_checkpoint(path, E2VIDNet(cfg).state_dict(), {"checkpoint_config": {"net": cfg.to_dict()}})
    return path


def test_gtpose_variant_projects_frames_with_gt_poses(tiny_scene, tiny_ckpt):
    from baselines.e2vid import E2VIDGTPose, E2VIDStitch
    from benchmark.api import Scene
    from panoscan.format import Scene as SceneFile

    assert E2VIDGTPose.uses_gt_poses and not E2VIDStitch.uses_gt_poses
    with SceneFile(tiny_scene) as f:
        gm = f.gt_mask.astype(bool)
    m = E2VIDGTPose({"checkpoint": str(tiny_ckpt), "events_per_pixel": 0.1})
    with Scene(tiny_scene, pano_shape=gm.shape, allow_gt_poses=True) as sc:
        out = m.reconstruct(sc).validated(gm.shape)
    assert out.trajectory is None and out.extra["frames_projected"] > 5
    assert (out.mask & gm).sum() > 0.8 * gm.sum() and (out.mask & ~gm).sum() < 0.2 * gm.sum()
    assert {"voxelise", "network", "render"} <= set(m.stage_timings)
    with pytest.raises(PanoScanError, match="registration"):
        E2VIDStitch({"registration": "magic"})


def test_select_views_spacing():
    from baselines.e2vid.plugin import select_views

    t = np.arange(100, dtype=np.int64) * 10_000  # 1 s of frames
    idx = select_views(t, first=8, every_us=200_000, min_views=4, max_views=40)
    assert idx[0] == 8 and idx[-1] == 99 and len(idx) == 5 and np.all(np.diff(idx) > 0)
    assert len(select_views(t[:6], first=8, every_us=1e9, min_views=4, max_views=4)) == 4


def test_rotation_flow_is_exact_for_a_pure_rotation():
    from baselines.e2vid.train import rotation_flow
    from panoscan.geometry import Camera, axis_angle_quat, quat_to_matrix

    cam = Camera.pinhole(40, 30, 60)
    grid, ok = rotation_flow(cam, np.eye(3), np.eye(3), 4, 2, 16)
    ys, xs = np.mgrid[0:16, 0:16]
    np.testing.assert_allclose(grid[..., 0], (xs + 0.5) / 16 * 2 - 1, atol=1e-5)
    assert ok.all()
    R = quat_to_matrix(axis_angle_quat(np.array([0.0, 1.0, 0.0]), np.deg2rad(3.0)))
    grid2, ok2 = rotation_flow(cam, np.eye(3), R, 4, 2, 16)
    # a pinhole camera: the previous pixel is the infinite homography K R_prev^T R_cur K^-1 of the current one
    hom = cam.K @ R @ np.linalg.inv(cam.K)
    p = np.stack([xs + 4.0, ys + 2.0, np.ones_like(xs, dtype=float)], axis=-1) @ hom.T
    px, py = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    np.testing.assert_allclose(((grid2[..., 0] + 1) / 2 * 16 - 0.5 + 4)[ok2], px[ok2], atol=1e-3)
    np.testing.assert_allclose(((grid2[..., 1] + 1) / 2 * 16 - 0.5 + 2)[ok2], py[ok2], atol=1e-3)
    assert 0.5 < ok2.mean() < 1.0  # ~2 px of the crop leave it
