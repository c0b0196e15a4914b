"""The harness: failures and time-outs recorded, reruns skipped, scoring rules, result schema, CLI."""

from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest

from benchmark.harness import RESULT_SCHEMA_VERSION, run_benchmark
from benchmark.images import read_png
from benchmark.testing import FLAKY_ENV, make_tiny_dataset, register_test_methods, unregister_test_methods
from panoscan import registry
from panoscan.cli import main
from panoscan.errors import PanoScanError, UnknownNameError
from panoscan.format import Scene as SceneFile

# The test metrics keep these runs independent of the real metrics' cost and state.
FAST = ["test-mae", "test-traj"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    register_test_methods()
    # tiny0000, tiny0001 (real) in test; tiny0002 in val; train is empty
    yield make_tiny_dataset(tmp_path_factory.mktemp("data"), n_scenes=3, seed=3, real=(1,), val=(2,))
    unregister_test_methods()


def _read(path):
    return json.loads(path.read_text())


def test_failing_method_is_recorded_and_the_run_goes_on(data, tmp_path):
    r = run_benchmark("test-fail", data, out_dir=tmp_path, metrics=FAST)
    s = r.summary
    assert s["counts"] == {"total": 2, "ok": 0, "error": 2, "timeout": 0, "skipped": 0, "rescored": 0}
    assert [f["scene_id"] for f in s["failures"]] == ["tiny0000", "tiny0001"]
    rec = _read(tmp_path / "tiny" / "test" / "test-fail" / "tiny0001.json")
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
    rec = _read(tmp_path / "tiny" / "test" / "test-slow" / "tiny0000.json")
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
    scene_json = tmp_path / "tiny" / "test" / "gray" / "tiny0000.json"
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
    mdir = tmp_path / "tiny" / "test" / "test-staged"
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
                                             "range": [0.0, 1.0], "unit": "", "requires": [], "version": "1"}
    kinds = {n: sp["kind"] for n, sp in s["metric_specs"].items()}
    synthetic = _read(tmp_path / "tiny" / "test" / "test-echo" / "tiny0000.json")["metrics"]
    real = _read(tmp_path / "tiny" / "test" / "test-echo" / "tiny0001.json")["metrics"]
    assert not any(kinds[n] == "reference_free" for n in synthetic)
    assert real["test-valid"] == 1.0
    assert {n for n in real if kinds[n] == "reference_free"} == {n for n in kinds if kinds[n] == "reference_free"}
    assert synthetic["test-traj"] == pytest.approx(0.0, abs=1e-6)  # the echoed GT trajectory
    assert synthetic["test-mae"] is not None


