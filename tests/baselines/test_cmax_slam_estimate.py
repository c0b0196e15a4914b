"""``baselines.cmax_slam.estimate``: CMax-SLAM's tracking as a front-end (EPBA / EMBA's ``front_end="cmax-slam"``)."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.cmax_slam import estimate
from benchmark.metrics.trajectory import rotation_rmse
from panoscan.errors import PanoScanError

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from benchmark.testing import make_tiny_dataset

    root = make_tiny_dataset(tmp_path_factory.mktemp("cmax_estimate"), n_scenes=1, seed=7)
    return root / "scenes" / "tiny0000.h5"


def test_estimate_returns_its_own_trajectory_of_a_scene_or_of_events(tiny):
    from panoscan.format import Scene

    with Scene(tiny) as sc:
        t, q = estimate(sc)
        ev, cam = sc.events(), sc.camera
        tg, qg = sc.trajectory
    assert t.dtype == np.int64 and q.dtype == np.float64 and q.shape == (len(t), 4)
    assert np.all(np.diff(t) > 0) and t[0] == ev["t"][0] and t[-1] == ev["t"][-1]
    assert np.all(np.diff(t)[:-1] == 1000)  # 1 kHz (trajectory_rate_hz), the last sample at the last event
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(q[0], IDENTITY)
    # it follows the sweep: better than standing still (both after the gauge fit; this 8 k-event scene is
    # sparser than CMax-SLAM is made for, so only roughly)
    still = rotation_rmse(t, np.tile(IDENTITY, (len(t), 1)), tg, qg, align="global")
    err = rotation_rmse(t, q, tg, qg, align="global")
    assert err < 0.8 * still, (err, still)
    # the same pipeline from the event array and its camera; a config dict applies
    t2, q2 = estimate(ev, cam, {"trajectory_rate_hz": 500.0})
    np.testing.assert_array_equal(t2[:-1], t[:-1:2][:len(t2) - 1])
    np.testing.assert_allclose(q2[:-1], q[:-1:2][:len(q2) - 1], atol=1e-12)


def test_estimate_validates_its_inputs(tiny):
    from panoscan.format import Scene
    from panoscan.geometry import Camera

    with Scene(tiny) as sc:
        ev, cam = sc.events(), sc.camera
    with pytest.raises(PanoScanError, match="needs its camera"):
        estimate(ev)
    with pytest.raises(PanoScanError, match="config must be a CMaxSLAMConfig, a dict or None, got int"):
        estimate(ev, cam, 3)
    with pytest.raises(PanoScanError, match="no_such_field"):
        estimate(ev, cam, {"no_such_field": 1})
    with pytest.raises(PanoScanError, match="sorted"):
        estimate(ev[::-1], cam)
    with pytest.raises(PanoScanError, match="outside the 32 x 24 sensor"):
        estimate(ev, Camera.pinhole(32, 24, 60.0))
    with pytest.raises(PanoScanError, match="too few to track"):
        estimate(ev[:150], cam)
    with pytest.raises(PanoScanError, match="max_events=1000"):
        estimate(ev, cam, {"max_events": 1000})
    with pytest.raises(PanoScanError, match="fields x, y, t"):
        estimate(np.zeros(500), cam)
    same_t = ev[:400].copy()
    same_t["t"] = same_t["t"][0]
    with pytest.raises(PanoScanError, match="span no time"):
        estimate(same_t, cam)


def test_epba_runs_on_the_cmax_slam_front_end(tiny):
    from baselines.epba.plugin import Epba
    from benchmark.api import Scene

    with Scene(tiny, pano_shape=(64, 128), allow_gt_poses=False) as sc:  # neither reads GT poses
        t_ev = sc.events()["t"]
        rec = Epba({"front_end": "cmax-slam", "max_iter": 3}).reconstruct(sc)
    n_fe = len(np.arange(int(t_ev[0]), int(t_ev[-1]) + 1, 1000)) + int((int(t_ev[-1]) - int(t_ev[0])) % 1000 != 0)
    assert rec.extra["front_end"] == "cmax-slam" and rec.extra["front_end_poses"] == n_fe
    t, q = rec.trajectory
    assert np.all(np.diff(t) > 0) and np.all(np.isfinite(q))
    assert rec.luma.shape == (64, 128) and 0.0 <= float(rec.luma.min()) <= float(rec.luma.max()) <= 1.0
    assert rec.mask.any()
