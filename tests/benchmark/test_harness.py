"""The harness: failures and time-outs recorded, reruns skipped, scoring rules, result schema, CLI."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from benchmark.harness import RESULT_SCHEMA_VERSION, run_benchmark
from benchmark.images import read_png
from benchmark.testing import make_tiny_dataset, register_test_methods, unregister_test_methods
from panoscan import registry
from panoscan.cli import main
from panoscan.errors import PanoScanError, UnknownNameError
from panoscan.format import Scene as SceneFile

# The test metrics keep these runs independent of the real metrics' cost and state.
FAST = ["test-mae", "test-traj"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    register_test_methods()
    yield make_tiny_dataset(tmp_path_factory.mktemp("data"), n_scenes=2, seed=3, real=(1,))
    unregister_test_methods()


def _read(path):
    return json.loads(path.read_text())


def test_failing_method_is_recorded_and_the_run_goes_on(data, tmp_path):
    r = run_benchmark("test-fail", data, out_dir=tmp_path, metrics=FAST)
    s = r.summary
    assert s["counts"] == {"total": 2, "ok": 0, "error": 2, "timeout": 0, "skipped": 0}
    assert [f["scene_id"] for f in s["failures"]] == ["tiny0000", "tiny0001"]
    rec = _read(tmp_path / "tiny" / "test-fail" / "tiny0001.json")
    assert rec["status"] == "error"
    assert rec["error"]["type"] == "ValueError"
    assert rec["error"]["message"] == "deliberate failure on tiny0001"
    assert "in reconstruct" in rec["error"]["traceback"] and "ValueError" in rec["error"]["traceback"]
    assert rec["metrics"] == {}
    assert s["aggregate"]["test-mae"]["n"] == 0 and s["aggregate"]["test-mae"]["mean"] is None
    assert not r.ok


def test_timeout_kills_the_method_and_is_recorded(data, tmp_path):
    t0 = time.perf_counter()
    r = run_benchmark("test-slow", data, out_dir=tmp_path, metrics=FAST, timeout_s=1.0, workers=2,
                      method_args={"seconds": 60})
    wall = time.perf_counter() - t0
    assert wall < 30  # killed, not waited for (a method sleeping 60 s)
    s = r.summary
    assert s["counts"]["timeout"] == 2 and s["counts"]["ok"] == 0
    rec = _read(tmp_path / "tiny" / "test-slow" / "tiny0000.json")
    assert rec["status"] == "timeout" and rec["error"]["type"] == "Timeout"
    assert "1 s" in rec["error"]["message"]
    assert rec["method"]["config"] == {"seconds": 60.0}
    assert s["run"]["timeout_s"] == 1.0 and s["run"]["workers"] == 2


def test_contract_breaches_are_recorded(data, tmp_path):
    peek = run_benchmark("test-peek", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"])
    f = peek.failures[0]
    assert f["type"] == "benchmark.api.GTPoseAccessError" and "uses_gt_poses" in f["message"]
    bad = run_benchmark("test-badshape", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"])
    f = bad.failures[0]
    assert f["type"] == "benchmark.api.ReconstructionError" and "(32, 128)" in f["message"]


def test_rerun_skips_scored_scenes_with_the_same_key(data, tmp_path):
    r1 = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST)
    assert r1.summary["counts"]["skipped"] == 0 and r1.ok
    scene_json = tmp_path / "tiny" / "gray" / "tiny0000.json"
    before = scene_json.read_text()
    r2 = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST)
    assert r2.summary["counts"]["skipped"] == 2 and r2.summary["counts"]["ok"] == 2
    assert scene_json.read_text() == before  # not rewritten
    assert r2.summary["aggregate"]["test-mae"] == r1.summary["aggregate"]["test-mae"]
    # another config, alignment or metric set is another key: scored again
    r3 = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST, method_args={"value": "0.3"})
    assert r3.summary["counts"]["skipped"] == 0
    assert r3.summary["run_key"] != r1.summary["run_key"]
    r4 = run_benchmark("gray", data, out_dir=tmp_path, metrics=["test-mae"], method_args={"value": "0.3"})
    assert r4.summary["counts"]["skipped"] == 0
    # failed scenes are run again
    run_benchmark("test-fail", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"])
    again = run_benchmark("test-fail", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"])
    assert again.summary["counts"]["skipped"] == 0 and again.summary["counts"]["error"] == 1


def test_scoring_uses_gt_mask_and_method_mask_and_stage_timings(data, tmp_path):
    r = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=FAST + ["test-valid"])
    mdir = tmp_path / "tiny" / "test-staged"
    for sid in ("tiny0000", "tiny0001"):
        rec = _read(mdir / f"{sid}.json")
        assert rec["status"] == "ok", rec["error"]
        with SceneFile(data / "scenes" / f"{sid}.h5") as f:
            gt, gm = f.gt_luma, f.gt_mask.astype(bool)
        method_mask = np.zeros(gt.shape, bool)
        method_mask[:, ::2] = True
        m = gm & method_mask
        assert m.sum() > 50
        assert rec["metrics"]["test-mae"] == pytest.approx(float(np.abs(0.25 - gt[m]).mean()), rel=1e-6)
        # reference-free metrics run on every scene when named, with the method's mask
        assert rec["metrics"]["test-valid"] == pytest.approx(0.5)
        assert "test-traj" not in rec["metrics"]  # no trajectory returned: not applicable
        st = rec["timings"]["stages"]
        assert st["read"] >= 0.05 and st["think"] >= 0.05 and st["reported"] == 0.125
        assert rec["timings"]["end_to_end_s"] >= 0.1 and rec["timings"]["event_io_s"] > 0
        assert rec["extra"]["events"] > 1000
        luma = read_png(mdir / rec["reconstruction"]["luma"])
        mask = read_png(mdir / rec["reconstruction"]["mask"])
        assert luma.shape == gt.shape and int(luma[0, 0]) == 64  # round(0.25 * 255)
        assert (mask > 0).mean() == 0.5 and rec["reconstruction"]["mask_fraction"] == 0.5
    assert set(r.summary["timing"]["stages"]) == {"read", "think", "reported"}


def test_metric_applicability_by_kind(data, tmp_path):
    """Reference-free metrics only on real scenes unless named; trajectory metrics when one is returned."""
    names = registry.names("metrics")
    r = run_benchmark("test-echo", data, out_dir=tmp_path, metrics=None)
    s = r.summary
    assert set(s["metric_specs"]) | set(s["metrics_unavailable"]) == set(names)
    assert s["metric_specs"]["test-mae"] == {"kind": "full_reference", "higher_is_better": False,
                                             "range": [0.0, 1.0], "unit": "", "requires": []}
    kinds = {n: sp["kind"] for n, sp in s["metric_specs"].items()}
    synthetic = _read(tmp_path / "tiny" / "test-echo" / "tiny0000.json")["metrics"]
    real = _read(tmp_path / "tiny" / "test-echo" / "tiny0001.json")["metrics"]
    assert not any(kinds[n] == "reference_free" for n in synthetic)
    assert real["test-valid"] == 1.0
    assert {n for n in real if kinds[n] == "reference_free"} == {n for n in kinds if kinds[n] == "reference_free"}
    assert synthetic["test-traj"] == pytest.approx(0.0, abs=1e-6)  # the echoed GT trajectory
    assert synthetic["test-mae"] is not None


def test_result_schema(data, tmp_path):
    r = run_benchmark("accumulate", data, out_dir=tmp_path, metrics=FAST, alignment="affine")
    assert r.ok, r.failures
    rec = _read(tmp_path / "tiny" / "accumulate" / "tiny0000.json")
    for key in ("schema_version", "kind", "dataset", "split", "scene_id", "method", "label", "run_key",
                "alignment", "metric_specs", "status", "error", "metrics", "metric_errors", "timings",
                "peak_memory_mb", "memory", "reconstruction", "scene", "provenance", "alignment_fit"):
        assert key in rec, key
    assert rec["schema_version"] == RESULT_SCHEMA_VERSION and rec["kind"] == "panoscan.result"
    assert rec["method"]["uses_gt_poses"] is True and rec["method"]["config"]["percentile"] == 99.0
    assert rec["alignment"] == "affine" and rec["alignment_fit"]["mode"] == "affine"
    assert rec["peak_memory_mb"] > 20
    assert {"git_hash", "versions", "machine", "created"} <= set(rec["provenance"])
    assert rec["scene"]["pano_shape"] == [64, 128] and rec["scene"]["has_gt_poses"]
    assert set(rec["timings"]["stages"]) >= {"map_events", "normalise"}
    s = _read(r.summary_path)
    for key in ("schema_version", "kind", "dataset", "method", "metric_specs", "scenes", "counts", "aggregate",
                "timing", "failures", "per_scene", "plugins", "provenance", "run"):
        assert key in s, key
    assert s["kind"] == "panoscan.summary"
    assert s["plugins"]["method"]["target"] == "baselines.accumulate:Accumulate"
    vals = [s["per_scene"][i]["metrics"]["test-mae"] for i in s["scenes"]]
    assert s["aggregate"]["test-mae"]["mean"] == pytest.approx(np.mean(vals))
    scenes = tmp_path / "tiny" / "_scenes" / "tiny0000"
    assert read_png(scenes / "gt.png").shape == (64, 128) and read_png(scenes / "events.png").max() == 255


def test_peak_memory_is_the_methods_own(data, tmp_path):
    small = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"])
    big = run_benchmark("test-memory", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"],
                        method_args={"mib": 300})
    p_small = small.records["tiny0000"]["peak_memory_mb"]
    p_big = big.records["tiny0000"]["peak_memory_mb"]
    assert p_big - p_small > 250, (p_small, p_big)


def test_bad_arguments_raise(data, tmp_path):
    with pytest.raises(UnknownNameError, match="did you mean 'gray'"):
        run_benchmark("grey", data, out_dir=tmp_path)
    with pytest.raises(UnknownNameError, match="tiny0000"):
        run_benchmark("gray", data, out_dir=tmp_path, scene_ids=["nope"])
    with pytest.raises(PanoScanError, match="no split 'val2'"):
        run_benchmark("gray", data, split="val2", out_dir=tmp_path)
    with pytest.raises(UnknownNameError, match="alignment"):
        run_benchmark("gray", data, out_dir=tmp_path, alignment="gamma")
    with pytest.raises(UnknownNameError, match="metric"):
        run_benchmark("gray", data, out_dir=tmp_path, metrics=["nope"])
    with pytest.raises(PanoScanError, match="not a PanoScan dataset"):
        run_benchmark("gray", tmp_path, out_dir=tmp_path)
    with pytest.raises(PanoScanError, match="GrayConfig"):
        run_benchmark("gray", data, out_dir=tmp_path, method_args={"valeu": 1})
    assert not (tmp_path / "tiny").exists()  # nothing written for a bad call


def test_cli_bench(data, tmp_path, capsys):
    out = tmp_path / "res"
    code = main(["bench", "--method", "test-fail", "--data", str(data), "--out", str(out),
                 "--metrics", *FAST])
    text = capsys.readouterr().out
    assert code == 0
    assert "FAILED SCENES (2)" in text and "tiny0000: error: ValueError: deliberate failure" in text
    assert main(["bench", "--method", "test-fail", "--data", str(data), "--out", str(out), "--strict",
                 "-q", "--metrics", *FAST]) == 3
    capsys.readouterr()
    code = main(["bench", "--method", "gray", "--data", str(data), "--out", str(out), "--json",
                 "--metrics", *FAST, "--method-arg", "value=0.4", "--scenes", "tiny0001"])
    js = json.loads(capsys.readouterr().out)
    assert code == 0 and js["counts"]["ok"] == 1 and js["method"]["config"] == {"value": 0.4}
    assert main(["bench", "--method", "nope", "--data", str(data)]) == 1