def test_result_schema(data, tmp_path):
    r = run_benchmark("accumulate", data, out_dir=tmp_path, metrics=FAST, alignment="affine")
    assert r.ok, r.failures
    assert r.method_dir == tmp_path / "tiny" / "test" / "accumulate@affine"  # default label: +@alignment
    rec = _read(r.method_dir / "tiny0000.json")
    for key in ("schema_version", "kind", "dataset", "split", "scene_id", "method", "label", "run_key", "method_key",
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
    with pytest.raises(UnknownNameError, match=r"scene 'nope' is not in split 'test' .*its scenes: tiny0000, tiny0001"):
        run_benchmark("gray", data, out_dir=tmp_path, scene_ids=["nope"])
    with pytest.raises(UnknownNameError, match="it is in split 'val'"):
        run_benchmark("gray", data, out_dir=tmp_path, scene_ids=["tiny0002"])
    with pytest.raises(PanoScanError, match=r"split 'train' of .* is empty"):
        run_benchmark("gray", data, split="train", out_dir=tmp_path)
    (tmp_path / "data.json").write_text("{}")
    with pytest.raises(PanoScanError, match="is not a folder"):
        run_benchmark("gray", tmp_path / "data.json", out_dir=tmp_path)
    with pytest.raises(PanoScanError, match="plain name"):
        run_benchmark("gray", data, split="../test", out_dir=tmp_path)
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
    cap = capsys.readouterr()
    assert code == 0  # a completed run with recorded failures
    assert "FAILED SCENES (2)" in cap.err and "tiny0000: error: ValueError: deliberate failure" in cap.err
    assert "0/2 scenes ok" in cap.out and "FAILED" not in cap.out
    assert main(["bench", "--method", "test-fail", "--data", str(data), "--out", str(out), "--strict",
                 "-q", "--metrics", *FAST]) == 3
    cap = capsys.readouterr()
    assert cap.out == "" and "FAILED SCENES (2)" in cap.err  # failures are shown even with --quiet
    assert main(["bench", "--method", "gray", "--data", str(data), "--out", str(out), "--rescore", "--force"]) == 1
    capsys.readouterr()
    code = main(["bench", "--method", "gray", "--data", str(data), "--out", str(out), "--json",
                 "--metrics", *FAST, "--method-arg", "value=0.4", "--scenes", "tiny0001"])
    js = json.loads(capsys.readouterr().out)
    assert code == 0 and js["counts"]["ok"] == 1 and js["method"]["config"] == {"value": 0.4}
    assert main(["bench", "--method", "nope", "--data", str(data)]) == 1


def test_splits_have_their_own_folders_and_the_summary_covers_the_split(data, tmp_path):
    r_val = run_benchmark("gray", data, split="val", out_dir=tmp_path, metrics=FAST)
    assert r_val.method_dir == tmp_path / "tiny" / "val" / "gray"
    assert r_val.summary["scenes"] == ["tiny0002"] and r_val.summary["split"] == "val"
    r1 = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"])
    assert r1.method_dir == tmp_path / "tiny" / "test" / "gray"
    assert r1.summary["scenes"] == ["tiny0000"] and r1.summary["not_run"] == ["tiny0001"]
    r2 = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0001"])
    s = r2.summary
    assert s["scenes"] == ["tiny0000", "tiny0001"]  # a --scenes run adds to the summary, not shrinks it
    assert s["counts"]["total"] == 2 and s["counts"]["ok"] == 2 and s["counts"]["skipped"] == 1
    assert s["requested"] == ["tiny0001"] and s["not_run"] == [] and s["split_scenes"] == 2
    assert set(s["per_scene"]) == {"tiny0000", "tiny0001"} and s["aggregate"]["test-mae"]["n"] == 2
    val_summary = _read(tmp_path / "tiny" / "val" / "gray" / "summary.json")
    assert val_summary["scenes"] == ["tiny0002"]  # the val run is untouched by the test runs
    # another configuration under the same label: the other scene's result is stale, not mixed in
    r3 = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST, scene_ids=["tiny0000"],
                       method_args={"value": 0.3})
    assert r3.summary["scenes"] == ["tiny0000"] and r3.summary["stale"] == ["tiny0001"]
    # another alignment gets its own folder by default
    r4 = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST, alignment="affine", scene_ids=["tiny0000"])
    assert r4.method_dir.name == "gray@affine" and r4.summary["label"] == "gray@affine"


def test_strict_fails_on_a_failed_metric_not_on_an_undefined_one(data, tmp_path, monkeypatch, capsys):
    out = tmp_path / "res"
    monkeypatch.setenv(FLAKY_ENV, "1")  # the flaky metric fails on every scene ("weights not installed")
    args = ["bench", "--method", "gray", "--data", str(data), "--out", str(out), "-q"]
    assert main([*args, "--metrics", "test-mae", "test-flaky"]) == 0  # without --strict: a completed run
    assert main([*args, "--metrics", "test-mae", "test-flaky", "--strict"]) == 3
    assert "FAILED METRICS" in capsys.readouterr().err
    monkeypatch.delenv(FLAKY_ENV)
    assert main([*args, "--metrics", "test-mae", "test-undefined", "--strict", "--label", "u"]) == 0


