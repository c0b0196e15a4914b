"""Gauge alignment (benchmark.gauge) and the panorama rotation it uses (panoscan.geometry.rotate_pano)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmark.api import Reconstruction, ReconstructionError
from benchmark.gauge import GAUGES, align_to_gt, check_gauge, fit_gauge, gauge_applies, to_gt_frame
from benchmark.metrics import psnr
from benchmark.metrics.trajectory import rotation_errors
from panoscan.errors import PanoScanError
from panoscan.geometry import (
    dir_to_equirect,
    equirect_grid_dirs,
    matrix_to_quat,
    quat_to_matrix,
    rotate_mask,
    rotate_pano,
    so3_exp,
)

PANO = (64, 128)


@pytest.fixture(scope="module")
def tiny_gt(tmp_path_factory):
    """(gt luma, gt mask, gt t_us, gt q) of the tiny scene."""
    from benchmark.testing import make_tiny_dataset
    from panoscan.format import Scene as SceneFile

    root = make_tiny_dataset(tmp_path_factory.mktemp("gauge"), n_scenes=1, seed=7)
    with SceneFile(root / "scenes" / "tiny0000.h5") as f:
        return (np.asarray(f.gt_luma, np.float32), np.asarray(f.gt_mask).astype(bool), *f.trajectory)


def _own_frame(gt, gm, t, q, R0):
    """What an ideal self-localising method returns: the GT in its frame (d_est = R0 d_gt) and its poses."""
    luma = np.clip(rotate_pano(gt, R0, order=3), 0.0, 1.0).astype(np.float32)
    mask = rotate_mask(gm, R0)
    q_est = matrix_to_quat(R0[None] @ quat_to_matrix(q))
    return luma, mask, (t.copy(), q_est)


# ---------------------------------------------------------------------------------------------- rotate_pano
def test_rotate_pano_moves_the_content_of_d_to_R_d():
    H, W = PANO
    d = equirect_grid_dirs(H, W)
    d0 = np.array([0.3, -0.2, 0.9])
    d0 /= np.linalg.norm(d0)
    blob = np.exp(-np.arccos(np.clip(d @ d0, -1, 1)) ** 2 / (2 * 0.2 ** 2))
    R = so3_exp(np.radians([20.0, 100.0, -15.0]))
    out = rotate_pano(blob, R)
    assert out.shape == PANO and out.dtype == blob.dtype
    i, j = np.unravel_index(np.argmax(out), out.shape)
    u, v = dir_to_equirect(R @ d0, H, W)
    assert abs(j + 0.5 - u) <= 1.0 and abs(i + 0.5 - v) <= 1.0
    assert np.abs(rotate_pano(out, R.T, order=3) - blob).max() < 0.02  # and back
    assert np.array_equal(rotate_pano(blob, np.eye(3)), blob)


def test_rotate_pano_wraps_in_longitude():
    H, W = PANO
    img = np.tile(np.sin(2 * np.pi * (np.arange(W) + 0.5) / W), (H, 1))  # periodic in u
    yaw = so3_exp(np.array([0.0, 2 * np.pi * 5 / W, 0.0]))  # +5 columns
    out = rotate_pano(img, yaw)
    assert np.abs(out - np.roll(img, 5, axis=1)).max() < 1e-9  # the seam columns too


def test_rotate_pano_refuses_bad_input():
    with pytest.raises(PanoScanError, match="3 x 3"):
        rotate_pano(np.zeros(PANO), np.eye(4))
    with pytest.raises(PanoScanError, match="proper rotation"):
        rotate_pano(np.zeros(PANO), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(PanoScanError, match="H x W"):
        rotate_pano(np.zeros((2, 3, 4)), np.eye(3))
    with pytest.raises(PanoScanError, match="order"):
        rotate_pano(np.zeros(PANO), np.eye(3), order=7)
    with pytest.raises(PanoScanError, match="mask"):
        rotate_mask(np.full(PANO, 0.5), np.eye(3))


def test_rotate_mask_is_conservative():
    """No output pixel marked valid draws on an invalid source pixel (poisoned values never leak)."""
    rng = np.random.default_rng(3)
    mask = np.zeros(PANO, bool)
    mask[10:40, 20:90] = True
    mask &= rng.random(PANO) > 0.05  # holes
    luma = np.where(mask, 0.5, 1.0)  # poison where invalid
    R = so3_exp(np.radians([7.0, 33.0, 4.0]))
    out, m = to_gt_frame(luma, mask, R.T)
    assert m.dtype == bool and 0 < m.sum() < mask.sum()
    assert np.abs(out[m] - 0.5).max() < 1e-6
    loose = rotate_pano(mask.astype(float), R) > 0  # every pixel a valid one touches
    assert m.sum() < loose.sum()
    assert luma[0, 0] == 1.0 and not mask[0, 0]  # inputs untouched


# ---------------------------------------------------------------------------------------------- fit_gauge
def test_fit_gauge_recovers_R0_from_time_matched_noisy_poses(tiny_gt):
    _, _, t, q = tiny_gt
    R0 = so3_exp(np.radians([-12.0, 140.0, 8.0]))
    rng = np.random.default_rng(0)
    te = np.arange(t[0] + 1234, t[-1], 5000, dtype=np.int64)  # the method's own 200 Hz clock
    from panoscan.geometry import interpolate_quats

    Rg = quat_to_matrix(interpolate_quats(t, q, te))
    noise = so3_exp(np.radians(rng.normal(0.0, 0.2, (len(te), 3))))
    qe = matrix_to_quat(R0[None] @ Rg @ noise)
    fit = fit_gauge(te, qe, t, q)
    err = math.degrees(np.arccos(np.clip((np.trace(fit.R0.T @ R0) - 1) / 2, -1, 1)))
    assert err < 0.1 and fit.n_poses == len(te)
    assert 0.2 < fit.residual_rmse_deg < 0.5  # the noise, sqrt(3) * 0.2 deg, is what is left
    rec = fit.to_dict()
    assert rec["mode"] == "trajectory" and abs(rec["R0_angle_deg"] - np.linalg.norm(rec["R0_axis_angle_deg"])) < 1e-4
    assert np.allclose(so3_exp(np.radians(rec["R0_axis_angle_deg"])), R0, atol=2e-3)
    with pytest.raises(PanoScanError, match="overlap"):
        fit_gauge(te + 10_000_000, qe, t, q)


def test_gauge_alignment_scores_a_rotated_ground_truth(tiny_gt):
    """The issue's test: GT luma rotated by a known R, with the GT poses rotated alike."""
    gt, gm, t, q = tiny_gt
    R0 = quat_to_matrix(q[0]).T  # the method's first pose is its identity
    luma, mask, traj = _own_frame(gt, gm, t, q, R0)
    assert np.allclose(quat_to_matrix(traj[1][0]), np.eye(3), atol=1e-12)
    aligned, m, fit = align_to_gt(luma, mask, traj, (t, q))
    p_aligned = psnr(aligned, gt, mask=gm & m)
    p_none = psnr(luma, gt, mask=gm)  # unaligned, over the scanned region (its own mask misses it)
    print(f"gauge: R0 {fit.angle_deg:.2f} deg, PSNR aligned {p_aligned:.2f} dB, unaligned {p_none:.2f} dB, "
          f"scored pixels {int((gm & m).sum())}/{int(gm.sum())}")
    assert p_aligned > 40.0
    assert p_none < 20.0
    assert (gm & m).sum() >= 0.7 * gm.sum()  # eroded twice (into the method frame, back), most is left
    assert (gm & mask).sum() < 0.5 * gm.sum()  # unaligned, it does not even overlap


