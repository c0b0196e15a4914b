"""generate's disk check before a run, its progress bar's disk figures, and --dry-run's CPU-time estimate."""

from __future__ import annotations

import json
import shutil
from collections import namedtuple

import numpy as np
import pytest

from panoscan.cli import main
from panoscan.errors import PanoScanError
from panoscan.pipeline import generate as gen
from panoscan.pipeline import generate_estimate as est
from panoscan.pipeline.generate import preset_config

_Usage = namedtuple("_Usage", "total used free")


def _tiny_free(monkeypatch, free: int) -> None:
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: _Usage(real(p).total, real(p).used, free))


def test_a_run_that_does_not_fit_is_refused_before_any_scene_and_force_overrides(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ds"
    _tiny_free(monkeypatch, 1000)  # 1 kB free: a tiny scene is ~200 kB
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "1"]) == 1
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "1.00 kB free" in err and "--force" in err and "need about" in err and "kB a scene" in err, err
    assert "generating" not in cap.out
    assert not out.exists()  # nothing written: no folder, no scene, no manifest
    with pytest.raises(PanoScanError, match="--force"):  # the library refuses too
        gen.generate(preset_config("tiny", n=1), out, progress=False)
    assert not out.exists()
    assert main(["generate", "--out", str(out), "--preset", "tiny", "--n", "1", "--quiet", "--force"]) == 0
    assert len(list((out / "scenes").glob("*.h5"))) == 1


def test_force_is_in_the_help(capsys):
    with pytest.raises(SystemExit):
        main(["generate", "--help"])
    assert "--force" in capsys.readouterr().out


def test_the_disk_estimate_of_a_resumed_run_is_the_mean_of_its_complete_scenes(tmp_path, monkeypatch):
    cfg = preset_config("tiny", n=4)
    records = {"a": {"status": "complete", "bytes": 1000}, "b": {"status": "complete", "bytes": 3000},
               "c": {"status": "failed"}}
    d = est.disk_estimate(cfg, [2, 3], records)
    assert (d.scenes, d.per_scene, d.total) == (2, 2000.0, 4000.0) and "2 complete scenes" in d.how
    fresh = est.disk_estimate(cfg, [0, 1, 2, 3])
    assert fresh.scenes == 4 and 1e5 < fresh.per_scene < 1e6  # a tiny scene is ~200 kB
    _tiny_free(monkeypatch, 7000)
    with pytest.raises(PanoScanError, match=r"8.00 kB .*7.00 kB free"):
        est.check_disk(est.DiskEstimate(4, 2000.0, "x"), tmp_path / "not" / "yet")  # its nearest existing parent
    est.check_disk(est.DiskEstimate(4, 1750.0, "x"), tmp_path)
    est.check_disk(est.DiskEstimate(4, 1e30, "x"), tmp_path, force=True)


def test_the_progress_bar_shows_the_bytes_written_and_the_projected_total():
    bar = gen._DiskProgress(4, est.DiskEstimate(4, 1e6, "x"))
    assert bar.text() == "0 B of ~4.00 MB"  # before the first scene: the estimate
    bar.add({"status": "complete", "bytes": 2e6})
    assert bar.text() == "2.00 MB of ~8.00 MB"  # then the mean of what was written
    bar.add({"status": "failed"})
    assert bar.text() == "2.00 MB of ~6.00 MB"


def _cut(frames: int, cpu_scale: float = 1.0, wall_scale: float = 1.0, source: float = 0.0) -> dict:
    """A calibration cut's record: 2 CPU-ms a frame plus 0.5 CPU-s fixed, 100 events and 300 bytes a frame."""
    cpu = {"setup": 0.1, "scan": 0.2, "source": source, "render": 0.001 * frames, "simulate": 0.001 * frames,
           "write": 0.0, "gt": 0.2, "checksum": 0.1}
    cpu = {k: v * cpu_scale for k, v in cpu.items()}
    return {"frames": frames, "events": 100 * frames, "bytes": 5000 + 300 * frames, "cpu_timings": cpu,
            "timings": {k: v * wall_scale for k, v in cpu.items()}}