def test_a_new_metric_version_scores_stored_results_again(data, tmp_path):
    from panoscan import registry

    r1 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=["test-mae"], method_args={"seconds": 0.01})
    assert r1.summary["metric_specs"]["test-mae"]["version"] == "1"
    registry.register("metrics", "test-mae", "benchmark.testing:TEST_MAE_V2", replace=True)
    try:
        r2 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=["test-mae"],
                           method_args={"seconds": 0.01})
        r3 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=["test-mae"],
                           method_args={"seconds": 0.01})
    finally:
        registry.register("metrics", "test-mae", "benchmark.testing:TEST_MAE", replace=True)
    assert r2.summary["counts"]["rescored"] == 2 and r2.summary["counts"]["skipped"] == 0
    assert r2.summary["metric_specs"]["test-mae"]["version"] == "2"
    for sid in ("tiny0000", "tiny0001"):  # scored again from the stored reconstruction: the method did not run
        assert r2.records[sid]["timings"]["end_to_end_s"] == r1.records[sid]["timings"]["end_to_end_s"]
    assert r3.summary["counts"]["skipped"] == 2 and r3.summary["counts"]["rescored"] == 0


def test_failed_metric_is_scored_again_without_rerunning_the_method(data, tmp_path, monkeypatch, capsys):
    metrics = ["test-mae", "test-flaky"]
    mdir = tmp_path / "tiny" / "test" / "test-staged"
    monkeypatch.setenv(FLAKY_ENV, "1")
    r1 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=metrics, method_args={"seconds": 0.01})
    assert r1.ok  # a metric failure is not a scene failure
    rec1 = _read(mdir / "tiny0000.json")
    assert rec1["metrics"]["test-flaky"] is None and "weights install" in rec1["metric_errors"]["test-flaky"]
    mf = r1.summary["metric_failures"]["test-flaky"]
    assert mf["n"] == 2 and mf["scene_id"] == "tiny0000" and "panoscan weights install test-flaky" in mf["message"]
    npz = mdir / rec1["reconstruction"]["npz"]
    with np.load(npz) as z:  # the full-precision reconstruction is kept
        assert z["luma"].dtype == np.float32 and float(z["luma"][0, 0]) == 0.25 and z["mask"].mean() == 0.5

    monkeypatch.delenv(FLAKY_ENV)  # "the weights are installed now"
    r2 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=metrics, method_args={"seconds": 0.01})
    assert r2.summary["counts"]["rescored"] == 2 and r2.summary["counts"]["skipped"] == 0
    assert r2.summary["metric_failures"] == {}
    rec2 = _read(mdir / "tiny0000.json")
    assert rec2["metrics"]["test-flaky"] == pytest.approx(0.25) and rec2["metric_errors"] == {}
    assert rec2["rescored"] is True
    # the method did not run again: its timings and extras are the first run's
    assert rec2["timings"]["end_to_end_s"] == rec1["timings"]["end_to_end_s"]
    assert rec2["timings"]["stages"] == rec1["timings"]["stages"] and rec2["extra"] == rec1["extra"]

    r3 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=metrics, method_args={"seconds": 0.01})
    assert r3.summary["counts"]["skipped"] == 2 and r3.summary["counts"]["rescored"] == 0
    # another metric set: scored again from the stored reconstruction, not run
    r4 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=["test-mae"], method_args={"seconds": 0.01})
    assert r4.summary["counts"]["rescored"] == 2
    assert _read(mdir / "tiny0001.json")["timings"]["end_to_end_s"] == r1.records["tiny0001"]["timings"]["end_to_end_s"]
    r5 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=["test-mae"], method_args={"seconds": 0.01},
                       rescore=True, scene_ids=["tiny0000"])
    assert r5.records["tiny0000"]["rescored"] and not r5.records["tiny0000"].get("skipped")
    assert r5.summary["counts"] == {"total": 2, "ok": 2, "error": 0, "timeout": 0, "skipped": 1, "rescored": 1}
    r6 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=["test-mae"], method_args={"seconds": 0.01},
                       force=True)
    assert r6.summary["counts"]["rescored"] == 0 and r6.summary["counts"]["skipped"] == 0
    assert r6.records["tiny0000"]["timings"]["end_to_end_s"] != rec1["timings"]["end_to_end_s"]  # run again
    # a damaged stored reconstruction: the method runs again
    npz.write_bytes(b"not an npz")
    r7 = run_benchmark("test-staged", data, out_dir=tmp_path, metrics=metrics, method_args={"seconds": 0.01})
    assert r7.ok and r7.summary["counts"]["rescored"] == 1  # tiny0001 rescored, tiny0000 run
    assert not r7.records["tiny0000"].get("rescored")

    # the CLI prints each failing metric's first error on stderr, also with --quiet
    shutil.rmtree(mdir)
    monkeypatch.setenv(FLAKY_ENV, "1")
    code = main(["bench", "--method", "test-staged", "--data", str(data), "--out", str(tmp_path), "-q",
                 "--metrics", *metrics, "--method-arg", "seconds=0.01", "--scenes", "tiny0000"])
    cap = capsys.readouterr()
    assert code == 0 and cap.out == ""
    assert "FAILED METRICS (1" in cap.err
    assert "test-flaky: failed on 1 scene(s), first on tiny0000: MissingDependencyError: test-flaky weights " \
           "missing: run panoscan weights install test-flaky" in cap.err


