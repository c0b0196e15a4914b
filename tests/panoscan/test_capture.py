"""Real captures: event/calibration/angular-velocity readers, `panoscan capture`, the capture file's
validation and its contact sheet. Tiny recordings are made here; the real files of ../shared/data/events
are used when present (skipped otherwise)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from panoscan.cli import main
from panoscan.errors import PanoScanError
from panoscan.events import EVENT_DTYPE
from panoscan.format import Scene, SceneWriter, file_sha256, validate
from panoscan.geometry import Camera, quat_angle, rotvec_to_quat
from panoscan.pipeline.capture import CaptureConfig, capture_scene, default_pano_shape, load_capture_manifest
from panoscan.pipeline.readers import (
    AngularVelocity,
    detect_format,
    integrate_angular_velocity,
    parse_size,
    read_angular_velocity,
    read_calibration,
    read_events,
    read_hdf5_events,
    read_npy_events,
    read_text_events,
)

W, H = 40, 30
ECD_CALIB = ("199.092366542 198.82882047 132.192071378 110.712660011 -0.368436311798 0.150947243557 "
             "-0.000296130534385 -0.000759431726241 0.0\n")
ECD_CLIPS = {"boxes_rotation": 30_000, "dynamic_rotation": 30_000, "poster_rotation": 30_000,
             "shapes_rotation": 20_000}


def _rows(rng, n=500, t0_s=13.5, dur_s=0.05):
    t = np.sort(t0_s + rng.random(n) * dur_s)
    return t, rng.integers(0, W, n), rng.integers(0, H, n), rng.integers(0, 2, n)


def write_text(path: Path, rng, *, n=500, seconds=True, signed=False, header=None, t0_s=13.5, dur_s=0.05) -> Path:
    t, x, y, p = _rows(rng, n, t0_s, dur_s)
    if signed:
        p = 2 * p - 1
    lines = ["# a comment"] + ([header] if header else [])
    for ti, xi, yi, pi in zip(t, x, y, p):
        lines.append(f"{ti:.9f} {xi} {yi} {pi}" if seconds else f"{int(round(ti * 1e6))} {xi} {yi} {pi}")
    path.write_text("\n".join(lines) + "\n")
    return path


def ecd_folder(root: Path, rng, *, omega="0.5 -1.0 0.1", n=500) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    write_text(root / "events.txt", rng, n=n)
    (root / "calib.txt").write_text("30.0 30.0 19.5 14.5 -0.1 0.01 0.0 0.0 0.0\n")
    if omega is not None:
        (root / "motion.txt").write_text(omega + "\n")
    return root


# ------------------------------------------------------------------------------------------------ readers
def test_text_seconds_01_polarity_shifted_to_zero(tmp_path, rng):
    f = write_text(tmp_path / "ev.txt", rng)
    raw = np.loadtxt(f)
    rec = read_events(f)
    ev = rec.events
    assert rec.format == "text" and rec.t_unit == "s" and rec.polarity_encoding == "0/1"
    assert ev.dtype == EVENT_DTYPE and len(ev) == 500 and ev["t"][0] == 0
    assert rec.t_offset_us == int(np.rint(raw[0, 0] * 1e6))
    assert np.array_equal(ev["t"] + rec.t_offset_us, np.rint(raw[:, 0] * 1e6).astype(np.int64))
    assert np.array_equal(ev["x"], raw[:, 1]) and np.array_equal(ev["y"], raw[:, 2])
    assert np.array_equal(ev["p"], np.where(raw[:, 3] > 0, 1, -1))
    assert rec.size is None and rec.resorted == 0


def test_text_integer_us_signed_with_size_header(tmp_path, rng):
    f = write_text(tmp_path / "ev.txt", rng, seconds=False, signed=True, header=f"{W} {H}", dur_s=0.1)
    rec = read_text_events(f, block_lines=37)  # blocks do not change the result
    raw = np.loadtxt(f, skiprows=2)
    assert rec.t_unit == "us" and rec.polarity_encoding == "-1/+1" and rec.size == (W, H)
    assert np.array_equal(rec.events["t"] + rec.t_offset_us, raw[:, 0].astype(np.int64))
    assert np.array_equal(rec.events["p"], raw[:, 3])
    # the same file read as seconds would span 1.2 days: refused as a unit mistake
    with pytest.raises(PanoScanError, match="time-unit mistake"):
        read_text_events(f, t_unit="s")


def test_text_unsorted_is_sorted_and_counted(tmp_path):
    f = tmp_path / "ev.txt"
    f.write_text("0.000010 1 1 1\n0.000005 2 2 0\n0.000020 3 3 1\n")
    rec = read_events(f)
    assert rec.resorted == 1 and rec.events["t"].tolist() == [0, 5, 15] and rec.events["x"].tolist() == [2, 1, 3]


@pytest.mark.parametrize("text, match", [
    ("0.1 1 2\n", "3 columns"),
    ("0.1 1 2 1\n0.2 1 x 1\n", "not `t x y p`"),
    ("0.1 1 2 1\n0.2 1 2 -1\n0.3 1 2 0\n", "polarity"),
    ("0.1 1 2 2\n", "polarity"),
    ("0.1 1.5 2 1\n", "x must be integer"),
    ("0.1 -1 2 1\n", "not a pixel coordinate"),
    ("10 1 2 1\n10.5 1 2 1\n", "fractions of a microsecond"),
    ("# only a comment\n", "no events"),
])
def test_text_errors_name_the_problem(tmp_path, text, match):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(PanoScanError, match=match) as exc:
        read_events(f, t_unit="us" if text.startswith("10 ") else "auto")
    assert str(f) in str(exc.value)


def test_hdf5_layouts(tmp_path, rng):
    n = 300
    t = np.sort(rng.integers(0, 50_000, n))
    x, y, p = rng.integers(0, W, n), rng.integers(0, H, n), rng.integers(0, 2, n)
    dsec = tmp_path / "dsec.h5"
    with h5py.File(dsec, "w") as f:
        g = f.create_group("events")
        g["x"], g["y"], g["t"], g["p"] = x.astype(np.uint16), y.astype(np.uint16), t, p.astype(np.uint8)
        f["t_offset"] = np.int64(1_000_000)
        g.attrs["width"], g.attrs["height"] = W, H
    rec = read_events(dsec)
    assert rec.format == "hdf5" and rec.layout == "/events/{x,y,t,p}" and rec.t_unit == "us" and rec.size == (W, H)
    assert rec.t_offset_us == int(t[0]) + 1_000_000 and np.array_equal(rec.events["t"], t - t[0])
    evl = tmp_path / "evl.hdf5"  # event-vision-library: /raw_events, t float seconds, p bool
    with h5py.File(evl, "w") as f:
        g = f.create_group("raw_events")
        g["x"], g["y"], g["t"], g["p"] = x.astype(np.int32), y.astype(np.int32), t * 1e-6, p.astype(bool)
    rec2 = read_hdf5_events(evl)
    assert rec2.t_unit == "s" and np.array_equal(rec2.events, rec.events) and rec2.size is None
    comp = tmp_path / "cd.h5"  # Prophesee-style compound dataset
    arr = np.zeros(n, dtype=[("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
    arr["x"], arr["y"], arr["p"], arr["t"] = x, y, p, t
    with h5py.File(comp, "w") as f:
        f.create_group("CD")["events"] = arr
    assert np.array_equal(read_events(comp).events, rec.events)
    np.save(tmp_path / "ev.npy", arr)
    assert np.array_equal(read_npy_events(tmp_path / "ev.npy").events, rec.events)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["frames"] = np.zeros((2, 3, 3))
    with pytest.raises(PanoScanError, match=r"no event layout found .* /frames"):
        read_events(other)

def test_array_time_units(tmp_path, rng):
    def save(name, t):
        a = np.zeros(len(t), dtype=[("x", "u2"), ("y", "u2"), ("t", t.dtype), ("p", "i1")])
        a["t"], a["p"] = t, 1
        np.save(tmp_path / name, a)
        return tmp_path / name

    us = np.arange(0, 50_000, 100)  # 50 ms of events
    # microseconds stored as float64 are microseconds (the whole-number rule), not 50 000 s
    rec = read_npy_events(save("f64us.npy", us.astype(np.float64)))
    assert rec.t_unit == "us" and int(rec.events["t"][-1]) == 49_900
    rec = read_npy_events(save("f64s.npy", 13.5 + us * 1e-6))
    assert rec.t_unit == "s" and int(rec.events["t"][-1]) == 49_900 and rec.t_offset_us == 13_500_000
    assert read_npy_events(save("i64.npy", us)).t_unit == "us"
    # float32 seconds far from zero cannot hold microseconds: refused, not quantised
    with pytest.raises(PanoScanError, match="float32, which resolves only"):
        read_npy_events(save("f32s.npy", (1000.0 + us * 1e-6).astype(np.float32)))
    assert read_npy_events(save("f32small.npy", (us * 1e-6 + 1e-7).astype(np.float32))).t_unit == "s"



@pytest.mark.parametrize("name, head, fmt", [
    ("a.aedat4", b"#!AER-DAT4.0\r\n\x00\x01", "AEDAT 4"),
    ("a.aedat", b"#!AER-DAT2.0\r\n", "AEDAT 2/3"),
    ("a.raw", b"% evt 3.0\n% x\n\x00\x8b", "Prophesee RAW"),
    ("a.bin", b"\x83\x02\x80\x00\x06\x0c", "N-MNIST"),
    ("a.bag", b"#ROSBAG V2.0\n", "ROS bag"),
])
def test_unsupported_formats_are_named(tmp_path, name, head, fmt):
    f = tmp_path / name
    f.write_bytes(head + b"\x00" * 64)
    with pytest.raises(PanoScanError, match=f"{fmt}.* not supported"):
        detect_format(f)
    junk = tmp_path / "junk.dat2"
    junk.write_bytes(b"\x00\xff\xfe" * 50)
    with pytest.raises(PanoScanError, match="unrecognised binary"):
        read_events(junk)


def test_calibration_files(tmp_path):
    f = tmp_path / "calib.txt"
    f.write_text(ECD_CALIB)
    cam = read_calibration(f, 240, 180)
    assert cam == Camera.preset("davis240")  # the preset was copied from the ECD calib.txt
    f.write_text("100 101 20 15\n")
    cam = read_calibration(f, W, H)
    assert cam.distortion == "none" and (cam.fx, cam.fy, cam.cx, cam.cy) == (100, 101, 20, 15)
    f.write_text("100 101 20 15 0.1\n")
    with pytest.raises(PanoScanError, match="5 numbers"):
        read_calibration(f, W, H)
    f.write_text("-100 101 20 15\n")
    with pytest.raises(PanoScanError, match="fx, fy > 0"):
        read_calibration(f, W, H)
    j = tmp_path / "cam.json"
    j.write_text(json.dumps(Camera.preset("dvs128").to_dict()))
    assert read_calibration(j, 128, 128) == Camera.preset("dvs128")
    with pytest.raises(PanoScanError, match="is for 128 x 128"):
        read_calibration(j, W, H)
    for bad, match in (({"width": None}, "must be integers"), ({"K": "x"}, "not a valid camera")):
        j.write_text(json.dumps(bad))
        with pytest.raises(PanoScanError, match=match):
            read_calibration(j, W, H)


def test_angular_velocity_constant_and_gyro_log(tmp_path):
    f = tmp_path / "motion.txt"
    f.write_text("0.5 -1.0 0.1\n")
    av = read_angular_velocity(f)
    assert av.kind == "constant" and av.omega.tolist() == [[0.5, -1.0, 0.1]]
    t, q = integrate_angular_velocity(av, 20_500)
    assert t[0] == 0 and t[-1] >= 20_500 and np.all(np.diff(t) == 1000)
    w = np.array([0.5, -1.0, 0.1])
    assert np.allclose(q, rotvec_to_quat(w[None] * t[:, None] * 1e-6), atol=1e-12)
    assert np.allclose(quat_angle(q[0], q), np.linalg.norm(w) * t * 1e-6, atol=1e-9)
    # a gyro log of the same constant rate, in seconds on the events' original clock
    log = tmp_path / "gyro.txt"
    ts = 13.5 + np.arange(0, 0.03, 0.002)
    log.write_text("".join(f"{v:.6f} 0.5 -1.0 0.1\n" for v in ts))
    g = read_angular_velocity(log, t_offset_us=13_500_000)
    assert g.kind == "gyro_log" and g.t_us[0] == 0 and g.meta["t_unit"] == "s"
    t2, q2 = integrate_angular_velocity(g, 20_500)
    assert np.array_equal(t2, t) and np.allclose(q2, q, atol=1e-9)
    # a rate that changes sign halfway comes back to the start
    flip = AngularVelocity(omega=np.array([[0, 1.0, 0], [0, -1.0, 0]]), t_us=np.array([0, 10_000]), kind="gyro_log")
    _, q3 = integrate_angular_velocity(flip, 20_000)
    assert quat_angle(q3[0], q3[10]) == pytest.approx(0.01, abs=1e-9) and quat_angle(q3[0], q3[20]) < 1e-9
    # a log faster than the trajectory (2 kHz, alternating 0 and 2 rad/s about z) is integrated, every sample
    fast = AngularVelocity(omega=np.tile([[0, 0, 0.0], [0, 0, 2.0]], (1000, 1)), t_us=np.arange(2000) * 500,
                           kind="gyro_log")
    t4, q4 = integrate_angular_velocity(fast, 1_000_000)
    assert t4[-1] == 1_000_000 and quat_angle(q4[0], q4[-1]) == pytest.approx(1.0, abs=1e-9)
    # off-grid samples too: 0 rad/s until 1.5 ms, then 1 rad/s: 0.5 mrad at 2 ms
    late = AngularVelocity(omega=np.array([[0, 0, 0.0], [0, 0, 1.0]]), t_us=np.array([0, 1500]), kind="gyro_log")
    t5, q5 = integrate_angular_velocity(late, 3000)
    assert quat_angle(q5[0], q5[2]) == pytest.approx(0.5e-3, abs=1e-12) and t5.tolist() == [0, 1000, 2000, 3000]
    f.write_text("0.5 -1.0\n")
    with pytest.raises(PanoScanError, match="wx wy wz"):
        read_angular_velocity(f)
    with pytest.raises(PanoScanError, match=">= 1000 Hz"):
        integrate_angular_velocity(av, 1000, rate_hz=500)


def test_parse_size():
    assert parse_size("240x180") == (240, 180)
    for bad in ("240", "240x", "0x10", "ax b", "70000x10"):
        with pytest.raises(PanoScanError, match="--size"):
            parse_size(bad)


# ------------------------------------------------------------------------------------------------ capture
def test_capture_scene_writes_a_valid_capture(tmp_path, rng):
    folder = ecd_folder(tmp_path / "clip_a", rng)
    ds = tmp_path / "ds"
    res = capture_scene(folder, ds, size=(W, H), command="panoscan capture clip_a")
    assert res.path == ds / "scenes" / "clip_a.h5" and validate(res.path) == []
    with Scene(res.path) as sc:
        a = sc.attrs
        assert a["content"] == "capture" and a["real"] is True and a["split"] == "test"
        assert a["source"]["kind"] == "real" and a["source"]["sha256"] == file_sha256(folder / "events.txt")
        assert a["source"]["calibration"]["sha256"] == file_sha256(folder / "calib.txt")
        assert a["command"] == "panoscan capture clip_a" and a["versions"]["panoscan"] == a["panoscan_version"]
        assert "simulator" not in a and "seed" not in a and not sc.has_gt
        ts = a["trajectory_source"]
        assert ts["ground_truth"] is False and ts["kind"] == "imu_constant_angular_velocity" and "estimate" in ts["note"]
        assert ts["sha256"] == file_sha256(folder / "motion.txt")
        assert sc.camera == read_calibration(folder / "calib.txt", W, H)
        assert a["pano_shape"] == list(default_pano_shape(sc.camera)) == [64, 128]
        t, q = sc.trajectory
        assert t[-1] >= sc.t_range_us[1] and np.allclose(q[-1], rotvec_to_quat(np.array([0.5, -1.0, 0.1]) * t[-1] * 1e-6))
        raw = np.loadtxt(folder / "events.txt")
        assert sc.num_events == 500 and a["t_offset_us"] == int(np.rint(raw[0, 0] * 1e6))
    man = json.loads((ds / "manifest.json").read_text())
    rec = man["scenes"]["clip_a"]
    assert man["kind"] == "panoscan-capture" and rec["sha256"] == file_sha256(res.path) and rec["events"] == 500
    assert rec["trajectory_ground_truth"] is False and man["counts"] == {"train": 0, "val": 0, "test": 1}
    assert (ds / "splits" / "test.txt").read_text() == "clip_a\n" and (ds / "splits" / "train.txt").read_text() == ""
    assert "clip_a" in (ds / "DATASET.md").read_text()


def test_capture_without_trajectory_has_no_reference_free_scores_and_no_errors(tmp_path, rng):
    # the events cannot be mapped to the sphere without poses: the metrics do not apply (not metric errors,
    # which would be scored again on every run and fail --strict)
    from benchmark.harness import run_benchmark

    ds = tmp_path / "ds"
    capture_scene(write_text(tmp_path / "rec.txt", rng), ds, size=(W, H))
    for k in range(2):
        r = run_benchmark("gray", ds, metrics=["e_align", "js_divergence"], out_dir=tmp_path / "res")
        rec = r.records["rec"]
        assert rec["status"] == "ok" and rec["metrics"] == {} and not rec.get("metric_errors")
        assert r.summary["metric_failures"] == {} and r.summary["counts"]["rescored"] == 0
    assert r.summary["counts"]["skipped"] == 1  # the second run kept the first one's result


def test_capture_dataset_grows_refuses_duplicates_and_generated_datasets(tmp_path, rng):
    ds = tmp_path / "ds"
    capture_scene(ecd_folder(tmp_path / "a", rng), ds, sensor=None, size=(W, H))
    capture_scene(ecd_folder(tmp_path / "b", rng, omega=None), ds, size=(W, H), config=CaptureConfig(split="val"),
                  scene_id="b2")
    man = load_capture_manifest(ds)
    assert list(man["scenes"]) == ["a", "b2"] and man["counts"] == {"train": 0, "val": 1, "test": 1}
    with Scene(ds / "scenes" / "b2.h5") as sc:
        assert "trajectory" not in sc._f and "trajectory_source" not in sc.attrs
    assert validate(ds / "scenes" / "b2.h5") == []
    before = (ds / "manifest.json").read_text()
    with pytest.raises(PanoScanError, match="already holds scene 'a'"):
        capture_scene(tmp_path / "a", ds, size=(W, H))
    assert (ds / "manifest.json").read_text() == before
    res = capture_scene(tmp_path / "a", ds, size=(W, H), force=True, config=CaptureConfig(split="train"))
    man = load_capture_manifest(ds)
    assert man["counts"] == {"train": 1, "val": 1, "test": 0} and res.record["split"] == "train"
    assert (ds / "splits" / "test.txt").read_text() == ""
    # a generated dataset is never written into; nor a folder that is not a dataset
    gen = tmp_path / "gen"
    (gen / "scenes").mkdir(parents=True)
    (gen / "manifest.json").write_text(json.dumps({"kind": "panoscan-dataset", "scenes": {}}))
    with pytest.raises(PanoScanError, match="generated .*synthetic"):
        capture_scene(tmp_path / "a", gen, size=(W, H))
    assert sorted(p.name for p in gen.iterdir()) == ["manifest.json", "scenes"]
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    with pytest.raises(PanoScanError, match="not a capture dataset"):
        capture_scene(tmp_path / "a", other, size=(W, H))
    # a capture dataset's own entries without a manifest yet (an import under way, or one that stopped
    # before writing it) are not a foreign folder
    fresh = tmp_path / "fresh"
    (fresh / "scenes").mkdir(parents=True)
    (fresh / "scenes" / "b.h5.partial").write_bytes(b"")
    (fresh / ".capture.lock").write_text("")
    assert capture_scene(tmp_path / "a", fresh, size=(W, H)).path == fresh / "scenes" / "a.h5"
    with pytest.raises(PanoScanError, match="scene id"):
        capture_scene(tmp_path / "a", tmp_path / "ds3", size=(W, H), scene_id="../x")


def test_capture_trajectory_declared_ground_truth(tmp_path, rng):
    res = capture_scene(ecd_folder(tmp_path / "a", rng), tmp_path / "ds", size=(W, H),
                        config=CaptureConfig(trajectory_is_gt=True))
    assert res.attrs["trajectory_source"]["ground_truth"] is True and res.record["trajectory_ground_truth"] is True


def test_capture_sensor_errors(tmp_path, rng):
    folder = ecd_folder(tmp_path / "a", rng)
    with pytest.raises(PanoScanError, match="sensor size is not in the file"):
        capture_scene(folder, tmp_path / "ds", calib=None)
    with pytest.raises(PanoScanError, match=r"events.txt: event \d+: x = \d+ outside the sensor \(0 <= x < width 20\)"):
        capture_scene(folder, tmp_path / "ds", size=(20, H))
    hdr = write_text(tmp_path / "h.txt", rng, header=f"{W + 2} {H}")
    with pytest.raises(PanoScanError, match=f"the file says the sensor is {W + 2} x {H}"):
        capture_scene(hdr, tmp_path / "ds", size=(W, H))
    with pytest.raises(PanoScanError, match="camera is 40 x 30|calibration"):
        capture_scene(folder, tmp_path / "ds", sensor="dvs128", calib=tmp_path / "nope.txt")
    # the header's size is enough; no calibration: a nominal pinhole, said so
    res = capture_scene(hdr, tmp_path / "ds", angular_velocity=None)
    assert res.record["size"] == [W + 2, H] and "nominal pinhole" in res.attrs["calibration_source"]
    assert not (tmp_path / "ds" / "scenes" / "a.h5").exists()


def test_capture_cli(tmp_path, rng, capsys):
    a, b = ecd_folder(tmp_path / "a", rng), ecd_folder(tmp_path / "b", rng)
    ds = tmp_path / "ds"
    assert main(["capture", str(a), str(b), "--out", str(ds), "--size", f"{W}x{H}", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["scene_id"] for s in out["scenes"]] == ["a", "b"] and out["scenes"][0]["events"] == 500
    assert any("motion.txt" in n for n in out["scenes"][0]["notes"])
    with Scene(ds / "scenes" / "a.h5") as sc:
        assert sc.attrs["command"].startswith("panoscan capture ") and "--size" in sc.attrs["command"]
    assert main(["capture", str(a), str(b), "--out", str(ds), "--id", "x", "--size", f"{W}x{H}"]) == 1
    assert "--id names one scene" in capsys.readouterr().err
    assert main(["capture", str(a), "--out", str(ds), "--size", "40"]) == 1
    assert main(["validate", str(ds)]) == 0
    assert main(["info", str(ds / "scenes" / "a.h5")]) == 0
    assert "ground truth  none" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------- validation
@pytest.fixture
def capture_file(tmp_path, rng) -> Path:
    return capture_scene(ecd_folder(tmp_path / "clip", rng), tmp_path / "ds", size=(W, H)).path


def _defect(f: h5py.File, defect: str) -> None:
    if defect == "gt_present":
        g = f.create_group("gt")
        g["luma"] = np.zeros((8, 16), np.float32)
    elif defect == "simulator_present":
        f.attrs["simulator"] = "{}"
    elif defect == "no_trajectory_source":
        del f.attrs["trajectory_source"]
    elif defect == "not_real":
        f.attrs["real"] = False
    elif defect == "source_not_real":
        f.attrs["source"] = json.dumps({"kind": "procedural", "id": "x", "sha256": "0"})
    elif defect == "pano_not_2to1":
        f.attrs["pano_shape"] = json.dumps([64, 100])
    elif defect == "missing_calibration_source":
        del f.attrs["calibration_source"]
    elif defect == "unknown_content":
        f.attrs["content"] = "movie"
    elif defect == "traj_gt_not_bool":
        f.attrs["trajectory_source"] = json.dumps({"kind": "imu", "ground_truth": "no"})
    else:
        raise AssertionError(defect)


CAPTURE_DEFECTS = {"gt_present": "/gt", "simulator_present": "attrs/simulator",
                   "no_trajectory_source": "attrs/trajectory_source", "not_real": "attrs/real",
                   "source_not_real": "attrs/source", "pano_not_2to1": "attrs/pano_shape",
                   "missing_calibration_source": "attrs/calibration_source", "unknown_content": "attrs/content",
                   "traj_gt_not_bool": "attrs/trajectory_source"}


@pytest.mark.parametrize("defect", sorted(CAPTURE_DEFECTS))
def test_validate_capture_defects(capture_file, tmp_path, defect):
    assert validate(capture_file) == []
    bad = tmp_path / f"{defect}.h5"
    shutil.copy(capture_file, bad)
    with h5py.File(bad, "r+") as f:
        _defect(f, defect)
    fields = [p.field for p in validate(bad)]
    assert CAPTURE_DEFECTS[defect] in fields, fields


def test_validate_real_file_without_content_points_at_content(capture_file, tmp_path):
    """The reviewer's hand-made file: real = true, no content; one pointed problem, no '/gt: missing group'."""
    bad = tmp_path / "hand.h5"
    shutil.copy(capture_file, bad)
    with h5py.File(bad, "r+") as f:
        del f.attrs["content"]
    probs = validate(bad)
    assert [p.field for p in probs] == ["attrs/content"] and "content = 'capture'" in probs[0].message