# ---------------------------------------------------------------------------------------------- the rules
def test_gauge_modes_and_when_they_apply():
    assert GAUGES == ("trajectory", "none") and check_gauge("none") == "none"
    with pytest.raises(PanoScanError, match="trajectory"):
        check_gauge("trajectroy")
    kw = {"has_trajectory": True, "uses_gt_poses": False, "has_gt_poses": True}
    assert gauge_applies("trajectory", **kw)
    assert not gauge_applies("none", **kw)
    assert not gauge_applies("trajectory", **{**kw, "has_trajectory": False})
    assert not gauge_applies("trajectory", **{**kw, "uses_gt_poses": True})
    assert not gauge_applies("trajectory", **{**kw, "has_gt_poses": False})


@pytest.mark.parametrize("times,ok", [([0, 5, 9], True), ([0, 5, 5], False), ([0, 9, 5], False),
                                      ([7], True)])
def test_one_time_rule_for_reconstructions_and_trajectory_metrics(times, ok):
    """Reconstruction.validated and the trajectory metrics accept exactly the same t_us: strictly increasing."""
    t = np.array(times, dtype=np.int64)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    recon = Reconstruction(luma=np.zeros(PANO, np.float32), trajectory=(t, q))
    ref = (np.array([0, 10], np.int64), np.tile([1.0, 0.0, 0.0, 0.0], (2, 1)))
    if ok:
        recon.validated(PANO)
        rotation_errors(t, q, *ref)
    else:
        with pytest.raises(ReconstructionError, match="strictly increasing"):
            recon.validated(PANO)
        with pytest.raises(PanoScanError, match="strictly increasing"):
            rotation_errors(t, q, *ref)
    unsigned = Reconstruction(luma=np.zeros(PANO, np.float32),
                              trajectory=(np.array([5, 3], np.uint64), np.tile([1.0, 0, 0, 0], (2, 1))))
    with pytest.raises(ReconstructionError, match="strictly increasing"):
        unsigned.validated(PANO)  # no unsigned wrap-around