# ------------------------------------------------------------------ dataset identity, incomplete datasets
def test_results_of_another_dataset_of_the_same_name_are_not_reused(data, tmp_path):
    """Two datasets named "tiny" in two folders: each gets its own results folder, neither replaces the other."""
    other = make_tiny_dataset(tmp_path / "other" / "tiny", n_scenes=3, seed=8, real=(1,), val=(2,))
    out = tmp_path / "res"
    first = run_benchmark("gray", data, out_dir=out, metrics=FAST)
    kept = {p.name: p.read_bytes() for p in first.method_dir.glob("*.json")}
    again = run_benchmark("gray", other, out_dir=out, metrics=FAST)
    fresh = run_benchmark("gray", other, out_dir=tmp_path / "fresh", metrics=FAST)
    s = again.summary
    assert again.method_dir != first.method_dir and s["dataset"].startswith("tiny@") and first.summary["dataset"] == "tiny"
    assert {p.name: p.read_bytes() for p in first.method_dir.glob("*.json")} == kept  # the first's results stand
    assert s["counts"]["skipped"] == 0 and s["counts"]["ok"] == 2 and s["replaced"] == []
    assert s["aggregate"]["test-mae"]["mean"] == pytest.approx(fresh.summary["aggregate"]["test-mae"]["mean"])
    assert s["aggregate"]["test-mae"]["mean"] != pytest.approx(first.summary["aggregate"]["test-mae"]["mean"])
    manifest = _read(other / "manifest.json")
    rec = _read(again.method_dir / "tiny0000.json")
    assert rec["scene_sha256"] == manifest["scenes"]["tiny0000"]["sha256"]
    assert rec["dataset_identity"]["data_dir"] == str(other.resolve())
    gt_png = out / s["dataset"] / "_scenes" / "tiny0000" / "gt.png"
    assert np.array_equal(read_png(gt_png), read_png(tmp_path / "fresh" / "tiny" / "_scenes" / "tiny0000" / "gt.png"))
    # each dataset goes back to its own folder: the first is skipped, not rerun
    back = run_benchmark("gray", data, out_dir=out, metrics=FAST)
    assert back.method_dir == first.method_dir and back.summary["counts"]["skipped"] == 2
    assert run_benchmark("gray", other, out_dir=out, metrics=FAST).summary["counts"]["skipped"] == 2


