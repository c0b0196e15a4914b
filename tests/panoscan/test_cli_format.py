"""`panoscan validate` and `panoscan info`: problems as `path: field: message`, one-line errors, datasets."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from panoscan.cli import main
from panoscan.events import EVENT_DTYPE
from panoscan.format import SceneWriter, file_sha256
from panoscan.geometry import Camera

REPO = Path(__file__).resolve().parents[2]
W, H = 64, 48


def make_scene(path: Path, n: int = 20_000, scene_id: str = "scene-0000", seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, 1_000_000, n))
    ev["x"], ev["y"] = rng.integers(0, W, n), rng.integers(0, H, n)
    ev["p"] = np.where(rng.random(n) < 0.75, 1, -1)
    t = np.arange(0, 1_000_001, 1000, dtype=np.int64)
    a = np.radians(30.0) * t * 1e-6  # 30 deg/s yaw
    q = np.stack([np.cos(a / 2), 0 * a, np.sin(a / 2), 0 * a], axis=1)
    mask = np.zeros((32, 64), np.uint8)
    mask[:, :16] = 1
    with SceneWriter(path, width=W, height=H, chunk_events=4096) as w:
        w.write_calibration(Camera.pinhole(W, H, 70.0))
        for i in range(0, n, 5000):
            w.write_events(ev[i:i + 5000])
        w.write_trajectory(t, q)
        w.write_gt(np.full((32, 64), 0.5, np.float32), mask)
        w.set_attrs(scene_id=scene_id, split="test", seed=seed, source={"kind": "procedural", "id": "p", "sha256": "0"},
                    sensor="tiny", scan={"preset": "yaw-sweep"}, simulator={"pos_threshold": 0.2}, renderer="remap")
    return path


@pytest.fixture
def scene(tmp_path) -> Path:
    return make_scene(tmp_path / "scene.h5")


def _truncated(scene: Path, tmp_path: Path) -> Path:
    p = tmp_path / "cut.h5"
    data = scene.read_bytes()
    p.write_bytes(data[: len(data) * 2 // 3])
    return p


def _wrong_schema(scene: Path, tmp_path: Path) -> Path:
    p = tmp_path / "v9.h5"
    shutil.copy(scene, p)
    with h5py.File(p, "r+") as f:
        f.attrs["schema_version"] = 9
    return p


def _not_hdf5(scene: Path, tmp_path: Path) -> Path:
    p = tmp_path / "text.h5"
    p.write_text("t x y p\n0 1 2 1\n")
    return p


def _no_schema(scene: Path, tmp_path: Path) -> Path:
    p = tmp_path / "foreign.h5"
    with h5py.File(p, "w") as f:
        f["events/x"] = np.zeros(3, np.uint16)
    return p


BROKEN = {"truncated": (_truncated, "truncated"), "wrong_schema": (_wrong_schema, "schema"),
          "not_hdf5": (_not_hdf5, "not a readable HDF5"), "no_schema": (_no_schema, "schema_version")}


def test_validate_valid_scene(scene, capsys):
    assert main(["validate", str(scene)]) == 0
    out = capsys.readouterr().out
    assert "all valid" in out and "problem" not in out


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_validate_broken_file_one_line(scene, tmp_path, capsys, case):
    make, word = BROKEN[case]
    bad = make(scene, tmp_path)
    assert main(["validate", "-q", str(bad)]) == 1
    cap = capsys.readouterr()
    lines = (cap.out + cap.err).strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{bad}: ") and word in lines[0], lines
    assert "Traceback" not in cap.out + cap.err


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_info_broken_file_one_line(scene, tmp_path, capsys, case):
    make, word = BROKEN[case]
    bad = make(scene, tmp_path)
    assert main(["info", str(bad)]) == 1
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and word in lines[0], lines
    assert lines[0].startswith("panoscan info: error: ")


@pytest.mark.parametrize("command", ["validate", "info"])
def test_truncated_file_in_a_real_process(scene, tmp_path, command):
    """The console entry point itself: exit code 1, one line on stderr, no traceback."""
    bad = _truncated(scene, tmp_path)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "panoscan", command, str(bad)], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr + r.stdout
    msg_lines = [ln for ln in (r.stdout + r.stderr).splitlines() if str(bad) in ln]
    assert len(msg_lines) == 1 and "truncated" in msg_lines[0]


def test_validate_reports_problems_and_json(scene, tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    shutil.copy(scene, bad)
    with h5py.File(bad, "r+") as f:
        f["events/x"][7] = W + 1
        f["gt/mask"][0, 0] = 5
    assert main(["validate", str(scene), str(bad)]) == 1
    out = capsys.readouterr().out
    assert f"{bad}: /events/x: " in out and f"{bad}: /gt/mask: " in out and f"{scene}:" not in out
    assert main(["validate", "--json", str(bad)]) == 1
    data = json.loads(capsys.readouterr().out)
    assert isinstance(data, list) and {d["field"] for d in data} == {"/events/x", "/gt/mask"}
    assert all(d["path"] == str(bad) and d["message"] for d in data)
    assert main(["validate", "--json", str(scene)]) == 0
    assert json.loads(capsys.readouterr().out) == []


def _dataset(tmp_path: Path, n: int = 3) -> Path:
    root = tmp_path / "ds"
    (root / "scenes").mkdir(parents=True)
    (root / "splits").mkdir()
    scenes = {}
    for i in range(n):
        sid = f"scene-{i:04d}"
        p = make_scene(root / "scenes" / f"{sid}.h5", n=2000, scene_id=sid, seed=i)
        scenes[sid] = {"status": "complete", "file": f"scenes/{sid}.h5", "sha256": file_sha256(p), "split": "test"}
    scenes["scene-0099"] = {"status": "failed", "error": "RuntimeError: boom", "split": "test"}
    (root / "manifest.json").write_text(json.dumps({"schema_version": 1, "scenes": scenes}))
    (root / "splits" / "test.txt").write_text("".join(f"{s}\n" for s in scenes))
    return root


def test_validate_dataset_folder(tmp_path, capsys):
    root = _dataset(tmp_path)
    # the failed scene makes the dataset incomplete (bench refuses it): one problem, with its error
    assert main(["validate", str(root)]) == 1
    out = capsys.readouterr().out
    assert "incomplete: 1 failed (e.g. scene-0099: RuntimeError: boom)" in out
    assert "3 scene file(s) checked: 1 problem(s)" in out
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["scenes"].pop("scene-0099")
    (root / "manifest.json").write_text(json.dumps(manifest))
    (root / "splits" / "test.txt").write_text("".join(f"{s}\n" for s in manifest["scenes"]))
    assert main(["validate", str(root)]) == 0
    assert "3 scene file(s) checked: all valid" in capsys.readouterr().out


@pytest.mark.parametrize("defect", ["checksum", "missing_file", "unlisted_file", "bad_scene", "bad_manifest",
                                    "split_unknown", "scene_id_mismatch"])
def test_validate_dataset_defects(tmp_path, capsys, defect):
    root = _dataset(tmp_path)
    man = json.loads((root / "manifest.json").read_text())
    target = root / "scenes" / "scene-0001.h5"
    if defect == "checksum":
        man["scenes"]["scene-0001"]["sha256"] = "0" * 64
        want = f"{target}: sha256: "
    elif defect == "missing_file":
        target.unlink()
        want = f"{target}: file: listed as complete"
    elif defect == "unlisted_file":
        extra = make_scene(root / "scenes" / "scene-0007.h5", n=100)
        want = f"{extra}: manifest: "
    elif defect == "bad_scene":
        with h5py.File(target, "r+") as f:
            f["events/p"][3] = 0
        man["scenes"]["scene-0001"]["sha256"] = file_sha256(target)
        want = f"{target}: /events/p: "
    elif defect == "bad_manifest":
        (root / "manifest.json").write_text("{not json")
        man = None
        want = f"{root / 'manifest.json'}: manifest: not readable JSON"
    elif defect == "split_unknown":
        with open(root / "splits" / "test.txt", "a") as fh:
            fh.write("scene-0123\n")
        want = "scene-0123"
    else:
        shutil.copy(root / "scenes" / "scene-0000.h5", target)
        man["scenes"]["scene-0001"]["sha256"] = file_sha256(target)
        want = f"{target}: attrs/scene_id: "
    if man is not None:
        (root / "manifest.json").write_text(json.dumps(man))
    assert main(["validate", str(root)]) == 1
    out = capsys.readouterr().out
    assert want in out, out


def test_info_text_and_json(scene, capsys):
    assert main(["info", str(scene)]) == 0
    text = capsys.readouterr().out
    for word in ("20,000", "64 x 48", "75.", "% positive", "yaw span 30.0 deg", "32 x 64", "coverage 25.0 %",
                 "bytes/event", "scene-0000", "yaw-sweep", "pos_threshold"):
        assert word in text, (word, text)
    assert main(["info", "--json", str(scene)]) == 0
    info = json.loads(capsys.readouterr().out)
    ev = info["events"]
    assert ev["count"] == 20_000 and 0.7 < ev["positive_fraction"] < 0.8
    assert abs(ev["duration_s"] - 1.0) < 1e-3 and abs(ev["rate_meps"] - 0.02) < 1e-3
    tr = info["trajectory"]
    assert abs(tr["mean_speed_dps"] - 30.0) < 1e-6 and abs(tr["max_speed_dps"] - 30.0) < 1e-6
    assert abs(tr["yaw_span_deg"] - 30.0) < 1e-6 and abs(tr["rate_hz"] - 1000) < 1e-6
    assert info["gt"]["shape"] == [32, 64] and info["gt"]["coverage"] == 0.25
    assert info["calibration"]["width"] == W and info["attrs"]["seed"] == 0
    assert info["file_bytes"] == scene.stat().st_size
    assert info["bytes_per_event"] == pytest.approx(scene.stat().st_size / 20_000)


def test_commands_listed_in_help(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "validate" in out and "info" in out
