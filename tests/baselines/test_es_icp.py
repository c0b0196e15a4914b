"""ES-ICP: the ICP recovers a known rotation, density control caps a cell, a tiny scan is tracked."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from baselines.es_icp import (
    EsIcpConfig,
    build_kdtree,
    cell_index,
    compensate,
    density_capacity,
    density_filter,
    estimate,
    icp_align,
    knn_batch,
    run,
)
from benchmark.metrics.trajectory import rotation_errors
from benchmark.testing import make_tiny_dataset
from panoscan.errors import PanoScanError
from panoscan.format import Scene as SceneFile
from panoscan.geometry import Camera, so3_exp, so3_log


def _arcs(rng: np.random.Generator, n_arcs: int = 60, n_per: int = 400) -> np.ndarray:
    """Great-circle arcs (event edges) in front of the camera."""
    pts = []
    for _ in range(n_arcs):
        c = rng.normal(size=3) * [0.5, 0.3, 0.0] + [0, 0, 1.0]
        c /= np.linalg.norm(c)
        a = rng.normal(size=3)
        a -= a.dot(c) * c
        a /= np.linalg.norm(a)
        s = np.linspace(-0.15, 0.15, n_per)[:, None]
        pts.append(c * np.cos(s) + a * np.sin(s))
    return np.concatenate(pts)


def test_kdtree_matches_brute_force():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(3000, 3))
    q = rng.normal(size=(200, 3))
    d, i = knn_batch(build_kdtree(p), q, k=5)
    tree = build_kdtree(p)
    brute = np.sort(((q[:, None, :] - p[None]) ** 2).sum(-1), axis=1)[:, :5]
    assert np.allclose(d, brute)
    assert np.allclose(((tree.pts[i] - q[:, None]) ** 2).sum(-1), brute)
    d_r, i_r = knn_batch(tree, q, k=5, radius=float(np.sqrt(brute[0, 2])) + 1e-12)
    assert np.isinf(d_r[0, 3:]).all() and (i_r[0, 3:] == -1).all() and np.allclose(d_r[0, :3], brute[0, :3])


def test_icp_recovers_a_known_rotation():
    rng = np.random.default_rng(1)
    pts = _arcs(rng)
    tree = build_kdtree(pts)
    R = so3_exp(np.radians([0.3, -0.5, 0.2]))
    idx = rng.choice(len(pts), 1500, replace=False)
    b = (pts[idx] + rng.normal(scale=2e-4, size=(1500, 3))) @ R  # camera bearings: R^T p
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    for reassoc in (0.0, np.radians(0.1)):
        Rh, n_inl, iters, _, status = icp_align(b, np.eye(3), tree, reassociate_rad=reassoc)
        assert status == 0 and n_inl > 1000 and iters <= 8
        assert np.degrees(np.linalg.norm(so3_log(Rh.T @ R))) < 0.01
    # too few points: the guess comes back unchanged, flagged
    Rh, n_inl, _, _, status = icp_align(b[:5], np.eye(3), tree)
    assert status == 1 and n_inl < 10 and np.array_equal(Rh, np.eye(3))


def test_compensation_undoes_a_constant_rotation():
    rng = np.random.default_rng(2)
    b = rng.normal(size=(50, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    omega, dt = np.array([0.2, -1.0, 0.3]), rng.uniform(-0.002, 0.002, 50)
    out = compensate(b, dt, omega)
    want = np.einsum("nij,nj->ni", so3_exp(omega[None] * dt[:, None]), b)
    assert np.allclose(out, want, atol=1e-12) and not np.allclose(out, b)


def test_density_control_caps_a_cell():
    cap = density_capacity(5.0, 600)
    assert cap[18] == int(600 * np.cos(np.radians(2.5)))  # the row just below the equator
    assert cap[0] < cap[18] and cap.min() >= 1
    rng = np.random.default_rng(3)
    # 2000 points in one 5-deg cell near the equator, 10 in a neighbouring one
    lat = np.radians(rng.uniform(0.5, 4.5, 2010))
    lon = np.radians(np.r_[rng.uniform(0.5, 4.5, 2000), rng.uniform(5.5, 9.5, 10)])
    p = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], 1)
    counts = np.zeros((36, 72), np.int64)
    keep, new = density_filter(p, counts, cap, 5.0)
    i, j = cell_index(p, 5.0)
    assert (i[:2000] == 18).all() and (j[:2000] == 36).all() and (j[2000:] == 37).all()
    assert keep[:2000].sum() == cap[18] and keep[:cap[18]].all() and keep[2000:].all()
    assert new[18, 36] == cap[18] and new[18, 37] == 10 and counts.sum() == 0  # the input is untouched
    keep2, _ = density_filter(p[:5], new, cap, 5.0)
    assert not keep2.any()


#: the tiny sensor has ~1 deg pixels and its frames move ~1 deg: wider neighbourhoods than the defaults
TINY = {"frame_events": 400, "neighbour_radius_deg": 3.0, "line_tol_deg": 2.0, "residual_tol_deg": 2.0,
        "local_margin_deg": 8.0}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A generated tiny scan (procedural world with edges, 64 x 48 sensor, 1 s yaw sweep)."""
    root = tmp_path_factory.mktemp("esicp") / "data"
    subprocess.run([sys.executable, "-m", "panoscan", "generate", "--out", str(root), "--preset", "tiny", "--n", "1",
                    "--test", "1", "--quiet"], check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return next((root / "scenes").glob("*.h5"))


@pytest.fixture(scope="module")
def tiny_builder(tmp_path_factory):
    root = make_tiny_dataset(tmp_path_factory.mktemp("esicp_b"), n_scenes=1, seed=7)
    return root / "scenes" / "tiny0000.h5"


def test_tiny_scan_is_tracked(tiny):
    with SceneFile(tiny) as f:
        gt = f.trajectory
        events, camera = f.events(), f.camera
        res = run(f, config=TINY)
    t_us, q = res.trajectory
    assert t_us.dtype == np.int64 and np.all(np.diff(t_us) > 0) and q.shape == (len(t_us), 4)
    n_frames = len(events) // 400 + (len(events) % 400 >= EsIcpConfig().min_frame_events)
    assert np.array_equal(q[0], [1.0, 0.0, 0.0, 0.0]) and len(t_us) == n_frames
    err = rotation_errors(t_us, q, *gt)
    still = rotation_errors(t_us, np.tile([1.0, 0, 0, 0], (len(t_us), 1)), *gt)["rmse_global_deg"]
    # a 64 x 48 sensor (~1 deg a pixel): measured 1.16 deg, against 6.3 for a camera that never moves
    assert err["rmse_global_deg"] < min(2.0, 0.4 * still) and err["rmse_deg"] > 10.0  # raw frames: the gauge
    assert res.stats["failed_frames"] == 0 and res.stats["keyframes"] >= 5
    # the event-array entry point gives the same trajectory as the scene one
    t2, q2 = estimate(events, camera, EsIcpConfig(**{**TINY, "chunk": 3000}))
    assert np.array_equal(t2, t_us) and np.allclose(q2, q, atol=1e-9)


def test_bad_input_is_refused(tiny_builder):
    with SceneFile(tiny_builder) as f:
        events = f.events()
        camera = f.camera
    with pytest.raises(PanoScanError, match="camera"):
        estimate(events)
    with pytest.raises(PanoScanError, match="sensor"):
        estimate(events, Camera.pinhole(32, 24, 60.0))
    with pytest.raises(PanoScanError, match="sorted"):
        estimate(events[::-1], camera)
    with pytest.raises(PanoScanError, match="fewer than one frame"):
        estimate(events[:10], camera)
    with pytest.raises(PanoScanError, match="frame_events"):
        EsIcpConfig(frame_events=0)
    with pytest.raises(PanoScanError, match="local_margin_deg"):
        EsIcpConfig(local_margin_deg=1.0, keyframe_deg=1.5)