def test_a_corrupt_scene_file_is_a_dataset_error_not_a_method_failure(data, tmp_path, capsys):
    root = tmp_path / "cut" / "tiny"
    shutil.copytree(data, root)
    path = root / "scenes" / "tiny0001.h5"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    out = tmp_path / "res"
    r = run_benchmark("gray", root, out_dir=out, metrics=FAST)
    s = r.summary
    assert s["failures"] == [] and s["counts"]["error"] == 0 and s["counts"]["total"] == 1
    assert list(s["dataset_corrupt"]) == ["tiny0001"] and "differs from manifest.json" in s["dataset_corrupt"]["tiny0001"]
    assert not (r.method_dir / "tiny0001.json").exists()
    assert main(["bench", "--method", "gray", "--data", str(root), "--out", str(out), "--metrics", *FAST]) == 0
    assert "DATASET ERROR tiny0001" in capsys.readouterr().out


def test_scene_checksums_without_manifest_checksums_are_computed_and_cached(tmp_path):
    from benchmark.harness import open_dataset, scene_checksums
    from panoscan.format import file_sha256

    root = make_tiny_dataset(tmp_path / "d", n_scenes=1, seed=4)
    m = _read(root / "manifest.json")
    for rec in m["scenes"].values():
        del rec["sha256"]
    (root / "manifest.json").write_text(json.dumps(m))
    ds = open_dataset(root)
    cache = tmp_path / "cache" / "checksums.json"
    sums = scene_checksums(ds, ["tiny0000"], cache)
    assert sums == {"tiny0000": file_sha256(root / "scenes" / "tiny0000.h5")}
    assert cache.is_file() and scene_checksums(ds, ["tiny0000"], cache) == sums


def _incomplete_copy(data, tmp_path, drop=("tiny0001",)):
    """A copy of the dataset as an interrupted generate leaves it: split lists planned scenes, no files."""
    root = tmp_path / "intr" / "tiny"
    shutil.copytree(data, root)
    m = _read(root / "manifest.json")
    m["runs"] = [{"command": "panoscan generate --preset tiny --out intr/tiny"}]
    for sid in drop:
        (root / "scenes" / f"{sid}.h5").unlink()
        del m["scenes"][sid]
    (root / "manifest.json").write_text(json.dumps(m))
    return root


def test_incomplete_dataset_is_refused_unless_complete_only(data, tmp_path, capsys):
    root = _incomplete_copy(data, tmp_path)
    out = tmp_path / "res"
    with pytest.raises(PanoScanError, match=r"is incomplete: 1 of the 2 chosen scenes of split 'test' are not "
                                            r"complete .*tiny0001.*rerun `panoscan generate --preset tiny --out "
                                            r"intr/tiny`.*--complete-only.*the 1 complete scene"):
        run_benchmark("gray", root, out_dir=out, metrics=FAST)
    assert not (out / "tiny" / "test" / "gray" / "tiny0001.json").exists()
    r = run_benchmark("gray", root, out_dir=out, metrics=FAST, complete_only=True)
    s = r.summary
    assert s["failures"] == [] and s["counts"]["total"] == 1 and s["counts"]["ok"] == 1
    assert s["dataset_missing"] == ["tiny0001"] and s["not_run"] == [] and s["split_scenes"] == 2
    with pytest.raises(PanoScanError, match="1 of the 1 chosen scenes"):  # nothing complete to run
        run_benchmark("gray", root, out_dir=out, metrics=FAST, scene_ids=["tiny0001"], complete_only=True)
    # a scene the manifest does not list as complete counts as missing even when a file lies there
    m = _read(root / "manifest.json")
    m["scenes"]["tiny0000"]["status"] = "failed"
    (root / "manifest.json").write_text(json.dumps(m))
    assert main(["bench", "--method", "gray", "--data", str(root), "--out", str(out), "--metrics", *FAST]) == 1
    err = capsys.readouterr().err
    assert "2 of the 2 chosen scenes" in err and "complete_only" not in err


