"""``panoscan simulate`` on tiny inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from panoscan.cli import main
from panoscan.format import Scene
from panoscan.geometry import Camera
from simulator import SimulatorConfig, simulate


def _stack(rng, n=12, h=12, w=16):
    base = rng.random((h, w + n)) * 0.8 + 0.1
    return np.stack([base[:, k:k + w] for k in range(n)]).astype(np.float32)


def test_simulate_npy_to_h5_and_txt(tmp_path, rng, capsys):
    frames = _stack(rng)
    np.save(tmp_path / "f.npy", frames)
    h5 = tmp_path / "out.h5"
    assert main(["simulate", str(tmp_path / "f.npy"), "--out", str(h5), "--fps", "1000", "--preset", "clean",
                 "--seed", "3", "--chunk", "5", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    expect = simulate(frames, np.arange(12) * 1000, SimulatorConfig.preset("clean"), seed=3)
    assert info["events"] == len(expect) > 100
    with Scene(h5) as sc:
        ev = sc.events()
        assert (sc.width, sc.height) == (16, 12)
        assert np.array_equal(ev, expect)
        assert sc.attrs["simulator"]["preset"] == "clean"
        assert sc.attrs["simulator"]["config"]["threshold_sigma"] == 0.02
        assert sc.attrs["content"] == "events" and len(sc.attrs["source"]["sha256"]) == 64
        assert sc.camera.width == 16 and "nominal" in sc.attrs["calibration_source"]
    assert main(["validate", str(h5)]) == 0, capsys.readouterr()

    txt = tmp_path / "out.txt"
    assert main(["simulate", str(tmp_path / "f.npy"), "--out", str(txt), "--fps", "1000", "--preset", "clean",
                 "--seed", "3", "-q"]) == 0
    rows = np.loadtxt(txt, dtype=np.int64)
    assert np.array_equal(rows, np.stack([expect["t"], expect["x"], expect["y"], expect["p"]], axis=1))


def test_simulate_uint8_rgb_npz_timestamps_and_sensor(tmp_path, rng):
    frames = (_stack(rng, n=6, h=30, w=30) * 255).astype(np.uint8)
    rgb = np.repeat(frames[..., None], 3, axis=-1)
    np.savez(tmp_path / "f.npz", frames=rgb)
    ts = tmp_path / "t.txt"
    np.savetxt(ts, np.array([0, 900, 2000, 2900, 4100, 5000]), fmt="%d")
    out = tmp_path / "o.h5"
    assert main(["simulate", str(tmp_path / "f.npz"), "--out", str(out), "--timestamps", str(ts),
                 "--sensor", "dvs128", "--sim-arg", "cutoff_hz=0", "-q"]) == 0
    with Scene(out) as sc:
        assert (sc.width, sc.height) == (128, 128)
        ev = sc.events()
        assert len(ev) > 0 and ev["t"].max() <= 5000 and sc.attrs["simulator"]["config"]["cutoff_hz"] == 0
        # resized frames never went through the preset's lens: a nominal pinhole at its size, said so
        assert sc.camera.distortion == "none" and "resized" in sc.attrs["calibration_source"]
        assert sc.camera.K[0, 0] == Camera.pinhole(128, 128, 60.0).K[0, 0] != Camera.preset("dvs128").K[0, 0]
    assert main(["validate", str(out), "-q"]) == 0


def test_simulate_sensor_calibration_only_for_frames_of_its_size(tmp_path, rng, capsys):
    cam = Camera.preset("dvs128")
    base = rng.random((cam.height, cam.width + 4)).astype(np.float32) * 0.8 + 0.1
    np.save(tmp_path / "f.npy", np.stack([base[:, k:k + cam.width] for k in range(4)]))
    out = tmp_path / "o.hdf5"  # .hdf5 is a scene file too
    assert main(["simulate", str(tmp_path / "f.npy"), "--out", str(out), "--fps", "500", "--sensor", "dvs128",
                 "-q"]) == 0
    with Scene(out) as sc:
        assert sc.camera.distortion == cam.distortion and np.array_equal(sc.camera.K, cam.K)
        assert sc.attrs["calibration_source"].startswith("preset dvs128")
    # another aspect ratio is refused, not stretched
    np.save(tmp_path / "wide.npy", _stack(rng, n=3, h=12, w=20))
    assert main(["simulate", str(tmp_path / "wide.npy"), "--out", str(tmp_path / "w.h5"), "--fps", "500",
                 "--sensor", "dvs128"]) == 1
    assert "resizing would stretch them" in capsys.readouterr().err and not (tmp_path / "w.h5").exists()
    for name in ("ev.npy", "ev", "ev.csv"):  # only the suffixes it can write
        assert main(["simulate", str(tmp_path / "f.npy"), "--out", str(tmp_path / name), "--fps", "500"]) == 1
        assert "unknown output type" in capsys.readouterr().err and not (tmp_path / name).exists()


def test_simulate_image_folder(tmp_path, rng):
    import cv2

    frames = (_stack(rng, n=5) * 255).astype(np.uint8)
    (tmp_path / "imgs").mkdir()
    for k, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / "imgs" / f"{k:03d}.png"), f)
    out = tmp_path / "o.txt"
    assert main(["simulate", str(tmp_path / "imgs"), "--out", str(out), "--fps", "500", "-q"]) == 0
    assert np.loadtxt(out, ndmin=2).shape[1] == 4


@pytest.mark.parametrize("make,args,message", [
    (lambda p: None, ["--fps", "100"], "no such file"),
    (lambda p: np.save(p, np.zeros((4, 5), np.float32)), ["--fps", "100"], "expected frames"),
    (lambda p: np.save(p, np.ones((3, 4, 5), np.float32)), [], "--fps F or --timestamps"),
    (lambda p: np.save(p, np.ones((3, 4, 5), np.int32)), ["--fps", "10"], "unsupported pixel type"),
    (lambda p: np.save(p, np.full((3, 4, 5), np.nan, np.float32)), ["--fps", "10"], "NaN"),
    (lambda p: np.save(p, np.ones((3, 4, 5), np.float32)), ["--fps", "10", "--preset", "bogus"], "unknown"),
])
def test_simulate_bad_input_is_one_clear_error(tmp_path, capsys, make, args, message):
    src = tmp_path / "f.npy"
    make(src)
    out = tmp_path / "o.h5"
    assert main(["simulate", str(src), "--out", str(out), *args]) == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]  # (after the progress bar, if any)
    assert last.startswith("panoscan simulate: error: ") and message in last
    assert not out.exists() and not list(tmp_path.glob("*.partial"))


def test_simulate_keeps_existing_output(tmp_path, capsys):
    np.save(tmp_path / "f.npy", np.ones((3, 4, 5), np.float32))
    out = tmp_path / "o.txt"
    out.write_text("keep me")
    assert main(["simulate", str(tmp_path / "f.npy"), "--out", str(out), "--fps", "10"]) == 1
    assert "exists" in capsys.readouterr().err and out.read_text() == "keep me"
    assert main(["simulate", str(tmp_path / "f.npy"), "--out", str(out), "--fps", "10", "--force", "-q"]) == 0