def _calibration(cpu_scale: float = 1.0, wall_scale: float = 1.0, load=(0.5, 0.5)) -> est.Calibration:
    cuts = [_cut(n, cpu_scale, wall_scale, source=1.0 if n == 30 else 0.0) for n in (30, 120, 240)]
    return est.Calibration(*cuts, full_frames=1000, wall_seconds=10.0 * wall_scale, cpu_seconds=10.0 * cpu_scale,
                           load=load, cores=2, threads=1)


def test_the_estimate_is_a_function_of_cpu_time_not_wall_time():
    frames = np.array([800.0, 1000.0, 1200.0])
    base = est.dry_run_estimate(_calibration(), frames, pending=10, parallel_tasks=2)
    slow_wall = est.dry_run_estimate(_calibration(wall_scale=20.0), frames, pending=10, parallel_tasks=2)
    for key in ("seconds_per_scene", "seconds_per_scene_range", "estimated_seconds", "estimated_bytes",
                "bytes_per_scene_range", "events_per_scene"):
        assert slow_wall[key] == base[key], key  # a busy machine's 20 x wall time changes nothing
    assert base["seconds_per_frame"] == pytest.approx(0.002)
    assert base["fixed_seconds_per_scene"] == pytest.approx(0.2 + 1.0 + 0.2 + 0.1)  # scan, panorama, gt, checksum
    assert base["seconds_per_scene"] == pytest.approx(1.5 + 0.002 * 1000)
    assert base["estimated_seconds"] == pytest.approx(base["seconds_per_scene"] * 10 / 2)
    # events and bytes scale with the planned frames: 100 events and 300 bytes a frame, 5000 fixed
    assert base["events_per_scene"] == pytest.approx(100 * 1000)
    assert base["bytes_per_scene"] == pytest.approx(5000 + 300 * 1000)
    lo, hi = base["bytes_per_scene_range"]
    assert lo == pytest.approx(5000 + 300 * np.percentile(frames, 10))
    assert hi == pytest.approx(5000 + 300 * np.percentile(frames, 90))
    assert base["seconds_per_scene_range"][0] < base["seconds_per_scene"] < base["seconds_per_scene_range"][1]
    twice = est.dry_run_estimate(_calibration(cpu_scale=2.0), frames, pending=10, parallel_tasks=2)
    assert twice["estimated_seconds"] == pytest.approx(2 * base["estimated_seconds"])
    assert base["busy"] is None and slow_wall["busy"] is not None  # 200 s wall for 10 CPU-s: said, not used


def test_busy_note_names_the_load_and_the_wall_time():
    assert est.busy_note(_calibration()) is None
    assert "load average 3.0 on 2 cores" in est.busy_note(_calibration(load=(1.0, 3.0)))
    assert "30.0 s wall for 10.0 CPU-s" in est.busy_note(_calibration(wall_scale=3.0))


def test_dry_run_warns_when_the_machine_is_busy(tmp_path, monkeypatch, capsys):
    """A fake make_scene (no rendering) and a high load average: the text and --json say the machine was busy."""
    import os

    def fake_make_scene(cfg, index, out_dir, *, max_frames=None):
        return _cut(int(max_frames), source=1.0 if max_frames < 50 else 0.0)

    monkeypatch.setattr(gen, "make_scene", fake_make_scene)
    monkeypatch.setattr(os, "getloadavg", lambda: (64.0, 64.0, 64.0))
    args = ["generate", "--out", str(tmp_path / "ds"), "--preset", "tiny", "--n", "3", "--dry-run"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "WARNING: the machine was busy while calibrating (load average 64.0" in text, text
    assert "CPU-s" in text and "CPU time (not wall time)" in text
    assert " (" in text.splitlines()[2] and "-" in text.splitlines()[2]  # the totals' ranges
    assert main([*args, "--json"]) == 0
    cap = capsys.readouterr()
    data = json.loads(cap.out)
    assert "load average 64.0" in data["busy"] and "WARNING" in cap.err
    assert data["estimated_bytes_range"][0] <= data["estimated_bytes"] <= data["estimated_bytes_range"][1]
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert main([*args, "--json"]) == 0
    assert "load average" not in (json.loads(capsys.readouterr().out)["busy"] or "")
    assert not (tmp_path / "ds").exists()