def test_cli_complete_only(data, tmp_path, capsys):
    root = _incomplete_copy(data, tmp_path)
    code = main(["bench", "--method", "gray", "--data", str(root), "--out", str(tmp_path / "res"), "--metrics",
                 *FAST, "--complete-only"])
    cap = capsys.readouterr()
    assert code == 0 and "1/1 scenes ok" in cap.out and "1 missing from the dataset" in cap.out
    assert "FAILED" not in cap.err


def test_threads_are_validated(data, tmp_path, capsys):
    for bad in (0, -2):
        with pytest.raises(PanoScanError, match=rf"threads must be a whole number >= 1 .*got {bad}"):
            run_benchmark("accumulate", data, out_dir=tmp_path, metrics=FAST, threads=bad)
        assert main(["bench", "--method", "accumulate", "--data", str(data), "--out", str(tmp_path),
                     "--threads", str(bad)]) == 1
        assert f"threads must be a whole number >= 1 (or unset, for the libraries' defaults), got {bad}" \
            in capsys.readouterr().err
    assert not (tmp_path / "tiny").exists()
    r = run_benchmark("gray", data, out_dir=tmp_path, metrics=FAST, threads=1, scene_ids=["tiny0000"])
    assert r.ok and r.summary["run"]["threads"] == 1


def test_failed_scenes_are_not_called_not_applicable(data, tmp_path, capsys):
    assert main(["bench", "--method", "test-fail", "--data", str(data), "--out", str(tmp_path),
                 "--metrics", *FAST]) == 0
    out = capsys.readouterr().out
    assert "not applicable" not in out and "no scene was reconstructed: no metric computed" in out
    assert main(["bench", "--method", "gray", "--data", str(data), "--out", str(tmp_path),
                 "--metrics", *FAST]) == 0
    assert "not applicable to the reconstructed scenes: test-traj" in capsys.readouterr().out


def test_undefined_metric_is_a_result_not_a_failure(data, tmp_path, capsys):
    metrics = ["test-mae", "test-undefined"]
    r1 = run_benchmark("gray", data, out_dir=tmp_path, metrics=metrics)
    s = r1.summary
    rec = _read(r1.method_dir / "tiny0000.json")
    assert rec["metrics"]["test-undefined"] is None and rec["metric_errors"] == {}
    assert "no region of 10**9 pixels" in rec["metric_undefined"]["test-undefined"]
    assert s["metric_failures"] == {} and s["metric_undefined"]["test-undefined"]["n"] == 2
    assert s["aggregate"]["test-undefined"]["n_undefined"] == 2 and s["aggregate"]["test-undefined"]["n_failed"] == 0
    r2 = run_benchmark("gray", data, out_dir=tmp_path, metrics=metrics)
    assert r2.summary["counts"]["skipped"] == 2 and r2.summary["counts"]["rescored"] == 0  # not scored again
    assert main(["bench", "--method", "gray", "--data", str(data), "--out", str(tmp_path),
                 "--metrics", *metrics]) == 0
    cap = capsys.readouterr()
    assert "FAILED METRICS" not in cap.err and "0 scored again" in cap.out
    assert "undefined (NaN with its reason" in cap.out and "test-undefined: on 2 scene(s)" in cap.out


def test_help_examples_use_real_scene_ids():
    import re

    from panoscan.cli import bench, leaderboard

    for mod in (bench, leaderboard):
        examples = mod.__doc__.split("Examples:", 1)[1].strip("\n").split("\n\n", 1)[0]
        ids = [i for group in re.findall(r"--scenes((?: \w+)+)", examples) for i in group.split()]
        assert ids and all(re.fullmatch(r"scene_\d{6}", i) for i in ids), (mod.__name__, ids)


