"""E2Pano: the spherical mapping, the augmentations, the enhancement module, training, checkpoints."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from baselines.e2pano.features import mirror, network_inputs, yaw_shift
from baselines.e2pano.mapping import (
    MappingConfig,
    density_ratio,
    event_image,
    finalize,
    map_chunk,
    map_stream,
    physics_channel,
    pixel_dirs,
)
from panoscan.errors import PanoScanError
from panoscan.geometry import Camera, axis_angle_quat, event_map, quat_multiply, quat_to_matrix

EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")])


def _events(x, y, t, p):
    ev = np.zeros(len(x), EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"], ev["p"] = x, y, t, p
    return ev


def _yaw_traj(deg_per_s: float, duration_s: float = 1.0, start_deg: float = 0.0, n: int = 101):
    t = np.linspace(0, duration_s * 1e6, n).astype(np.int64)
    ang = np.deg2rad(start_deg + deg_per_s * t * 1e-6)
    q = axis_angle_quat(np.array([0.0, 1.0, 0.0]), ang)
    return t, q


# ------------------------------------------------------------------------------------------ mapping
def test_synthetic_event_lands_at_the_right_pixel_with_the_right_V():
    cam = Camera.pinhole(64, 48, 60.0)
    H, W = 32, 64
    t, q = _yaw_traj(0.0, start_deg=90.0)  # looking along +x: u = 3W/4
    cx, cy = int(round(cam.cx)), int(round(cam.cy))
    ev = _events([cx], [cy], [500_000], [1])
    sums = map_chunk(ev, cam, t, q, H, W, batch=1)
    smap = finalize(sums, 1)
    b = cam.bearings()[cy, cx]
    d = quat_to_matrix(q[0]) @ b
    phi, theta = math.atan2(d[0], d[2]), math.asin(d[1])
    row, col = int((theta / math.pi + 0.5) * H), int((phi / (2 * math.pi) + 0.5) * W)
    assert (row, col) == (H // 2, 3 * W // 4) or abs(col - 3 * W // 4) <= 1
    assert smap.count[row, col] == 1 and smap.count.sum() == 1
    assert smap.polarity[row, col] == 1
    np.testing.assert_allclose(smap.V[:, row, col], d / np.linalg.norm(d), atol=1e-6)
    # empty pixels hold their centre's unit vector
    np.testing.assert_allclose(smap.V[:, 0, 0], pixel_dirs(H, W)[:, 0, 0], atol=1e-6)


def test_mapping_matches_the_geometry_event_map_and_streams_in_chunks():
    cam = Camera.pinhole(64, 48, 60.0)
    rng = np.random.default_rng(0)
    n = 20_000
    t_ev = np.sort(rng.integers(0, 1_000_000, n))
    ev = _events(rng.integers(0, 64, n), rng.integers(0, 48, n), t_ev, rng.choice([-1, 1], n))
    t, q = _yaw_traj(40.0)
    H, W = 64, 128
    sums = map_chunk(ev, cam, t, q, H, W, batch=100)
    ref = event_map(ev, cam, t, q, H, W, signed=True, bilinear=False, batch=100)
    # the polynomial atan moves an event across a pixel border only within 1e-5 rad of it
    assert np.abs(sums[0] - ref).sum() <= 2 * 0.002 * n
    assert sums[1].sum() == n
    cfg = MappingConfig(height=H, batch=100, chunk=3000)
    chunks = [ev[s:s + cfg.chunk_events] for s in range(0, n, cfg.chunk_events)]
    np.testing.assert_allclose(map_stream(chunks, cam, (t, q), cfg), sums, atol=1e-9)
    np.testing.assert_allclose(map_chunk(ev, cam, t, q, H, W, batch=100, threads=1), sums, atol=1e-9)


def test_motion_channel_is_the_polarity_signed_by_the_sweep_direction():
    cam = Camera.pinhole(64, 48, 60.0)
    rng = np.random.default_rng(1)
    n = 5000
    ev = _events(rng.integers(0, 64, n), rng.integers(0, 48, n), np.sort(rng.integers(0, 1_000_000, n)),
                 rng.choice([-1, 1], n))
    for speed, sign in ((30.0, 1), (-30.0, -1)):
        t, q = _yaw_traj(speed)
        s = map_chunk(ev, cam, t, q, 32, 64, batch=50)
        np.testing.assert_allclose(s[2], sign * s[0], atol=1e-9)


def test_yaw_shift_is_the_map_of_a_rotated_trajectory():
    cam = Camera.pinhole(64, 48, 60.0)
    rng = np.random.default_rng(2)
    n = 4000
    ev = _events(rng.integers(0, 64, n), rng.integers(0, 48, n), np.sort(rng.integers(0, 1_000_000, n)),
                 rng.choice([-1, 1], n))
    H, W, k = 32, 64, 16
    t, q = _yaw_traj(20.0)
    base = finalize(map_chunk(ev, cam, t, q, H, W, batch=1), n)
    qr = quat_multiply(axis_angle_quat(np.array([0.0, 1.0, 0.0]), np.full(len(q), 2 * math.pi * k / W)), q)
    rot = finalize(map_chunk(ev, cam, t, qr, H, W, batch=1), n)
    raw = {"polarity": base.polarity, "count": base.count, "motion": base.motion, "V": base.V}
    sh = yaw_shift(raw, k)
    assert np.abs(sh["count"] - rot.count).sum() <= 0.01 * n
    has = rot.count > 0
    np.testing.assert_allclose(sh["V"][:, has & (sh["count"] == rot.count)],
                               rot.V[:, has & (sh["count"] == rot.count)], atol=2e-3)
    assert base.polarity.sum() == sh["polarity"].sum()


def test_mirror_flips_longitude_and_negates_the_polarity():
    H, W = 8, 16
    rng = np.random.default_rng(3)
    raw = {"polarity": rng.normal(size=(H, W)).astype(np.float32), "count": rng.random((H, W)).astype(np.float32),
           "motion": rng.normal(size=(H, W)).astype(np.float32), "V": pixel_dirs(H, W),
           "coverage": np.ones((H, W), np.float32)}
    m = mirror(raw)
    np.testing.assert_array_equal(m["polarity"], -raw["polarity"][:, ::-1])
    np.testing.assert_array_equal(m["count"], raw["count"][:, ::-1])
    np.testing.assert_allclose(m["V"], pixel_dirs(H, W), atol=1e-6)  # centres map onto centres
    assert np.array_equal(mirror(m)["polarity"], raw["polarity"])
    assert raw["polarity"][0, 0] != m["polarity"][0, 0]  # the input is untouched


def test_density_control_caps_the_busy_bins():
    ratio = density_ratio(np.array([10, 1000, 5, 0]), 1, 4, 100.0)
    np.testing.assert_allclose(ratio, [1.0, 0.1, 1.0, 1.0])
    cam = Camera.pinhole(64, 48, 60.0)
    n = 20_000
    ev = _events(np.full(n, 32), np.full(n, 24), np.arange(n) * 10, np.ones(n))  # one pixel, one bin
    t, q = _yaw_traj(0.0)
    cfg = MappingConfig(height=32, density_control=True, density_capacity=500, chunk=4000)
    chunks = [ev[s:s + cfg.chunk_events] for s in range(0, n, cfg.chunk_events)]
    s = map_stream(chunks, cam, (t, q), cfg)
    assert 495 <= s[1].sum() <= 505  # cos(lat) ~ 1 at the equator
    with pytest.raises(PanoScanError, match="density_capacity"):
        MappingConfig(density_capacity=0)


def test_physics_channel_integrates_the_longitude_derivative():
    H, W = 4, 32
    L = np.tile(np.sin(np.linspace(0, math.pi, W)), (H, 1))
    motion = np.zeros((H, W))
    motion[:, 4:28] = np.diff(L, axis=1, prepend=0)[:, 4:28] * 100
    count = np.zeros((H, W))
    count[:, 4:28] = 1
    phys = physics_channel(motion, count)
    ref = np.cumsum(motion, axis=1)
    corr = np.corrcoef(phys[:, 4:28].ravel(), ref[:, 4:28].ravel())[0, 1]
    assert corr > 0.999 and np.abs(phys).max() <= 1
    assert np.all(event_image(np.zeros((H, W))) == 0.5)
    x = network_inputs({"polarity": motion, "count": count, "motion": motion, "V": pixel_dirs(H, W),
                        "coverage": count})
    assert x["ev"].shape == (1, H, W) and x["aux"].shape == (3, H, W) and x["V"].shape == (3, H, W)


# ------------------------------------------------------------------------------------------ network
torch = pytest.importorskip("torch")


def _tiny_model(**kw):
    from baselines.e2pano.model import E2PanoNet, build_encoder_for
    from baselines.e2pano.training import TRAIN_CONFIGS, model_config

    cfg = dataclasses.replace(TRAIN_CONFIGS["tiny"], **kw)
    mc = model_config(cfg)
    torch.manual_seed(0)
    return cfg, E2PanoNet(mc, build_encoder_for(mc.encoder, pretrained=False))


def _batch(cfg, n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    H = cfg.map_height
    V = torch.from_numpy(np.repeat(pixel_dirs(H, 2 * H)[None], n, 0))
    gt = torch.rand(n, 1, H, 2 * H, generator=g)
    mask = torch.zeros(n, 1, H, 2 * H, dtype=torch.bool)
    mask[:, :, H // 4:3 * H // 4] = True
    return {"ev": torch.rand(n, 1, H, 2 * H, generator=g), "V": V, "aux": torch.rand(n, 3, H, 2 * H, generator=g),
            "gt": gt, "mask": mask}


def test_enhancement_module_param_count_and_identity_at_alpha_zero():
    from baselines.e2pano.model import EnhancementModule, count_params

    torch.set_num_threads(1)
    one, two = EnhancementModule(16, 1), EnhancementModule(16, 2)
    # stem 16*9+16, per block 2 * (16*16*9 + 16), head 16+1, alpha 1
    assert count_params(one) == 160 + 4640 + 17 + 1 == 4818
    assert count_params(two) == 160 + 2 * 4640 + 17 + 1 == 9458
    assert float(one.alpha.detach()) == pytest.approx(0.1)
    x = torch.rand(2, 1, 16, 32)
    with torch.no_grad():
        one.alpha.zero_()
        assert torch.equal(one(x), x)
        one.alpha.fill_(0.5)
        assert not torch.equal(one(x), x)
        r = one.refinement(x)
        assert r.abs().max() <= 1


def _train_steps(cfg, net, steps=8, clip=False):
    """``steps`` optimizer steps of the e2pano trainer on one tiny batch: (losses, the last loss parts)."""
    from baselines.e2pano.training import E2PanoTrainer

    tr = E2PanoTrainer()
    opt = tr.optimizer(net, cfg)
    batch = _batch(cfg)
    losses = []
    for _ in range(steps):
        loss, parts = tr.loss(net, batch, cfg)
        opt.zero_grad()
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        losses.append(float(loss))
    return losses, parts


def test_a_training_step_lowers_the_loss_on_a_tiny_batch():

    torch.set_num_threads(1)
    cfg, net = _tiny_model()
    losses, parts = _train_steps(cfg, net, clip=True)
    assert set(parts) >= {"l1", "edge", "freq", "alpha"}
    assert losses[-1] < losses[0]
    # the frozen encoder did not move, the enhancement's alpha did
    assert all(not p.requires_grad for p in net.encoder.parameters())
    assert net.alpha != pytest.approx(0.1, abs=1e-9)


def test_unet_head_wraps_longitude_and_the_unet_model_trains():
    """The U-Net head is equivariant to yaw shifts by whole bottleneck cells (circular longitude padding)."""
    from baselines.e2pano.model import ModelConfig, UNetHead

    torch.set_num_threads(1)
    torch.manual_seed(0)
    head = UNetHead(4, 4, 2, 8).eval()
    x, tok = torch.rand(1, 4, 16, 32), torch.rand(1, 8, 4, 8)
    with torch.no_grad():
        y = head(x, tok)
        ys = head(torch.roll(x, 8, dims=-1), torch.roll(tok, 2, dims=-1))
    assert y.shape == (1, 4, 16, 32)
    assert torch.allclose(torch.roll(y, 8, dims=-1), ys, atol=1e-6)
    # the seam is not an edge: column 0 sees the last column (through zero padding it could not)
    x2 = x.clone()
    x2[..., -1] += 1.0
    with torch.no_grad():
        assert not torch.allclose(head(x2, tok)[..., 0], y[..., 0])
    with pytest.raises(PanoScanError, match="unet_levels"):
        ModelConfig(map_height=32, patch=8, unet_levels=6)
    cfg, net = _tiny_model(unet_levels=2, unet_channels=4)
    losses, _ = _train_steps(cfg, net)
    assert net.unpatch is None and losses[-1] < losses[0]


def test_schedule_is_the_papers_warmup_and_warm_restarts():
    from baselines.e2pano.model import warm_restart_lr

    f = lambda s: warm_restart_lr(s, 10, 3, 10, 5e-5, 5e-6, 5e-6)  # noqa: E731
    assert f(0) == pytest.approx(5e-6) and f(30) == pytest.approx(5e-5)
    assert f(15) == pytest.approx(5e-6 + 0.5 * 45e-6)
    assert f(30 + 50) == pytest.approx(5e-6 + 0.5 * 45e-6 * (1 + math.cos(math.pi / 2)))
    assert f(30 + 99) < 6e-6 and f(30 + 100) == pytest.approx(5e-5)  # the restart


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    from baselines.e2pano.model import E2PanoNet, build_encoder_for
    from baselines.e2pano.training import E2PanoTrainer, model_config
    from benchmark.training.checkpoints import load_checkpoint, save_checkpoint

    torch.set_num_threads(1)
    cfg, net = _tiny_model()
    with torch.no_grad():
        net.enhance.alpha.fill_(0.37)
    side = {"method": "e2pano", "checkpoint_config": E2PanoTrainer().checkpoint_config(cfg)}
    sha = save_checkpoint(tmp_path / "m.safetensors", net.state_dict(), side)
    state, side2 = load_checkpoint(tmp_path / "m.safetensors")
    mc = model_config(side2["checkpoint_config"])
    net2 = E2PanoNet(mc, build_encoder_for(mc.encoder, pretrained=False))
    net2.load_state_dict(state)
    b = _batch(cfg)
    net.eval(), net2.eval()
    with torch.no_grad():
        assert torch.equal(net(b), net2(b))
    assert net2.alpha == pytest.approx(0.37) and len(sha) == 64


def test_dinov2_config_runs_a_training_step_from_a_weight_file(tmp_path):
    """The paper's architecture family (DINOv2 encoder, no skip head) with random weights from a user file."""
    from baselines.e2pano.model import E2PanoNet, build_encoder_for
    from baselines.e2pano.training import TRAIN_CONFIGS, E2PanoTrainer, model_config
    from benchmark.nn.dinov2 import DinoV2

    torch.set_num_threads(1)
    torch.manual_seed(0)
    path = tmp_path / "dinov2_vits14.pth"
    torch.save(DinoV2("dinov2_vits14").state_dict(), path)
    cfg = dataclasses.replace(TRAIN_CONFIGS["paper"], encoder="dinov2_vits14", map_height=28, patch=14, d_model=64,
                              layers=2, heads=4, batch_size=1)
    mc = model_config(cfg)
    assert not mc.skip_head and mc.aux_channels == 0 and mc.enh_blocks == 2
    net = E2PanoNet(mc, build_encoder_for(mc.encoder, weights_file=str(path)))
    tr = E2PanoTrainer()
    opt = tr.optimizer(net, cfg)
    b = _batch(cfg, n=1)
    loss, _ = tr.loss(net, b, cfg)
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert math.isfinite(float(loss)) and net.enhance.alpha.grad is not None