def _events_only(path: Path, rng) -> Path:
    """A file as `panoscan simulate` writes it: content = "events", no trajectory, no GT."""
    ev = np.zeros(400, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, 30_000, 400))
    ev["x"], ev["y"], ev["p"] = rng.integers(0, W, 400), rng.integers(0, H, 400), rng.choice([-1, 1], 400)
    with SceneWriter(path, width=W, height=H) as w:
        w.write_events(ev)
        w.write_calibration(Camera.pinhole(W, H, 60.0))
        w.set_attrs(scene_id="sim", split="none", seed=0, content="events", sensor="custom", scan="none",
                    renderer="none", source={"kind": "simulate", "id": "f.npy", "sha256": "0" * 64},
                    simulator={"preset": "clean"})
    return path


def test_events_only_file_still_validates(tmp_path, rng):
    assert validate(_events_only(tmp_path / "sim.h5", rng)) == []


# ----------------------------------------------------------------------------------------------- inspect
def test_inspect_capture_and_events_only_files(tmp_path, rng, capsys):
    import cv2

    ds = tmp_path / "ds"
    with_traj = capture_scene(ecd_folder(tmp_path / "a", rng, n=3000), ds, size=(W, H)).path
    no_traj = capture_scene(ecd_folder(tmp_path / "b", rng, omega=None), ds, size=(W, H)).path
    sim = _events_only(tmp_path / "sim.h5", rng)
    expect = {with_traj: ["sphere_events", "sensor_events", "event_rate", "trajectory"],
              no_traj: ["sensor_events", "event_rate"], sim: ["sensor_events", "event_rate"]}
    for path, panels in expect.items():
        out = tmp_path / f"{path.stem}.png"
        assert main(["inspect", str(path), "--out", str(out), "--json"]) == 0, capsys.readouterr().err
        facts = json.loads(capsys.readouterr().out)
        assert [p for p in facts["panels"] if p != "sphere_events_crop"] == panels
        assert facts["coverage"] is None and facts["events"] > 0
        img = cv2.imread(str(out))
        assert img is not None and img.shape[1] == 1024 and img.std() > 5
        with Scene(path) as sc:
            ev = sc.events()
            assert facts["sensor_pixels_with_events"] == len(np.unique(ev["y"].astype(int) * W + ev["x"]))
    assert main(["inspect", str(no_traj), "--out", str(tmp_path / "x.png")]) == 0
    assert "no ground truth" in capsys.readouterr().out