# ---------------------------------------------------------------------------------------------- the harness
@pytest.fixture(scope="module")
def bench_data(tmp_path_factory):
    from benchmark.testing import make_tiny_dataset, register_test_methods, unregister_test_methods

    register_test_methods()
    yield make_tiny_dataset(tmp_path_factory.mktemp("gauge-bench"), n_scenes=1, seed=7)
    unregister_test_methods()


def test_harness_scores_an_own_frame_method_after_gauge_alignment(bench_data, tmp_path):
    """bench: PSNR > 40 dB gauge-aligned; with --gauge none the masks miss each other, all-valid scores badly."""
    import json

    from benchmark.harness import run_benchmark
    from leaderboard.results import load_runs
    from leaderboard.tables import build_tables

    r = run_benchmark("test-ownframe", bench_data, out_dir=tmp_path, metrics=["psnr"])
    rec = json.loads((r.method_dir / "tiny0000.json").read_text())
    g = rec["gauge"]
    truth = np.array(rec["extra"]["R0_rotvec_deg"])
    assert g["mode"] == "trajectory" and np.allclose(g["R0_axis_angle_deg"], truth, atol=1e-4)
    assert g["residual_rmse_deg"] < 1e-6 and g["n_poses"] > 100
    aligned = rec["metrics"]["psnr"]
    assert aligned > 40.0, aligned
    assert r.summary["gauge"] == "trajectory" and r.summary["per_scene"]["tiny0000"]["gauge"]["mode"] == "trajectory"

    none = run_benchmark("test-ownframe", bench_data, out_dir=tmp_path, metrics=["psnr"], gauge="none")
    assert none.method_dir.name == "test-ownframe@gauge-none" and none.summary["run_key"] != r.summary["run_key"]
    rec_none = json.loads((none.method_dir / "tiny0000.json").read_text())
    assert rec_none["metrics"]["psnr"] is None and "do not overlap" in rec_none["metric_errors"]["psnr"]
    assert rec_none["gauge"] == {"mode": "none", "reason": "--gauge none"}
    all_valid = run_benchmark("test-ownframe", bench_data, out_dir=tmp_path, metrics=["psnr"], gauge="none",
                              method_args={"mask": False}, label="allvalid-none")
    unaligned = json.loads((all_valid.method_dir / "tiny0000.json").read_text())["metrics"]["psnr"]
    print(f"harness gauge: R0 {g['R0_angle_deg']:.2f} deg, PSNR aligned {aligned:.2f} dB, "
          f"--gauge none: masks do not overlap; all-valid mask unaligned {unaligned:.2f} dB")
    assert unaligned < 20.0

    notes = " ".join(n for t in build_tables(load_runs([tmp_path])) for n in t.notes)
    assert "gauge-aligned: test-ownframe" in notes and "not gauge-aligned (--gauge none)" in notes


def test_bench_cli_has_gauge_and_refuses_unknown(bench_data, tmp_path, capsys):
    from benchmark.config import BenchConfig
    from panoscan.cli import main

    assert BenchConfig(method="gray", data=bench_data).gauge == "trajectory"
    with pytest.raises(PanoScanError, match="gauge"):
        BenchConfig(method="gray", data=bench_data, gauge="sky")
    with pytest.raises(SystemExit):
        main(["bench", "--method", "gray", "--data", str(bench_data), "--gauge", "sky"])
    assert "--gauge" in capsys.readouterr().err