@pytest.mark.slow
def test_paper_config_builds_and_steps_with_random_dinov2_l(tmp_path):
    """The paper config itself (DINOv2-L, 12 x 1024 decoder) at a small map, random weights from a file."""
    from baselines.e2pano.model import E2PanoNet, build_encoder_for, count_params
    from baselines.e2pano.training import TRAIN_CONFIGS, E2PanoTrainer, model_config
    from benchmark.nn.dinov2 import DinoV2

    torch.set_num_threads(2)
    path = tmp_path / "dinov2_vitl14.safetensors"
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in DinoV2("dinov2_vitl14").state_dict().items()}, str(path))
    cfg = dataclasses.replace(TRAIN_CONFIGS["paper"], map_height=32, batch_size=1)
    mc = model_config(cfg)
    assert (mc.d_model, mc.layers, mc.encoder) == (1024, 12, "dinov2_vitl14")
    net = E2PanoNet(mc, build_encoder_for(mc.encoder, weights_file=str(path)))
    assert count_params(net.encoder) > 300e6
    tr = E2PanoTrainer()
    opt = tr.optimizer(net, cfg)
    loss, _ = tr.loss(net, _batch(cfg, n=1), cfg)
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert math.isfinite(float(loss))


def test_shipped_checkpoint_loads_and_matches_its_sidecar():
    from baselines.e2pano.plugin import E2Pano, resolve_checkpoint
    from benchmark.training.checkpoints import file_sha256, load_sidecar

    path = resolve_checkpoint("builtin:cpu")
    side = load_sidecar(path)
    assert side["sha256"] == file_sha256(path)
    assert side["method"] in ("e2pano", "e2pano-gtpose")
    assert path.stat().st_size <= 25 * 2**20
    m = E2Pano()
    m.setup()
    assert m._net.alpha is not None and math.isfinite(m._net.alpha)
    json.dumps(m.describe())


def test_config_is_validated():
    from baselines.e2pano.model import ModelConfig
    from baselines.e2pano.plugin import E2Pano

    with pytest.raises(PanoScanError, match="enh_blocks"):
        ModelConfig(enh_blocks=3)
    with pytest.raises(PanoScanError, match="encoder"):
        ModelConfig(encoder="resnet")
    with pytest.raises(PanoScanError, match="checkpoint"):
        E2Pano({"checkpoint": "/nonexistent.safetensors"}).setup()
    with pytest.raises(PanoScanError, match="builtin"):
        E2Pano({"checkpoint": "builtin:nope"}).setup()