def test_sensor_images_and_rate_are_exact():
    from panoscan.pipeline.inspect_scene import event_rate, sensor_event_images

    ev = np.zeros(5, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"], ev["t"] = [0, 0, 3, 3, 1], [0, 0, 2, 2, 1], [1, -1, 1, 1, -1], [0, 10, 20, 30, 39]
    pos, neg = sensor_event_images(ev, 4, 3)
    assert pos.shape == (3, 4) and pos[0, 0] == 1 and neg[0, 0] == 1 and pos[2, 3] == 2 and neg[1, 1] == 1
    assert pos.sum() == 3 and neg.sum() == 2
    _, rp, rn = event_rate(ev["t"], ev["p"], 0, 40, 4)
    assert rp.tolist() == [1, 0, 1, 1] and rn.tolist() == [0, 1, 0, 1]


# ------------------------------------------------------------------------------------------ real data
def _events_dir(shared_data: Path, name: str) -> Path:
    root = shared_data / "events" / name
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    return root


@pytest.fixture(scope="module")
def ecd_root(shared_data) -> Path:
    return _events_dir(shared_data, "ecd_rotation")


@pytest.fixture(scope="module")
def formats_root(shared_data) -> Path:
    return _events_dir(shared_data, "formats")


@pytest.mark.parametrize("clip", sorted(ECD_CLIPS))
def test_real_ecd_text_reads(ecd_root, clip):
    f = ecd_root / clip / "events.txt"
    rec = read_events(f)
    first = f.open().readline().split()
    assert rec.num_events == ECD_CLIPS[clip] and rec.t_unit == "s" and rec.polarity_encoding == "0/1"
    assert rec.t_offset_us == round(float(first[0]) * 1e6) and rec.events["t"][0] == 0
    assert rec.events["x"].max() < 240 and rec.events["y"].max() < 180 and rec.resorted == 0
    assert 0 < rec.duration_us < 200_000
    assert read_calibration(ecd_root / clip / "calib.txt", 240, 180) == Camera.preset("davis240")
    av = read_angular_velocity(ecd_root / clip / "motion.txt")
    assert av.kind == "constant" and 0.1 < np.linalg.norm(av.omega) < 5


def test_real_format_samples(formats_root):
    txt, h5 = read_events(formats_root / "event.txt"), read_events(formats_root / "event.hdf5")
    assert txt.num_events == h5.num_events == 17 and h5.layout == "/raw_events/{x,y,t,p}"
    assert np.array_equal(txt.events["t"], h5.events["t"]) and np.all(txt.events["p"] == -1)
    # the two samples hold the same events with x and y exchanged (the text's columns 2/3 are the HDF5's y/x)
    assert np.array_equal(txt.events["x"], h5.events["y"]) and np.array_equal(txt.events["y"], h5.events["x"])
    npy = read_events(formats_root / "evt3_sample.npy")
    raw = np.load(formats_root / "evt3_sample.npy", mmap_mode="r")
    assert npy.num_events == len(raw) and npy.t_unit == "us" and npy.t_offset_us == int(raw["t"].min())
    assert npy.events["x"].max() < 1280 and npy.events["y"].max() < 720
    for name, fmt in (("sample.aedat4", "AEDAT 4"), ("evt2_sample.raw", "Prophesee RAW"),
                      ("evt3_sample.raw", "Prophesee RAW"), ("faces_easy_0001.bin", "N-MNIST")):
        with pytest.raises(PanoScanError, match=f"{fmt}.*not supported"):
            read_events(formats_root / name)


def test_real_format_samples_capture(formats_root, tmp_path):
    ds = tmp_path / "ds"
    capture_scene(formats_root / "event.hdf5", ds, size=(240, 240))
    capture_scene(formats_root / "evt3_sample.npy", ds, sensor="gen4")
    for sid in ("event", "evt3_sample"):
        assert validate(ds / "scenes" / f"{sid}.h5") == []
    assert main(["validate", str(ds)]) == 0


def test_real_ecd_imu_trajectory_sharpens_the_event_image(ecd_root, tmp_path):
    """The IMU rate in the camera frame, integrated as stored, focuses the events better than no motion or
    the opposite rotation (the sign and frame conventions are right)."""
    from panoscan.geometry import event_map

    ds = tmp_path / "ds"
    for clip in sorted(ECD_CLIPS):
        path = capture_scene(ecd_root / clip, ds, sensor="davis240").path
        with Scene(path) as sc:
            ev, cam, (t, q) = sc.events(), sc.camera, sc.trajectory
            w = np.array(sc.attrs["trajectory_source"]["angular_velocity_rad_s"])

        def contrast(qq):
            m = event_map(ev, cam, t, qq, 640, 1280)
            nz = m[m > 0]
            return float(np.mean(nz ** 2) / np.mean(nz) ** 2)

        imu = contrast(q)
        assert imu > contrast(rotvec_to_quat(-w[None] * t[:, None] * 1e-6)) + 0.1, clip
        assert imu > contrast(np.tile([1.0, 0, 0, 0], (len(t), 1))) + 0.1, clip


def test_real_ecd_end_to_end(ecd_root, tmp_path, capsys):
    """Capture the four ECD clips, validate, info, inspect and bench them (accumulate and gray)."""
    ds, res = tmp_path / "ecd", tmp_path / "results"
    assert main(["capture", *[str(ecd_root / c) for c in sorted(ECD_CLIPS)], "--sensor", "davis240",
                 "--out", str(ds), "-q"]) == 0
    assert main(["validate", str(ds)]) == 0
    assert "4 scene file(s) checked: all valid" in capsys.readouterr().out
    man = json.loads((ds / "manifest.json").read_text())
    assert {s: r["events"] for s, r in man["scenes"].items()} == ECD_CLIPS
    assert (ds / "splits" / "test.txt").read_text().split() == sorted(ECD_CLIPS)
    for clip in sorted(ECD_CLIPS):
        scene = ds / "scenes" / f"{clip}.h5"
        assert main(["info", "--json", str(scene)]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["gt"] is None and info["trajectory"]["samples"] > 10 and info["attrs"]["content"] == "capture"
        assert main(["inspect", str(scene), "--out", str(tmp_path / f"{clip}.png"), "-q"]) == 0
    from benchmark.scoring import scene_info as _scene_info

    info = _scene_info("poster_rotation", ds / "scenes" / "poster_rotation.h5")
    assert info.real and not info.has_gt and info.pano_shape == (640, 1280)
    # the IMU trajectory is an estimate: never a reference for trajectory metrics
    assert info.poses == "estimate" and not info.has_gt_poses
    for method in ("accumulate", "gray"):
        assert main(["bench", "--method", method, "--data", str(ds), "--split", "test", "--metrics", "e_align",
                     "js_divergence", "rotation_rmse", "--out", str(res), "-q"]) == 0, capsys.readouterr().err
    for clip in sorted(ECD_CLIPS):
        acc = json.loads((res / "ecd" / "test" / "accumulate" / f"{clip}.json").read_text())
        gray = json.loads((res / "ecd" / "test" / "gray" / f"{clip}.json").read_text())
        assert acc["status"] == gray["status"] == "ok"
        assert acc["metrics"]["e_align"] > 0.5 and gray["metrics"]["e_align"] == 0.0
        assert acc["metrics"]["js_divergence"] < gray["metrics"]["js_divergence"]
        assert "rotation_rmse" not in acc["metrics"] and acc["scene"]["poses"] == "estimate"
    assert main(["leaderboard", str(res), "-q"]) == 0
    board = capsys.readouterr().out
    assert "accumulate †" in board and "IMU-derived estimates (real captures), not ground truth" in board
    assert "Full-reference" not in board  # no ground truth: no empty table
