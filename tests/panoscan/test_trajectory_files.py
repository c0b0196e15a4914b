"""Trajectory and calibration files (panoscan.trajectory_files, panoscan.calibration_files) and their use in
capture (--trajectory, --calib)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from panoscan.calibration_files import detect_calibration_format, read_calibration_file
from panoscan.errors import PanoScanError
from panoscan.geometry import Camera
from panoscan.geometry.rotations import axis_angle_quat, quat_angle, quat_to_matrix
from panoscan.trajectory_files import read_trajectory_file, resample_poses, write_tum

ECD = Path(__file__).resolve().parents[3] / "shared" / "data" / "events" / "ecd_rotation"


def _yaw(t_s: np.ndarray, rate: float = 0.5) -> np.ndarray:
    return axis_angle_quat(np.array([0.0, 1.0, 0.0]), rate * t_s)


# --------------------------------------------------------------------------------------------- readers
def test_tum_order_and_frame(tmp_path):
    """A hand-written TUM line: quaternion x y z w -> our w x y z; times in seconds -> us."""
    f = tmp_path / "a.tum"
    s = np.sqrt(0.5)
    f.write_text(f"# t tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n1.5 0 0 0 0 {s} 0 {s}\n")
    pf = read_trajectory_file(f)
    assert pf.format == "tum" and pf.t_us.tolist() == [1_000_000, 1_500_000]
    np.testing.assert_allclose(pf.q[1], [s, 0, s, 0])
    R = quat_to_matrix(pf.q[1])  # 90 deg about y: camera z (forward) -> world +x
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_rpg_sec_nsec_and_constant_positions(tmp_path):
    f = tmp_path / "poses.txt"
    f.write_text("10 500000000 1.0 2.0 3.0 0 0 0 1\n10 750000000 1.0 2.0 3.0 0 0.0998334 0 0.9950042\n")
    pf = read_trajectory_file(f)
    assert pf.format == "rpg" and pf.t_us.tolist() == [10_500_000, 10_750_000]
    assert pf.translation_m == 0.0 and pf.meta["positions"] == "ignored"
    assert np.degrees(quat_angle(pf.q[0], pf.q[1])) == pytest.approx(11.459, abs=1e-3)


def test_moving_positions_refused_with_the_bound(tmp_path):
    f = tmp_path / "walk.tum"
    f.write_text("0 0 0 0 0 0 0 1\n1 0.5 0 0 0 0 0 1\n")
    with pytest.raises(PanoScanError, match=r"walk.tum: .* 0.25 m .* max_translation_m = 0.05 m"):
        read_trajectory_file(f)
    assert read_trajectory_file(f, max_translation_m=1.0).translation_m == pytest.approx(0.25)


def test_hdf5_trajectory_taken_as_is(tmp_path):
    f = tmp_path / "scene.h5"
    t = np.arange(0, 2001, 1000, dtype=np.int64)
    q = _yaw(t * 1e-6)
    with h5py.File(f, "w") as h:
        h["trajectory/t"] = t
        h["trajectory/q"] = q
    pf = read_trajectory_file(f)
    assert pf.format == "hdf5" and np.array_equal(pf.t_us, t) and np.allclose(pf.q, q)


def test_camera_axes_and_anchor(tmp_path):
    """An OpenGL-axes file (y up, z backward) converts to OpenCV: R_cv = R_gl diag(1, -1, -1)."""
    f = tmp_path / "gl.tum"
    q_gl = axis_angle_quat(np.array([0.0, 1.0, 0.0]), np.array([0.3, 0.6]))
    f.write_text("".join(f"{k} 0 0 0 {q[1]} {q[2]} {q[3]} {q[0]}\n" for k, q in enumerate(q_gl)))
    pf = read_trajectory_file(f, camera_axes="opengl")
    np.testing.assert_allclose(quat_to_matrix(pf.q[0]), quat_to_matrix(q_gl[0]) @ np.diag([1.0, -1, -1]),
                               atol=1e-12)
    first = read_trajectory_file(f, camera_axes="opengl", anchor="first")
    assert quat_angle(first.q[0], np.array([1.0, 0, 0, 0])) < 1e-12
    assert quat_angle(first.q[0], first.q[1]) == pytest.approx(0.3, abs=1e-12)


def test_bad_rows_named(tmp_path):
    f = tmp_path / "b.tum"
    f.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n")
    with pytest.raises(PanoScanError, match=r"b.tum: line 2: 7 columns, expected 8"):
        read_trajectory_file(f, format="tum")
    g = tmp_path / "c.tum"
    g.write_text("1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(PanoScanError, match="pose 1: time 500000 us is before"):
        read_trajectory_file(g)
    h = tmp_path / "d.tum"
    h.write_text("0 0 0 0 0 0 0 0\n1 0 0 0 0 0 0 1\n")
    with pytest.raises(PanoScanError, match="pose 0: zero quaternion"):
        read_trajectory_file(h)


def test_resample_slerp_1khz_round_trip(tmp_path):
    t = np.arange(0, 2_000_001, 20_000, dtype=np.int64)  # 50 Hz poses of a 0.5 rad/s yaw
    q = _yaw(t * 1e-6)
    f = write_tum(tmp_path / "p.tum", t + 5_000_000, q)
    pf = read_trajectory_file(f)
    tt, qq, w = resample_poses(pf.t_us, pf.q)
    assert tt[0] == 0 and tt[-1] == 2_000_000 and np.all(np.diff(tt) == 1000)
    assert np.max(quat_angle(qq, _yaw(tt * 1e-6))) < 1e-9  # slerp of a constant-rate rotation is exact
    np.testing.assert_allclose(w[1:-1], [[0, 0.5, 0]] * (len(w) - 2), atol=1e-6)
    t2, _, _ = resample_poses(pf.t_us, pf.q, time_scale=2.0)
    assert t2[-1] == 4_000_000
    with pytest.raises(PanoScanError, match="rate must be >= 1000"):
        resample_poses(pf.t_us, pf.q, rate_hz=500)


# ------------------------------------------------------------------------------------------ calibration
def test_calibration_formats(tmp_path):
    ros = tmp_path / "dvs128.yaml"
    ros.write_text("image_width: 128\nimage_height: 128\ncamera_name: DVS128\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   "  data: [91.4, 0, 64, 0, 91.4, 64, 0, 0, 1]\ndistortion_model: plumb_bob\n"
                   "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.1, 0.01, 0.001, 0.002, 0.0]\n")
    cam = read_calibration_file(ros)
    assert detect_calibration_format(ros) == "ros" and (cam.width, cam.height) == (128, 128)
    assert cam.fx == 91.4 and cam.distortion == "radtan" and cam.dist_coeffs == (-0.1, 0.01, 0.001, 0.002, 0.0)
    kal = tmp_path / "camchain.yaml"
    kal.write_text("cam0:\n  camera_model: pinhole\n  distortion_model: equidistant\n"
                   "  distortion_coeffs: [0.1, -0.02, 0.003, -0.0004]\n  intrinsics: [1050.0, 1049.0, 640.5, 360.5]\n"
                   "  resolution: [1280, 720]\ncam1:\n  camera_model: pinhole\n  distortion_model: radtan\n"
                   "  distortion_coeffs: [0, 0, 0, 0]\n  intrinsics: [200, 200, 120, 90]\n  resolution: [240, 180]\n")
    c0 = read_calibration_file(kal)
    assert detect_calibration_format(kal) == "kalibr" and c0.distortion == "equidistant" and c0.width == 1280
    assert read_calibration_file(kal, camera="cam1").width == 240
    with pytest.raises(PanoScanError, match="calibration is for 1280 x 720, the sensor is 640 x 480"):
        read_calibration_file(kal, width=640, height=480)
    ecd = tmp_path / "calib.txt"
    ecd.write_text("199.0 198.8 132.2 110.7 -0.368 0.151 -0.0003 -0.0008 0\n")
    c = read_calibration_file(ecd, width=240, height=180)
    assert c.distortion == "radtan" and c.cx == 132.2
    with pytest.raises(PanoScanError, match="holds no sensor size"):
        read_calibration_file(ecd)
    js = tmp_path / "cam.json"
    js.write_text(json.dumps(Camera.preset("davis240").to_dict()))
    assert read_calibration_file(js).to_dict() == Camera.preset("davis240").to_dict()
    bad = tmp_path / "omni.yaml"
    bad.write_text("cam0:\n  camera_model: omni\n  intrinsics: [1, 2, 3, 4, 5]\n  resolution: [10, 10]\n")
    with pytest.raises(PanoScanError, match="camera_model 'omni' is not supported"):
        read_calibration_file(bad)


@pytest.mark.skipif(not ECD.is_dir(), reason="../shared/data/events/ecd_rotation not present")
def test_ecd_calib_equals_the_davis240_preset():
    c = read_calibration_file(ECD / "poster_rotation" / "calib.txt", width=240, height=180)
    assert c.to_dict() == Camera.preset("davis240").to_dict()


# ---------------------------------------------------------------------------------------------- capture
def _events_file(tmp_path: Path, n: int = 400, dur_us: int = 200_000) -> Path:
    rng = np.random.default_rng(1)
    f = tmp_path / "rec.h5"
    with h5py.File(f, "w") as h:
        h["events/x"] = rng.integers(0, 128, n).astype(np.uint16)
        h["events/y"] = rng.integers(0, 128, n).astype(np.uint16)
        h["events/t"] = np.sort(rng.integers(0, dur_us, n)).astype(np.int64) + 3_000_000
        h["events/p"] = rng.choice([-1, 1], n).astype(np.int8)
    return f


def test_capture_with_trajectory_and_ros_calib(tmp_path):
    from panoscan.format import Scene
    from panoscan.pipeline.capture import capture_scene

    ev = _events_file(tmp_path)
    ros = tmp_path / "dvs128.yaml"
    ros.write_text("image_width: 128\nimage_height: 128\ncamera_matrix:\n  data: [91.4, 0, 64, 0, 91.4, 64, 0, 0, 1]\n"
                   "distortion_model: plumb_bob\ndistortion_coefficients:\n  data: [0, 0, 0, 0, 0]\n")
    t = np.arange(2_900_000, 3_300_001, 10_000, dtype=np.int64)
    poses = write_tum(tmp_path / "gt.tum", t, _yaw((t - t[0]) * 1e-6))
    res = capture_scene(ev, tmp_path / "ds", calib=ros, trajectory=poses)
    src = res.attrs["trajectory_source"]
    assert src["kind"] == "file" and src["ground_truth"] is False and src["format"] == "tum"
    with Scene(res.path) as s:
        tt, qq = s.trajectory
        assert s.camera.fx == 91.4 and s.camera.width == 128
    assert tt[0] == 0 and np.all(np.diff(tt) == 1000)
    t0 = res.attrs["t_offset_us"]
    assert np.max(quat_angle(qq, _yaw((tt + t0 - t[0]) * 1e-6))) < 1e-9


def test_capture_refuses_moving_trajectory_and_leaves_nothing(tmp_path):
    from panoscan.pipeline.capture import capture_scene

    ev = _events_file(tmp_path)
    walk = tmp_path / "walk.tum"
    walk.write_text("3 0 0 0 0 0 0 1\n3.2 1.0 0 0 0 0 0 1\n")
    with pytest.raises(PanoScanError, match="max_translation_m"):
        capture_scene(ev, tmp_path / "ds", size=(128, 128), trajectory=walk)
    assert not (tmp_path / "ds" / "manifest.json").exists()
    assert not list((tmp_path / "ds").glob("scenes/*")) if (tmp_path / "ds").exists() else True


@pytest.mark.skipif(not ECD.is_dir(), reason="../shared/data/events/ecd_rotation not present")
def test_capture_poses_es_icp_through_the_registry(tmp_path):
    from panoscan.pipeline.capture import CaptureConfig, capture_scene

    res = capture_scene(ECD / "poster_rotation", tmp_path / "ds", sensor="davis240",
                        config=CaptureConfig(poses="es-icp", trajectory_is_gt=True))
    src = res.attrs["trajectory_source"]
    assert src["kind"] == "es-icp" and src["ground_truth"] is False  # never ground truth, even if declared
    assert any("motion.txt" in n and "not used" in n for n in res.notes)
    assert res.record["trajectory"] == "es-icp" and res.record["trajectory_ground_truth"] is False


def test_generate_replays_a_poses_file(tmp_path):
    from panoscan.format import Scene
    from panoscan.pipeline.generate import generate, preset_config
    from panoscan.trajectories import sample_scan

    tr = sample_scan("yaw-sweep", np.random.default_rng(2), duration_s=0.6, speed_dps=(30, 30), ramp_s=(0.1, 0.1))
    k = np.arange(0, len(tr.t_us), 10)
    poses = write_tum(tmp_path / "p.tum", tr.t_us[k] + 7_000_000, tr.q[k])
    ros = tmp_path / "cam.yaml"
    ros.write_text("image_width: 64\nimage_height: 48\ncamera_matrix:\n  data: [55.4, 0, 31.5, 0, 55.4, 23.5, 0, 0, 1]\n"
                   "distortion_model: none\ndistortion_coefficients:\n  data: []\n")
    cfg = preset_config("tiny", n=1, n_test=1, sensor=f"file:{ros}", scan=f"file:{poses}",
                        scan_overrides={"time_scale": 2.0})
    generate(cfg, tmp_path / "ds", progress=False)
    with Scene(next((tmp_path / "ds" / "scenes").glob("*.h5"))) as s:
        t, q = s.trajectory
        assert s.camera.fx == 55.4 and s.attrs["scan"]["preset"] == "file"
    assert t[-1] == 2 * int(tr.t_us[k][-1]) and np.all(np.diff(t) == 1000)
    np.testing.assert_allclose(np.degrees(quat_angle(q[::20], tr.quats(t[::20] // 2))), 0, atol=1e-3)
