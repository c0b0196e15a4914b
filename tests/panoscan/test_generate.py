"""End-to-end tests of `panoscan generate` on the tiny preset (synthetic panoramas, 64 x 48 sensor, 1 s scans)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numba
import numpy as np
import pytest

from panoscan.cli import main
from panoscan.pipeline.execution import Executor
from panoscan.pipeline.generate import generate, preset_config, scene_id, scene_split

REPO = Path(__file__).resolve().parents[2]


def _events(path: Path) -> dict[str, bytes]:
    with h5py.File(path, "r") as f:
        out = {k: f["events"][k][...].tobytes() for k in ("x", "y", "t", "p")}
        out["luma"] = f["gt/luma"][...].tobytes()
        out["mask"] = f["gt/mask"][...].tobytes()
        out["q"] = f["trajectory/q"][...].tobytes()
    return out


def _file_differences(a: Path, b: Path) -> list[str]:
    """What differs between two scene files beyond their bytes: attributes, dataset values, storage offsets."""
    out = []
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        def attrs(name: str, ga, gb) -> None:
            for k in sorted(set(ga.attrs) | set(gb.attrs)):
                if k not in ga.attrs or k not in gb.attrs or not np.array_equal(ga.attrs[k], gb.attrs[k]):
                    out.append(f"attr {name}:{k}")

        def where(ds) -> list[tuple[int, int]]:
            if ds.chunks is None:
                return [(ds.id.get_offset() or 0, ds.id.get_storage_size())]
            return [(c.byte_offset, c.size) for c in (ds.id.get_chunk_info(i) for i in range(ds.id.get_num_chunks()))]

        def visit(name: str, obj) -> None:
            other = fb.get(name)
            if other is None:
                out.append(f"missing {name}")
            elif isinstance(obj, h5py.Dataset):
                if not np.array_equal(obj[()], other[()]):
                    out.append(f"values {name}")
                elif where(obj) != where(other):
                    out.append(f"storage {name}: {where(obj)} vs {where(other)}")
            if other is not None:
                attrs(name, obj, other)

        attrs("/", fa, fb)
        fa.visititems(visit)
    first = next((i for i, (x, y) in enumerate(zip(a.read_bytes(), b.read_bytes())) if x != y), None)
    return out + [f"first differing byte {first}"]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "ds"
    rc = main(["generate", "--out", str(out), "--preset", "tiny", "--quiet"])
    assert rc == 0
    return out


def test_tiny_generate_validates_and_has_the_layout(tiny_dataset, capsys):
    out = tiny_dataset
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["schema_version"] == 1 and manifest["n"] == 4
    assert set(manifest["scenes"]) == {scene_id(i) for i in range(4)}
    assert all(r["status"] == "complete" and r["events"] > 100 for r in manifest["scenes"].values())
    assert (out / "DATASET.md").read_text().count("| test |") == 1
    assert main(["validate", str(out)]) == 0
    for sid, rec in manifest["scenes"].items():
        with h5py.File(out / rec["file"], "r") as f:
            assert f.attrs["scene_id"] == sid
            assert f.attrs["split"] == rec["split"]
            assert f["gt/luma"].shape == (64, 128) and f["gt/mask"][...].any()
    assert not list((out / "scenes").glob("*.partial*"))


def test_manifest_records_each_scenes_content_digest(tiny_dataset):
    from panoscan.format import content_digest

    m = json.loads((tiny_dataset / "manifest.json").read_text())
    rec = m["scenes"][scene_id(0)]
    assert rec["content_sha256"] == content_digest(tiny_dataset / rec["file"]) != rec["sha256"]


def test_split_membership_matches_split_files(tiny_dataset):
    out = tiny_dataset
    cfg = preset_config("tiny")
    seen = []
    for split in ("train", "val", "test"):
        ids = (out / "splits" / f"{split}.txt").read_text().split()
        seen += ids
        for sid in ids:
            with h5py.File(out / "scenes" / f"{sid}.h5", "r") as f:
                assert f.attrs["split"] == split
            assert scene_split(cfg, int(sid.split("_")[1])) == split
    assert sorted(seen) == [scene_id(i) for i in range(4)]
    assert (out / "splits" / "test.txt").read_text().split() == [scene_id(0)]


def test_rerun_skips_complete_scenes(tiny_dataset, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in (tiny_dataset / "scenes").glob("*.h5")}
    assert main(["generate", "--out", str(tiny_dataset), "--preset", "tiny", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["done"] == 0 and data["skipped"] == 4
    after = {p.name: p.stat().st_mtime_ns for p in (tiny_dataset / "scenes").glob("*.h5")}
    assert before == after


def test_other_config_in_same_folder_is_refused(tiny_dataset, capsys):
    assert main(["generate", "--out", str(tiny_dataset), "--preset", "tiny", "--seed", "99"]) == 1
    assert "another config" in capsys.readouterr().err


def test_corrupt_scene_is_redone(tmp_path):
    cfg = preset_config("tiny", n=2)
    generate(cfg, tmp_path, progress=False)
    victim = tmp_path / "scenes" / f"{scene_id(1)}.h5"
    good = _events(victim)
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    report = generate(cfg, tmp_path, progress=False)
    assert report.done == [scene_id(1)] and report.skipped == [scene_id(0)]
    assert _events(victim) == good


def test_changed_scene_is_redone_not_recertified(tmp_path, capsys):
    # one byte changed in a complete file: its checksum no longer matches the manifest, so resume must redo
    # it (and say so), never adopt the changed file and write its checksum into the manifest
    out = tmp_path / "ds"
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "2", "--quiet"]) == 0
    victim = out / "scenes" / f"{scene_id(1)}.h5"
    want = json.loads((out / "manifest.json").read_text())["scenes"][scene_id(1)]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "2", "--json"]) == 0
    cap = capsys.readouterr()
    assert f"REDONE {scene_id(1)}" in cap.err and "checksum" in cap.err
    got = json.loads(cap.out)
    assert got["done"] == 1 and got["skipped"] == 1 and list(got["redone"]) == [scene_id(1)]
    rec = json.loads((out / "manifest.json").read_text())["scenes"][scene_id(1)]
    from panoscan.format import content_digest

    # the same content (the file's bytes differ only by its creation time unless SOURCE_DATE_EPOCH is set)
    assert rec["sha256"] == hashlib.sha256(victim.read_bytes()).hexdigest()
    assert rec["content_sha256"] == want["content_sha256"] == content_digest(victim)
    assert "adopted" not in rec
    assert main(["validate", str(out)]) == 0


def test_unrecorded_file_is_adopted_with_its_full_record_only_when_valid(tmp_path):
    # a file renamed into place whose record never reached the manifest (a crash in between) is kept when it
    # validates, and its record is rebuilt in full (DATASET.md's statistics need it); an invalid one is redone
    cfg = preset_config("tiny", n=3)
    generate(cfg, tmp_path, progress=False)
    path = tmp_path / "manifest.json"
    manifest = json.loads(path.read_text())
    want = {sid: manifest["scenes"].pop(sid) for sid in (scene_id(1), scene_id(2))}
    path.write_text(json.dumps(manifest))
    with h5py.File(tmp_path / "scenes" / f"{scene_id(2)}.h5", "r+") as f:
        f["events/p"][0] = 0  # a polarity the schema forbids
    report = generate(cfg, tmp_path, progress=False)
    assert report.skipped == [scene_id(0), scene_id(1)] and report.done == [scene_id(2)]
    assert "polarity" in report.redone[scene_id(2)]
    got = report.manifest["scenes"][scene_id(1)]
    assert got.pop("adopted") is True
    assert got == {k: v for k, v in want[scene_id(1)].items() if k != "timings"}
    card = (tmp_path / "DATASET.md").read_text()
    assert "Scan presets: yaw-sweep 3\n" in card  # the tiny preset's scans are all yaw sweeps


def test_determinism_across_runs_workers_and_dask(tmp_path, monkeypatch):
    # SOURCE_DATE_EPOCH fixes the one time stamp (the `created` attribute): then whole files must match
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    cfg = preset_config("tiny", n=3)
    runs = {
        "a": Executor(workers=1),
        "b": Executor(workers=1),
        "pool": Executor(workers=2),
        "dask": Executor(scheduler="local:2"),
    }
    data = {}
    for name, ex in runs.items():
        report = generate(cfg, tmp_path / name, executor=ex, progress=False)
        assert not report.failed, (name, report.failed)
        data[name] = {i: _events(tmp_path / name / "scenes" / f"{scene_id(i)}.h5") for i in range(3)}
    for name in ("b", "pool", "dask"):
        assert data[name] == data["a"], name
    digests = {name: [hashlib.sha256((tmp_path / name / "scenes" / f"{scene_id(i)}.h5").read_bytes()).hexdigest()
                      for i in range(3)] for name in runs}
    diffs = {f"{name} scene {i}": _file_differences(tmp_path / "a" / "scenes" / f"{scene_id(i)}.h5",
                                                    tmp_path / name / "scenes" / f"{scene_id(i)}.h5")
             for name in runs for i in range(3) if digests[name][i] != digests["a"][i]}
    assert not diffs, diffs
    # different seeds give different events
    other = preset_config("tiny", n=1, seed=1)
    generate(other, tmp_path / "seed1", progress=False)
    assert _events(tmp_path / "seed1" / "scenes" / f"{scene_id(0)}.h5")["t"] != data["a"][0]["t"]


def test_a_failing_scene_is_recorded_and_the_others_go_on(tmp_path, capsys):
    # a folder source with one good and one bad (3:1) panorama: scene 1 fails, scenes 0 and 2 complete
    import cv2

    src = tmp_path / "panos"
    src.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(src / "a.png"), (rng.random((64, 128)) * 255).astype(np.uint8))
    cv2.imwrite(str(src / "b.png"), (rng.random((64, 192)) * 255).astype(np.uint8))
    out = tmp_path / "ds"
    rc = main(["generate", "--out", str(out), "--preset", "tiny", "--n", "3", "--source", f"folder:{src}",
               "--source-arg", "max_width=128", "--json"])
    assert rc == 1
    report = json.loads(capsys.readouterr().out)
    assert list(report["failed"]) == [scene_id(1)]
    assert "b.png" in report["failed"][scene_id(1)]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["scenes"][scene_id(1)]["status"] == "failed"
    assert manifest["failed"] == [scene_id(1)]
    assert (out / "scenes" / f"{scene_id(2)}.h5").exists()
    assert not (out / "scenes" / f"{scene_id(1)}.h5").exists()


def test_resume_after_kill(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "panoscan", "generate", "--out", str(out), "--preset", "tiny", "--n", "8",
           "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, env=env, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "scenes").glob("*.h5"))) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    completed_before = sorted(p.name for p in (out / "scenes").glob("*.h5"))
    assert 2 <= len(completed_before) < 8, completed_before
    rc = subprocess.run(cmd, env=env).returncode
    assert rc == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(manifest["scenes"]) == [scene_id(i) for i in range(8)]
    assert all(r["status"] == "complete" for r in manifest["scenes"].values())
    assert sorted(p.name for p in (out / "scenes").iterdir()) == [f"{scene_id(i)}.h5" for i in range(8)]
    assert main(["validate", str(out)]) == 0


def test_folder_source_on_shared_panoramas(shared_data, tmp_path):
    panos = shared_data / "panoramas"
    out = tmp_path / "ds"
    rc = main(["generate", "--out", str(out), "--preset", "tiny", "--n", "2", "--source", f"folder:{panos}",
               "--source-arg", "max_width=256", "--quiet"])
    assert rc == 0
    manifest = json.loads((out / "manifest.json").read_text())
    ids = {r["panorama"] for r in manifest["scenes"].values()}
    assert len(ids) == 2


def test_marker_events_land_where_trajectory_and_calibration_predict(tmp_path):
    """A bright marker grid: every event must lie near a marker projected with the STORED pose and camera."""
    from panoscan.format import Scene

    markers = [[float(p), float(t)] for p in range(-180, 180, 20) for t in (-20, 0, 20)]
    cfg = preset_config("tiny", n=1, sensor="pinhole:128x96:60", sim_preset="ideal",
                        source_config={"kind": "markers", "height": 512, "markers": markers,
                                       "marker_sigma_deg": 0.7, "background": 0.1})
    generate(cfg, tmp_path, progress=False)
    with Scene(tmp_path / "scenes" / f"{scene_id(0)}.h5") as sc:
        ev = sc.events()
        cam = sc.camera
        assert len(ev) > 500
        sel = ev[:: max(1, len(ev) // 20000)]
        R = sc.rotations_at(sel["t"])
    m = np.array([[np.cos(np.deg2rad(t)) * np.sin(np.deg2rad(p)), np.sin(np.deg2rad(t)),
                   np.cos(np.deg2rad(t)) * np.cos(np.deg2rad(p))] for p, t in markers])
    d_cam = np.einsum("nji,mj->nmi", R, m)  # R^T m for every event and marker
    px, _ = cam.project(d_cam)
    ex = np.stack([sel["x"], sel["y"]], axis=-1).astype(float)[:, None, :]
    # markers just outside the image still light its border: count every marker in front of the camera
    in_front = (d_cam[..., 2] > 0.2) & np.all(np.abs(px - np.array([64, 48])) < 200, axis=-1)
    dist = np.where(in_front, np.linalg.norm(px - ex, axis=-1), np.inf)
    nearest = dist.min(axis=1)
    # 0.7 deg sigma at ~1.85 px/deg: the blob fires out to ~3 sigma = 4 px; a pose or intrinsics error moves it
    assert np.percentile(nearest, 95) < 6.5, np.percentile(nearest, [50, 95])
    k = dist.argmin(axis=1)
    offset = (ex[:, 0, :] - px[np.arange(len(k)), k])
    assert np.all(np.abs(np.median(offset, axis=0)) < 1.0), np.median(offset, axis=0)


def test_inspect_scene_writes_a_contact_sheet(tiny_dataset, tmp_path, capsys):
    import cv2

    out = tmp_path / "sheet.png"
    assert main(["inspect", str(tiny_dataset / "scenes" / f"{scene_id(0)}.h5"), "--out", str(out), "--json"]) == 0
    facts = json.loads(capsys.readouterr().out)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] == 1024 and img.shape[0] > 3 * 512
    with h5py.File(tiny_dataset / "scenes" / f"{scene_id(0)}.h5", "r") as f:
        assert facts["events"] == f["events/t"].shape[0]
        assert abs(facts["coverage"] - f["gt/mask"][...].mean()) < 1e-9
    # the sheet's "% of the sphere" is the solid-angle share `info` prints, not the pixel share
    assert main(["info", str(tiny_dataset / "scenes" / f"{scene_id(0)}.h5"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    gt = info["gt"] if "gt" in info else info[0]["gt"]
    assert facts["coverage_sphere"] == pytest.approx(gt["coverage_sphere"], abs=1e-12)
    assert abs(facts["coverage_sphere"] - facts["coverage"]) > 1e-3


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _default_sigint() -> None:
    # a child inherits an ignored SIGINT, and Python then leaves it ignored: by the time these tests run in
    # the whole suite this process ignores it (measured: getsignal gave SIG_IGN), so the child gets the
    # default, as under a terminal's Ctrl-C
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(out: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "panoscan", "generate", "--out", str(out), "--preset", "tiny", "--quiet", *extra]
    return subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(REPO)}, start_new_session=True,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)


def _wait_for_scenes(out: Path, k: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and len(list((out / "scenes").glob("*.h5"))) < k and proc.poll() is None:
        time.sleep(0.05)


def test_ctrl_c_keeps_completed_scenes_and_leaves_no_partial(tmp_path):
    out = tmp_path / "ds"
    proc = _start(out, "--n", "24")  # enough scenes that the signal lands mid-run (tiny scenes take ~0.1 s)
    _wait_for_scenes(out, 2, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    manifest = json.loads((out / "manifest.json").read_text())
    files = sorted(p.name for p in (out / "scenes").iterdir())
    assert all(f.endswith(".h5") for f in files), files  # no partial file left behind
    complete = sorted(s for s, r in manifest["scenes"].items() if r["status"] == "complete")
    assert [f"{s}.h5" for s in complete] == files  # every file on disk is in the manifest, and only those
    assert 2 <= len(files) < 24
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "24", "--quiet"]) == 0


def test_killed_worker_is_recorded_and_the_rerun_completes(tmp_path):
    out = tmp_path / "ds"
    proc = _start(out, "--n", "10", "--workers", "2")
    _wait_for_scenes(out, 1, proc)
    workers = []
    deadline = time.time() + 30
    while time.time() < deadline and not workers:
        # the pool's workers are the children running the spawn main (not the resource tracker)
        workers = [c for c in _children(proc.pid)
                   if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
        time.sleep(0.05)
    assert workers, "no pool worker found"
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    manifest = json.loads((out / "manifest.json").read_text())
    failed = [r for r in manifest["scenes"].values() if r["status"] == "failed"]
    assert failed and all("worker process died" in r["error"] for r in failed)
    files = sorted(p.name for p in (out / "scenes").iterdir())
    assert all(f.endswith(".h5") for f in files)
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "10", "--quiet"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert all(r["status"] == "complete" for r in manifest["scenes"].values()) and len(manifest["scenes"]) == 10


def test_dry_run_estimates_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "100", "--dry-run", "--json",
                 "--workers", "2"]) == 0
    est = json.loads(capsys.readouterr().out)
    assert est["n"] == 100 and est["parallel_tasks"] == 2
    assert est["seconds_per_scene"] > 0 and est["bytes_per_scene"] > 1000
    assert est["estimated_seconds"] == pytest.approx(est["seconds_per_scene"] * 100 / 2)
    assert 150 < est["frames_per_scene_mean"] < 400  # 1 s scans at >= 200 frames/s
    assert not out.exists() or not list(out.rglob("*.h5"))
    # the panorama is made once per scene: its cost is part of the fixed cost (the second cut reuses it)
    assert 0 < est["source_seconds_per_scene"] <= est["fixed_seconds_per_scene"]
    assert est["source_seconds_per_scene"] >= est["calibration_stages_first"]["source"]
    assert est["calibration_stages_first"]["source"] > est["calibration_stages"]["source"]  # reused
    # calibrated at the thread share of one of the 2 tasks, and the caller's thread count is restored
    from panoscan.pipeline.execution import worker_threads

    threads_before = numba.get_num_threads()
    assert est["calibration_threads"] == worker_threads(2)
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "100", "--dry-run", "--quiet",
                 "--workers", str(4 * (os.cpu_count() or 1))]) == 0
    assert numba.get_num_threads() == threads_before


def test_dry_run_estimates_only_what_is_left(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "3", "--quiet"]) == 0
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "3", "--dry-run"]) == 0
    assert "nothing to do: all 3 scenes" in capsys.readouterr().out
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "8", "--dry-run", "--json"]) == 0
    est = json.loads(capsys.readouterr().out)
    assert est["n"] == 8 and est["pending"] == 5
    assert est["estimated_seconds"] == pytest.approx(est["seconds_per_scene"] * 5)
    assert est["estimated_bytes"] == pytest.approx(est["bytes_per_scene"] * 5)
    assert len(list((out / "scenes").glob("*.h5"))) == 3  # the dry run wrote nothing there
    # a config the folder cannot take is refused as the run itself would
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "8", "--seed", "5", "--dry-run"]) == 1
    assert "another config" in capsys.readouterr().err


def test_a_complete_record_without_its_file_is_redone(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "2", "--quiet"]) == 0
    (out / "scenes" / f"{scene_id(1)}.h5").unlink()
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "2", "--dry-run", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pending"] == 1
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "2", "--json"]) == 0
    cap = capsys.readouterr()
    assert f"REDONE {scene_id(1)}" in cap.err and "file is missing" in cap.err
    assert json.loads(cap.out)["done"] == 1 and main(["validate", str(out), "-q"]) == 0


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("not a folder")
    for extra in ([], ["--dry-run"]):
        assert main(["generate", "--out", str(target), "--preset", "tiny", "--n", "1", *extra]) == 1
        err = capsys.readouterr().err
        assert "is a file, not a dataset folder" in err and "Traceback" not in err
    assert target.read_text() == "not a folder"


@pytest.mark.mitsuba
def test_dry_run_says_what_the_world_paid_in_kernel_builds(tmp_path, capsys):
    """A procedural world compiles Dr.Jit kernels; the dry run counts them and says whether it paid them."""
    pytest.importorskip("mitsuba")
    args = ["generate", "--out", str(tmp_path / "ds"), "--preset", "tiny", "--n", "3", "--dry-run", "--json",
            "--source", "procedural", "--source-arg", "height=32", "--source-arg", "lighting_height=8",
            "--source-arg", "spp=1", "--source-arg", "lighting_spp=2"]
    assert main(args) == 0
    kernels = json.loads(capsys.readouterr().out)["kernels"]
    assert kernels["compiled"] + kernels["from_disk_cache"] > 0, kernels
    assert main([a for a in args if a != "--json"] + ["--seed", "5"]) == 0  # a new world, as text
    text = capsys.readouterr().out
    assert "Dr.Jit kernel" in text and ("came from the disk cache" in text or "kernel builds" in text)


def test_kernel_note_names_what_the_estimate_holds():
    from panoscan.cli.generate import _kernel_note

    assert _kernel_note({}) == [] and _kernel_note({"compiled": 0, "from_disk_cache": 0, "compile_seconds": 0.0}) == []
    cached = _kernel_note({"compiled": 2, "from_disk_cache": 30, "compile_seconds": 0.01})
    assert len(cached) == 1 and "leaves out" in cached[0]
    mixed = _kernel_note({"compiled": 1, "from_disk_cache": 38, "compile_seconds": 1.8})  # a new band size only
    assert len(mixed) == 1 and "38 of the panorama's 39" in mixed[0] and "leaves out" in mixed[0]
    assert "1.8 s" in mixed[0] and "includes" not in mixed[0]
    built = _kernel_note({"compiled": 35, "from_disk_cache": 0, "compile_seconds": 5.25})
    assert len(built) == 1 and "includes 5.2 s" in built[0] and "35 kernels" in built[0]


def test_max_px_sets_the_frame_spacing(tmp_path, capsys):
    # the tiny sensor's pixels are ~1 deg: motions this small lift the render rate above tiny's 200 Hz floor
    # (which still holds while the sweep speeds up, so halving max_px doubles the frames a little less)
    frames = {}
    for mp in ("0.025", "0.05"):
        assert main(["generate", "--out", str(tmp_path / "ds"), "--preset", "tiny", "--n", "4", "--dry-run",
                     "--json", "--max-px", mp]) == 0
        frames[mp] = json.loads(capsys.readouterr().out)["frames_per_scene_mean"]
    assert frames["0.05"] > 300 and 1.85 < frames["0.025"] / frames["0.05"] <= 2.0 + 2 / frames["0.05"], frames
    assert main(["generate", "--out", str(tmp_path / "ds"), "--preset", "tiny", "--max-px", "0"]) == 1
    assert "max_px must be > 0, got 0.0" in capsys.readouterr().err


def test_profile_prints_stage_table(tmp_path, capsys):
    assert main(["generate", "--out", str(tmp_path / "ds"), "--preset", "tiny", "--n", "2", "--profile"]) == 0
    text = capsys.readouterr().out
    for stage in ("render", "simulate", "write", "gt", "source"):
        assert stage in text
    assert "per-stage cost" in text
    # per frame and per event: the mean seconds over the mean frames / events of the scenes
    recs = [r for r in json.loads((tmp_path / "ds" / "manifest.json").read_text())["scenes"].values()
            if r.get("status") == "complete"]
    assert len(recs) == 2
    frames = sum(r["frames"] for r in recs) / 2
    events = sum(r["events"] for r in recs) / 2
    render = sum(r["timings"]["render"] for r in recs) / 2
    write = sum(r["timings"]["write"] for r in recs) / 2
    rows = {line.split()[0]: line.split() for line in text.splitlines() if line.split()}
    assert rows["stage"][-2:] == ["ms/frame", "ns/event"]
    assert float(rows["render"][-2]) == pytest.approx(1e3 * render / frames, abs=1e-3)
    assert float(rows["write"][-1]) == pytest.approx(1e9 * write / events, abs=0.1)


def test_validate_catches_split_problems(tiny_dataset, tmp_path, capsys):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    train = (ds / "splits" / "train.txt").read_text().split()
    (ds / "splits" / "train.txt").write_text("".join(f"{s}\n" for s in train[1:]))
    assert main(["validate", str(ds), "--no-checksum"]) == 1
    assert f"{train[0]}: complete scene is in no split file" in capsys.readouterr().out
    (ds / "splits" / "train.txt").write_text("".join(f"{s}\n" for s in train))
    with h5py.File(ds / "scenes" / f"{train[0]}.h5", "r+") as f:
        f.attrs["split"] = "test"
    assert main(["validate", str(ds), "--no-checksum"]) == 1
    assert "attrs/split: 'test', manifest.json says 'train'" in capsys.readouterr().out


def test_validate_reports_an_unfinished_dataset_once(tiny_dataset, tmp_path, capsys):
    # a run stopped early: its split files list every planned scene, the manifest the finished ones. One
    # problem says so and how to finish; a split entry outside the plan is still reported on its own line
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    manifest = json.loads((ds / "manifest.json").read_text())
    gone = [scene_id(2), scene_id(3)]
    for sid in gone:
        manifest["scenes"].pop(sid)
        (ds / "scenes" / f"{sid}.h5").unlink()
    (ds / "manifest.json").write_text(json.dumps(manifest))
    assert main(["validate", str(ds)]) == 1
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.strip() and "checked" not in ln]
    assert len(lines) == 1 and "incomplete: of the 4 planned scenes, 2 are not generated yet" in lines[0]
    assert "rerun `panoscan generate" in lines[0]
    with (ds / "splits" / "train.txt").open("a") as fh:
        fh.write("scene_000099\n")
    assert main(["validate", str(ds)]) == 1
    assert "'scene_000099' is not in manifest.json" in capsys.readouterr().out
    # nothing finished at all is incomplete too, not "all valid"
    manifest["scenes"] = {}
    (ds / "manifest.json").write_text(json.dumps(manifest))
    shutil.rmtree(ds / "scenes")
    (ds / "splits" / "train.txt").write_text("".join(f"{scene_id(i)}\n" for i in (1, 2, 3)))
    assert main(["validate", str(ds)]) == 1
    assert "incomplete: of the 4 planned scenes, 4 are not generated yet" in capsys.readouterr().out
    # a finished run whose scenes failed is incomplete too (bench refuses it), with the error shown
    manifest["scenes"] = {scene_id(i): {"scene_id": scene_id(i), "index": i, "split": "train", "status": "failed",
                                        "error": "RuntimeError: boom"} for i in range(4)}
    (ds / "manifest.json").write_text(json.dumps(manifest))
    assert main(["validate", str(ds)]) == 1
    assert "4 failed (e.g. scene_000000: RuntimeError: boom)" in capsys.readouterr().out


def test_bad_names_fail_before_anything_is_written(tmp_path, capsys):
    for extra in (["--sensor", "nope"], ["--scan", "zig"], ["--renderer", "foo"], ["--sim-preset", "loud"],
                  ["--scan-arg", "speeed_dps=3"], ["--seed", "-1"]):
        out = tmp_path / extra[1].strip("-=")
        assert main(["generate", "--out", str(out), "--preset", "tiny", *extra]) == 1
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert not out.exists()


def test_config_hash_covers_the_defaults_of_the_parts(tiny_dataset, monkeypatch, capsys):
    import panoscan.pipeline.generate_scene as gen
    from renderers.remap import RemapConfig
    from simulator import SimulatorConfig

    cfg = preset_config("tiny")
    eff = gen.effective_defaults(cfg)
    assert eff["simulator"]["max_filter_substeps"] == SimulatorConfig().max_filter_substeps
    assert eff["renderer"]["lod_spread"] == RemapConfig().lod_spread and eff["source"]["height"] == 128
    before = gen.config_hash(cfg)
    monkeypatch.setattr(gen, "CONTENT_VERSION", gen.CONTENT_VERSION + 1)  # as a release with new defaults
    assert gen.config_hash(cfg) != before
    # a dataset made under the old defaults is not resumed with scenes of the new ones
    assert main(["generate", "--out", str(tiny_dataset), "--preset", "tiny"]) == 1
    assert "made with another config" in capsys.readouterr().err


def test_smaller_n_than_existing_is_refused(tiny_dataset, capsys):
    assert main(["generate", "--out", str(tiny_dataset), "--preset", "tiny", "--n", "2"]) == 1
    assert "beyond --n 2" in capsys.readouterr().err


def test_sources_that_render_in_part_get_the_band_the_scan_sees():
    import numpy as np

    from panoscan.errors import PanoScanError
    from panoscan.geometry import Camera, view_extent
    from panoscan.pipeline.generate_scene import VISIBLE_MARGIN, _check_full_rows, _visible_hint
    from panoscan.trajectories import sample_scan

    class Partial:
        def panorama(self, index, seed, visible=None):  # noqa: ARG002
            return None

    class Whole:
        def panorama(self, index, seed):  # noqa: ARG002
            return None

    cam = Camera.preset("dvxplorer")
    traj = sample_scan("yaw-sweep", np.random.default_rng(0), duration_s=2.0)
    v0, v1 = view_extent(cam, traj.q)
    hint = _visible_hint(Partial(), cam, traj)
    assert hint == {"visible": (v0 - VISIBLE_MARGIN, v1 + VISIBLE_MARGIN)} and 0.0 < v0 < v1 < 1.0
    assert _visible_hint(Whole(), cam, traj) == {}

    class Pano:
        meta = {"full_rows": [16, 48]}

    mask = np.zeros((16, 32), np.uint8)
    mask[5:11] = 1  # panorama rows 20..44 of 64: inside
    _check_full_rows(Pano(), mask, 64)
    mask[3] = 1  # row 12: outside
    with pytest.raises(PanoScanError, match="rendered only rows 16..48"):
        _check_full_rows(Pano(), mask, 64)


def test_full_panoramas_flag_sets_the_config():
    from panoscan.cli import build_parser
    from panoscan.cli.generate import _config

    args = build_parser().parse_args(["generate", "--out", "x", "--preset", "tiny", "--full-panoramas"])
    assert _config(args).full_panoramas is True
    assert _config(build_parser().parse_args(["generate", "--out", "x", "--preset", "tiny"])).full_panoramas is False


def test_a_lost_keyboard_interrupt_is_raised_again():
    from panoscan.pipeline.execution import check_interrupt, interruptible

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with interruptible():
            try:  # as in a weakref callback, where Python prints "Exception ignored" and goes on
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.5)
            except KeyboardInterrupt:
                pass
            with pytest.raises(KeyboardInterrupt):
                check_interrupt()
        check_interrupt()  # outside: nothing pending
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with interruptible():  # an ignored SIGINT stays ignored
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("content", [
    {"manifest.json": '{"name": "my notes"}'},
    {"manifest.json": "[1, 2, 3]"},
    {"DATASET.md": "# my own dataset card\n"},
    {"notes.txt": "mine"},
    {"manifest.json": '{"kind": "panoscan-capture", "scenes": {}}'},
])
def test_a_folder_that_is_not_a_dataset_of_generate_is_refused_untouched(tmp_path, capsys, content):
    out = tmp_path / "ds"
    out.mkdir()
    for name, text in content.items():
        (out / name).write_text(text)
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "1", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert ("capture dataset" in err) if "capture" in str(content) else ("not a PanoScan dataset" in err
                                                                          or "not empty" in err), err
    assert "generating" not in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == sorted(content)  # nothing written, nothing replaced
    for name, text in content.items():
        assert (out / name).read_text() == text


def _cli_config(*argv: str):
    from panoscan.cli import build_parser
    from panoscan.cli.generate import _config

    args = build_parser().parse_args(["generate", "--out", "unused", *argv])
    return _config(args), args


def test_skip_bad_is_a_generate_option(capsys):
    cfg, _ = _cli_config("--preset", "tiny", "--source", "folder:/nowhere", "--skip-bad")
    assert cfg.source_config.get("skip_bad") is True
    assert _cli_config("--preset", "tiny")[0].source_config.get("skip_bad") is None
    with pytest.raises(SystemExit):
        main(["generate", "--help"])
    assert "--skip-bad" in capsys.readouterr().out


def test_n_below_the_presets_test_count_scales_the_test_split():
    cfg, args = _cli_config("--preset", "quick", "--n", "1")
    assert (cfg.n, cfg.n_test) == (1, 1) and "scaled" in args.test_note
    cfg, _ = _cli_config("--preset", "paper", "--n", "10")
    assert (cfg.n, cfg.n_test) == (10, 1)
    big = preset_config("quick")
    assert _cli_config("--preset", "quick", "--n", "20")[0].n_test == big.n_test  # a larger --n keeps it
    with pytest.raises(Exception, match="--test must be in"):  # an explicit --test is never changed
        _cli_config("--preset", "quick", "--n", "1", "--test", "2")


def test_inspect_prints_the_sheets_coverage_and_no_empty_frame_count(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "sheet.png"
    assert main(["inspect", str(tiny_dataset / "scenes" / f"{scene_id(0)}.h5"), "--out", str(out), "--json"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert main(["inspect", str(tiny_dataset / "scenes" / f"{scene_id(0)}.h5"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"coverage {100 * facts['coverage_sphere']:.1f} % of the sphere" in text, text
    assert facts["frames_shown"] > 0 or "frames shown" not in text


def test_trajectory_plot_gives_each_angle_its_own_axis():
    from panoscan.pipeline.inspect_scene import _COLORS, _plot_bands

    t = np.linspace(0.0, 1.0, 500)
    img = _plot_bands(t, {"yaw": np.linspace(0, 180, 500), "pitch": 0.5 * np.sin(6 * t),
                          "roll": 0.1 * np.cos(4 * t)}, 400, 260)
    for name in ("pitch", "roll"):
        near = np.abs(img.astype(int) - np.array(_COLORS[name])).sum(axis=2) < 90
        rows = np.flatnonzero(near[:, 320:].any(axis=1))  # right of the series' labels: the curve only
        assert rows.size and rows.max() - rows.min() > 8, (name, rows)  # drawn over its band, not a flat line