def test_a_perfect_reconstruction_has_psnr_inf_a_value_not_a_failure(data, tmp_path):
    from benchmark.api import Reconstruction
    from benchmark.results import stats, write_json
    from benchmark.scoring import metric_specs, scene_info, score_reconstruction
    from leaderboard.tables import _stats

    metrics, _, _ = metric_specs(["psnr"])
    path = data / "scenes" / "tiny0000.h5"
    with SceneFile(path) as sf:
        recon = Reconstruction(luma=np.asarray(sf.gt_luma, np.float32).copy(), mask=sf.gt_mask.astype(bool))
        values, errors = score_reconstruction(recon, sf, scene_info("tiny0000", path), metrics, "none", True)
    assert errors == {} and values["psnr"] == "inf"
    write_json(tmp_path / "r.json", {"metrics": values})  # JSON-able (no bare inf)
    assert float(_read(tmp_path / "r.json")["metrics"]["psnr"]) == float("inf")
    agg = stats([float("inf"), 20.0, 30.0])
    assert agg["mean"] == 25.0 and agg["n"] == 3 and agg["n_inf"] == 1 and agg["max"] == "inf"
    assert stats([float("inf")])["mean"] == "inf"
    assert _stats([float("inf"), 20.0, 30.0]) == (25.0, 5.0) and _stats([float("inf")])[0] == float("inf")


def test_an_identical_regenerated_dataset_keeps_its_results(tmp_path, monkeypatch):
    """Scene files differ in bytes (creation time) but not in content: bench skips, it does not rerun."""
    from panoscan.format import content_digest, file_sha256

    root = tmp_path / "d" / "tiny"

    def make(epoch: str) -> dict[str, str]:
        monkeypatch.setenv("SOURCE_DATE_EPOCH", epoch)
        shutil.rmtree(root, ignore_errors=True)
        make_tiny_dataset(root, n_scenes=2, seed=5)
        m = _read(root / "manifest.json")
        for sid, rec in m["scenes"].items():
            rec["content_sha256"] = content_digest(root / "scenes" / f"{sid}.h5")
        (root / "manifest.json").write_text(json.dumps(m))
        return {sid: file_sha256(root / "scenes" / f"{sid}.h5") for sid in m["scenes"]}

    first_sha = make("1000000000")
    out = tmp_path / "res"
    first = run_benchmark("gray", root, out_dir=out, metrics=FAST)
    assert first.summary["counts"]["ok"] >= 1
    again_sha = make("1700000000")
    assert all(first_sha[s] != again_sha[s] for s in first_sha)  # the bytes changed (creation time) ...
    again = run_benchmark("gray", root, out_dir=out, metrics=FAST)
    s = again.summary  # ... the content did not: nothing is run again, nothing replaced
    assert s["replaced"] == [] and s["counts"]["skipped"] == first.summary["counts"]["ok"] and s["stale"] == []
    rec = _read(first.method_dir / f"{first.summary['scenes'][0]}.json")
    assert rec["scene_content_sha256"] == _read(root / "manifest.json")["scenes"][rec["scene_id"]]["content_sha256"]


def test_the_stored_event_image_is_net_polarity_not_the_accumulate_picture(data, tmp_path):
    """events.png beside the leaderboard's ground truth is signed (mid-grey = no change), unlike accumulate's counts."""
    from benchmark.scoring import save_scene_images, scene_info

    path = data / "scenes" / "tiny0000.h5"
    info = scene_info("tiny0000", path, "x" * 64)
    with SceneFile(path) as sf:
        save_scene_images(tmp_path / "s", sf, info)
    ev = read_png(tmp_path / "s" / "events.png").astype(int)
    assert _read(tmp_path / "s" / "scene.json")["events"] == "signed"
    assert np.median(ev) in (127, 128) and ev.min() < 100 and ev.max() > 156  # grey background, both signs
