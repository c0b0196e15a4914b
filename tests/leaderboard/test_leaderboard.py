"""Leaderboard output for a hand-written fixture of results: 3 methods x 3 scenes with failures."""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from benchmark.images import write_png
from leaderboard.html import render_html, table_id
from leaderboard.render import render
from leaderboard.results import load_runs
from leaderboard.tables import build_tables, per_scene_csv, to_csv, to_latex, to_markdown
from panoscan.cli import main
from panoscan.errors import PanoScanError

SCENES = ["s1", "s2", "s3"]
SPECS = {
    "up": {"kind": "full_reference", "higher_is_better": True, "range": [0.0, None], "unit": "dB"},
    "down": {"kind": "full_reference", "higher_is_better": False, "range": [0.0, 1.0], "unit": ""},
    "rf": {"kind": "reference_free", "higher_is_better": True, "range": [-1.0, 1.0], "unit": ""},
    "traj": {"kind": "trajectory", "higher_is_better": False, "range": [0.0, 180.0], "unit": "deg"},
}
# method -> (uses_gt_poses, {scene: (status, up, down, rf, end_to_end_s, peak_mb)})
METHODS = {
    "alpha": (True, {"s1": ("ok", 20.0, 0.30, None, 1.0, 500.0), "s2": ("ok", 22.0, 0.20, None, 2.0, 520.0),
                     "s3": ("ok", 24.0, 0.40, None, 3.0, 510.0)}),
    "beta": (False, {"s1": ("ok", 25.0, 0.50, 0.2, 0.5, 300.0), "s2": ("timeout", None, None, None, None, None),
                     "s3": ("ok", 27.0, 0.60, 0.4, 0.7, 310.0)}),
    "gamma_c": (False, {"s1": ("ok", 10.0, 0.10, None, 5.0, 900.0), "s2": ("ok", 11.0, 0.15, None, 6.0, 950.0),
                        "s3": ("error", None, None, None, None, None)}),
}


def _expected(method, col):
    idx = {"up": 1, "down": 2, "rf": 3, "e2e": 4}[col]
    vals = [r[idx] for r in METHODS[method][1].values() if r[0] == "ok" and r[idx] is not None]
    return float(np.mean(vals)), float(np.std(vals))


def write_fixture(root: Path, split: str = "test", alignment: str = "none", methods: tuple[str, ...] | None = None,
                  git: str = "abc123") -> Path:
    """RESULTS/<dataset>/<split>/<label>/{summary.json, <scene>.json, reconstructions/} and _scenes/ images."""
    ds = root / "fix"
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 1, (32, 64)).astype(np.float32)
    for sid in SCENES:
        write_png(ds / "_scenes" / sid / "gt.png", base)
        write_png(ds / "_scenes" / sid / "events.png", (base > 0.7).astype(np.float32))
    for name, (gt_poses, scenes) in METHODS.items():
        if methods is not None and name not in methods:
            continue
        mdir = ds / split / name
        per_scene, failures = {}, []
        for k, (sid, (status, up, down, rf, e2e, mem)) in enumerate(scenes.items()):
            rec: dict = {"status": status, "metrics": {}, "timings": {}, "peak_memory_mb": mem}
            if status == "ok":
                rec["metrics"] = {"up": up, "down": down, **({"rf": rf} if rf is not None else {})}
                rec["timings"] = {"setup_s": 0.1, "end_to_end_s": e2e, "event_io_s": 0.01,
                                  "stages": {"map": e2e / 2, **({"solve": e2e / 4} if name == "alpha" else {})}}
                rec["reconstruction"] = {"luma": f"reconstructions/{sid}.png"}
                write_png(mdir / "reconstructions" / f"{sid}.png", np.clip(base + 0.1 * k, 0, 1))
                err = None
            else:
                err = {"type": "Timeout" if status == "timeout" else "ValueError",
                       "message": "ran past 5 s" if status == "timeout" else "boom on purpose", "traceback": ""}
                failures.append({"scene_id": sid, "status": status, **{k: err[k] for k in ("type", "message")}})
            per_scene[sid] = rec
            mdir.mkdir(parents=True, exist_ok=True)
            (mdir / f"{sid}.json").write_text(json.dumps({"schema_version": 1, "kind": "panoscan.result",
                                                          "scene_id": sid, **rec, "error": err}))
        summary = {"schema_version": 2, "kind": "panoscan.summary", "dataset": "fix", "split": split,
                   "label": name, "alignment": alignment,
                   "method": {"name": name, "version": "1", "config": {}, "uses_gt_poses": gt_poses,
                              "requires": []},
                   "metric_specs": SPECS, "scenes": SCENES, "per_scene": per_scene, "failures": failures,
                   "provenance": {"git_hash": git, "panoscan_version": "0.1.0", "created": "2026-01-01",
                                  "machine": {"node": "test"}}}
        (mdir / "summary.json").write_text(json.dumps(summary))
    return root


@pytest.fixture
def results(tmp_path):
    return write_fixture(tmp_path / "results")


def _md_row(md: str, method: str, table_title: str) -> list[str]:
    section = md.split(table_title, 1)[1].split("###", 1)[0]
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0].replace("*", "").replace(" †", "") == method:
            return cells
    raise AssertionError(f"no row {method} in {table_title}")


def test_markdown_means_best_marks_and_failures(results):
    runs = load_runs([results])
    assert [r.label for r in runs] == ["alpha", "beta", "gamma_c"]
    md = render(runs, "md")
    title = "Full-reference metrics"
    head = [c.strip() for c in md.split(title, 1)[1].splitlines()[2].strip("|").split("|")]
    assert head[:3] == ["method", "UP [dB] ↑", "DOWN ↓"]
    a, b, g = (_md_row(md, m, title) for m in ("alpha", "beta", "gamma_c"))
    assert a[0] == "alpha †" and b[0] == "beta"  # GT-pose methods carry the dagger
    m, s = _expected("alpha", "up")
    assert a[1] == f"{m:.2f} ± {s:.2f}" == "22.00 ± 1.63"
    m, s = _expected("beta", "up")
    assert b[1] == f"**{m:.2f} ± {s:.2f}**"  # highest "up" is best
    m, s = _expected("gamma_c", "down")
    assert g[2] == f"**{m:.3f} ± {s:.3f}**"  # lowest "down" is best
    assert "**" not in a[1] + a[2] and "**" not in b[2] and "**" not in g[1]
    # counts: ok/total, failed, timed out
    assert b[3:] == ["2/3", "0", "1"] and g[3:] == ["2/3", "1", "0"] and a[3:] == ["3/3", "0", "0"]
    assert "gamma_c / s3: error (ValueError: boom on purpose)" in md
    assert "beta / s2: timeout (Timeout: ran past 5 s)" in md
    # reference-free table exists (some values); trajectory table does not (no values)
    assert "Reference-free metrics" in md and "Trajectory metrics" not in md
    rf = _md_row(md, "beta", "Reference-free metrics")
    assert rf[1] == "**0.300 ± 0.100**"
    assert _md_row(md, "alpha", "Reference-free metrics")[1] == "–"


def test_timing_table(results):
    tables = {t.key: t for t in build_tables(load_runs([results]))}
    t = tables["timing"]
    head = [c.text for c in t.columns]
    assert head == ["method", "setup", "map", "solve", "event I/O", "end-to-end", "peak memory", "scenes ok"]
    rows = {r[0].text: r for r in t.rows}
    e2e = head.index("end-to-end")
    assert rows["beta"][e2e].value == pytest.approx(0.6) and rows["beta"][e2e].best
    assert not rows["alpha"][e2e].best and rows["alpha"][e2e].value == pytest.approx(2.0)
    assert rows["beta"][head.index("solve")].value is None
    assert rows["gamma_c"][head.index("peak memory")].value == 950.0
    assert rows["beta"][head.index("peak memory")].best


def test_csv_outputs_parse(results):
    runs = load_runs([results])
    rows = list(csv.DictReader(io.StringIO(per_scene_csv(runs))))
    assert len(rows) == 9
    g3 = next(r for r in rows if r["method"] == "gamma_c" and r["scene_id"] == "s3")
    assert g3["status"] == "error" and g3["error_type"] == "ValueError" and g3["up"] == ""
    a2 = next(r for r in rows if r["method"] == "alpha" and r["scene_id"] == "s2")
    assert float(a2["up"]) == 22.0 and float(a2["down"]) == 0.2 and a2["gt_poses"] == "1"
    full = next(t for t in build_tables(runs) if t.key == "full_reference")
    trows = list(csv.DictReader(io.StringIO(to_csv(full))))
    beta = next(r for r in trows if r["method"] == "beta")
    assert float(beta["UP [dB]"]) == pytest.approx(26.0) and float(beta["UP [dB] std"]) == pytest.approx(1.0)
    assert beta["best"] == "UP" and next(r for r in trows if r["method"] == "gamma_c")["best"] == "DOWN"


def test_latex_structure(results):
    tex = to_latex(build_tables(load_runs([results])))
    assert tex.count(r"\begin{table}") == tex.count(r"\end{table}") == 3
    assert tex.count(r"\begin{tabular}") == tex.count(r"\end{tabular}") == 3
    for block in tex.split(r"\begin{tabular}")[1:]:
        spec = re.match(r"\{([lr]+)\}", block).group(1)
        body = block.split(r"\end{tabular}")[0]
        assert body.count(r"\toprule") == body.count(r"\midrule") == body.count(r"\bottomrule") == 1
        rows = [ln for ln in body.splitlines() if ln.rstrip().endswith(r"\\")]
        assert len(rows) == 4  # header + 3 methods
        for ln in rows:
            assert len(re.findall(r"(?<!\\)&", ln)) == len(spec) - 1, ln
    assert r"gamma\_c" in tex and "gamma_c" not in tex.replace(r"gamma\_c", "")
    assert r"alpha$^\dagger$" in tex and r"\textbf{26.00 $\pm$ 1.00}" in tex
    assert r"$\uparrow$" in tex and r"$\downarrow$" in tex
    assert tex.count("{") == tex.count("}")


def test_loading_errors(results, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(PanoScanError, match="no summary.json"):
        load_runs([tmp_path / "empty"])
    s = results / "fix" / "test" / "beta" / "summary.json"
    data = json.loads(s.read_text())
    data["schema_version"] = 99
    s.write_text(json.dumps(data))
    with pytest.raises(PanoScanError, match="schema version 99"):
        load_runs([results])
    other = tmp_path / "copy"
    shutil.copytree(results / "fix" / "test" / "alpha", other / "fix" / "test" / "alpha")
    with pytest.raises(PanoScanError, match="two runs of 'alpha' on 'fix', split 'test'"):
        load_runs([results / "fix" / "test" / "alpha", other])


def test_cli_leaderboard(results, tmp_path, capsys):
    assert main(["leaderboard", str(results)]) == 0
    out = capsys.readouterr().out
    assert "| alpha † |" in out and "Run time and memory" in out
    assert main(["leaderboard", str(results), "--format", "latex", "--out", str(tmp_path / "t.tex")]) == 0
    assert (tmp_path / "t.tex").read_text().startswith("% PanoScan leaderboard")
    capsys.readouterr()
    assert main(["leaderboard", str(tmp_path / "nothing")]) == 1


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage"]


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail("chromium is not installed: the leaderboard page test needs it. Install it with "
                "`sudo apt-get install -y chromium` (or run `bash scripts/system-deps.sh` as root)")


def test_html_page_in_headless_chromium(results, tmp_path):
    runs = load_runs([results])
    page = render_html(runs, scenes=["s1", "s3"])
    out = tmp_path / "lb.html"
    out.write_text(page, encoding="utf-8")
    assert "http://" not in page and "https://" not in page  # self-contained
    full = next(t for t in build_tables(runs) if t.key == "full_reference")
    tid = table_id(full)
    proc = subprocess.run([_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom",
                           f"{out.as_uri()}#sort={tid}:1:asc"], capture_output=True, text=True, timeout=120)
    dom = proc.stdout
    assert proc.returncode == 0 and "<table" in dom, proc.stderr[-2000:]
    assert 'data-ready="1"' in dom  # the script ran
    m = re.search(rf'<table[^>]*id="{tid}"[^>]*>(.*?)</table>', dom, re.S)
    assert m and 'data-sorted="1:asc"' in m.group(0)
    order = re.findall(r"<tr><td>([a-z_]+)", m.group(1))
    assert order == sorted(METHODS, key=lambda k: _expected(k, "up")[0])  # ascending by UP
    assert order != list(METHODS)  # the sort changed the written order
    # grid: 2 scenes x (GT, events, 3 methods; gamma_c has no s3) x (full + crop) data-URI images
    imgs = re.findall(r'<img[^>]+src="data:image/png;base64,[A-Za-z0-9+/=]+"', dom)
    assert len(imgs) == 2 * 2 * 5 - 2
    assert "failed (ValueError)" in dom
    # a screenshot renders (non-blank)
    shot = tmp_path / "shot.png"
    proc = subprocess.run([_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile2'}",
                           f"--screenshot={shot}", "--window-size=1200,900", out.as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert shot.is_file(), proc.stderr[-2000:]
    from benchmark.images import read_png

    img = read_png(shot)
    assert img.std() > 5


def test_crop_box_is_drawn_and_enlarged():
    from leaderboard.html import _boxed, choose_crop

    img = np.full((32, 64), 128, np.uint8)
    img[10:18, 40:48] = np.where(np.indices((8, 8)).sum(0) % 2, 28, 228)  # the only texture, same mean
    i, j, h, w = choose_crop(img / 255.0)
    assert (i, j, h, w) == (10, 40, 8, 8)
    img[20:28, 4:12] = np.where(np.indices((8, 8)).sum(0) % 2, 108, 148)  # weaker texture, left half
    valid = np.ones(img.shape, bool)
    valid[:, 32:] = False  # the strong texture lies outside the scanned region: not chosen
    assert choose_crop(img / 255.0, valid) == (20, 4, 8, 8)
    full, zoom = _boxed(img, (i, j, h, w))
    assert full.shape == (32, 64, 3) and tuple(full[max(i - 1, 0), j + 2]) == (230, 30, 30)
    assert zoom.shape == (256, 256)


def test_markdown_and_latex_for_no_runs():
    with pytest.raises(PanoScanError):
        render([], "md")
    assert to_markdown([]) == "\n"


def test_splits_and_alignments_get_separate_tables(results):
    write_fixture(results, split="val", methods=("alpha",), git="def456")
    write_fixture(results, alignment="affine", methods=("beta",))
    runs = load_runs([results])  # same label on another split or alignment is another run, not a clash
    assert sorted(r.group for r in runs if r.label == "alpha") == [("fix", "test", "none"), ("fix", "val", "none")]
    tables = build_tables(runs)
    groups = [(t.split, t.alignment) for t in tables if t.key == "full_reference"]
    assert groups == [("test", "affine"), ("test", "none"), ("val", "none")]
    for t in tables:  # no table mixes groups
        labels = {r[0].text for r in t.rows}
        expect = {r.label for r in runs if r.group == (t.dataset, t.split, t.alignment)}
        assert labels == expect
    md = to_markdown(tables)
    assert "### fix, split val, alignment none: Full-reference metrics" in md
    assert "### fix, split test, alignment affine: Full-reference metrics" in md
    from leaderboard.tables import metric_table

    with pytest.raises(PanoScanError, match="cannot share a table"):
        metric_table(runs, "full_reference")
    rows = list(csv.DictReader(io.StringIO(per_scene_csv(runs))))
    assert {(r["split"], r["alignment"]) for r in rows if r["method"] == "alpha"} == {("test", "none"), ("val", "none")}
    page = render_html(runs)
    assert "<h2>fix: split val, alignment none</h2>" in page and 'id="grid-fix-test-affine"' in page


def test_markdown_and_latex_carry_provenance(results):
    write_fixture(results, split="val", methods=("alpha",), git="def456")
    tables = build_tables(load_runs([results]))
    md = to_markdown(tables)
    assert md.startswith("<!-- PanoScan leaderboard, rendered ")
    line = "- provenance: dataset fix, split test, alignment none; panoscan 0.1.0, git abc123; runs of 2026-01-01"
    assert md.count(line) == 3  # the full-reference, reference-free and timing tables of the test split
    assert "- provenance: dataset fix, split val, alignment none; panoscan 0.1.0, git def456" in md
    tex = to_latex(tables)
    assert "% provenance: dataset fix, split val, alignment none; panoscan 0.1.0, git def456" in tex
    assert r"provenance: dataset fix, split test, alignment none; panoscan 0.1.0, git abc123" in tex  # footnote
    assert r"\caption{fix, split val, alignment none: Full-reference metrics" in tex
    assert r"\label{tab:fix-val-none-full-reference}" in tex


def test_html_grid_shows_only_reconstructed_scenes(results):
    gdir = results / "fix" / "test" / "gamma_c"
    write_png(gdir / "reconstructions" / "s3.png", np.zeros((32, 64), np.float32))  # stale: s3 failed
    s = json.loads((gdir / "summary.json").read_text())
    del s["per_scene"]["s2"]  # s2 not in this run, though its image lies in the folder
    s["scenes"] = ["s1", "s3"]
    (gdir / "summary.json").write_text(json.dumps(s))
    runs = load_runs([results])
    gamma = next(r for r in runs if r.label == "gamma_c")
    assert gamma.image("s1") is not None and gamma.image("s2") is None and gamma.image("s3") is None
    assert (gdir / "reconstructions" / "s2.png").is_file() and gamma.status("s2") == "missing"
    page = render_html(runs, scenes=["s1", "s2", "s3"])
    cells = re.findall(r'<td class="method missing" data-status="(\w+)"><div class="ph">([^<]*)</div>', page)
    assert sorted(cells) == [("error", "failed (ValueError)"), ("missing", "not in this run"),
                             ("timeout", "timed out (Timeout)")]
    grid = page.split('id="grid-fix-test-none"', 1)[1]
    assert grid.count('alt="gamma_c') == 1 and grid.count('alt="crop of gamma_c') == 1  # s1 only


# ------------------------------------------------------------- partial runs, footnotes, dataset identity
def _edit_summary(results: Path, label: str, edit) -> None:
    path = results / "fix" / "test" / label / "summary.json"
    s = json.loads(path.read_text())
    edit(s)
    path.write_text(json.dumps(s))


def _add_partial_run(results: Path, label: str = "delta", legacy: bool = False) -> None:
    """A run of 2 of the split's 3 scenes with the best values of every column."""
    src = results / "fix" / "test" / "alpha"
    dst = results / "fix" / "test" / label
    shutil.copytree(src, dst)

    def edit(s):
        s["label"] = label
        s["method"] = {**s["method"], "name": label, "uses_gt_poses": False}
        del s["per_scene"]["s3"]
        for rec in s["per_scene"].values():
            rec["metrics"] = {"up": 99.0, "down": 0.01, "rf": 0.9}
            rec["timings"] = {**rec["timings"], "end_to_end_s": 0.01}
            rec["peak_memory_mb"] = 1.0
        s["scenes"] = ["s1", "s2"]
        if not legacy:
            s["split_scenes"], s["not_run"] = 3, ["s3"]
    _edit_summary(results, label, edit)


@pytest.mark.parametrize("legacy", [False, True])
def test_partial_run_is_counted_against_the_split_and_never_marked_best(results, legacy):
    _add_partial_run(results, legacy=legacy)
    runs = load_runs([results])
    md = render(runs, "md")
    title = "Full-reference metrics"
    d = _md_row(md, "delta ‡", title)
    assert d[0] == "delta ‡" and d[3] == "2/3"  # against the split's 3 scenes, not "2/2"
    assert "**" not in "".join(d)  # the best values, but over another subset: not ranked
    b, g = _md_row(md, "beta", title), _md_row(md, "gamma_c", title)
    assert b[1].startswith("**") and g[2].startswith("**")  # the complete runs are still ranked
    assert "‡ partial run, not ranked (never marked best)" in md and "delta: 2 of 3 scenes (1 never run (bench the whole split))" in md
    timing = next(t for t in build_tables(runs) if t.key == "timing")
    row = next(r for r in timing.rows if r[0].text == "delta")
    assert row[0].partial and not any(c.best for c in row) and row[-1].text == "2/3"
    assert r"delta$^\ddagger$" in to_latex(build_tables(runs))
    assert "delta &Dagger;" in render_html(runs)


def test_partial_run_missing_from_the_dataset_says_so(results):
    _add_partial_run(results)
    _edit_summary(results, "delta", lambda s: s.update(not_run=[], dataset_missing=["s3"]))
    md = render(load_runs([results]), "md")
    assert "delta: 2 of 3 scenes (1 missing from the dataset (finish it with panoscan generate))" in md


def test_a_scene_missing_for_every_run_leaves_the_ranking_alone(results):
    # s3 was never generated: every run lacks it, so none is partial and the best cells are still marked
    def drop_s3(s):
        s["per_scene"].pop("s3", None)
        s["scenes"] = [x for x in s["scenes"] if x != "s3"]
        s.update(not_run=[], dataset_missing=["s3"])

    for label in METHODS:
        _edit_summary(results, label, drop_s3)
    md = render(load_runs([results]), "md")
    assert "‡" not in md and "**" in md
    assert "1 scene(s) of the split are missing from the dataset for every run (not generated: s3)" in md
    assert _md_row(md, "alpha", "Full-reference")[-3] == "2/2"


def test_footnote_lists_only_real_metric_errors_and_undefined_values(results):
    def edit(s):
        s1, s3 = s["per_scene"]["s1"], s["per_scene"]["s3"]
        s1["metrics"]["down"] = None
        s1["metric_errors"] = {"down": "PanoScanError: boom"}
        s3["metrics"]["rf"] = None
        s3["metric_undefined"] = {"rf": "rf: no 64 x 64 rectangle; the value is NaN"}
    _edit_summary(results, "beta", edit)
    md = render(load_runs([results]), "md")
    assert ("metric failed on some scenes (a metric error, recorded per scene; not averaged in): "
            "beta: down on 1 of 2 reconstructed scenes") in md
    assert ("metric undefined on some scenes (NaN with its reason, recorded per scene; a result, not averaged "
            "in): beta: rf on 1 of 2 reconstructed scenes (rf: no 64 x 64 rectangle; the value is NaN)") in md
    assert "alpha: rf" not in md and "on 0 of" not in md  # never computed for alpha: not an error
    assert "–: no value (the metric was not requested" in md


def test_runs_that_scored_different_scene_files_are_refused(results):
    _edit_summary(results, "alpha", lambda s: s["per_scene"]["s1"].update(scene_sha256="a" * 64))
    _edit_summary(results, "beta", lambda s: s["per_scene"]["s1"].update(scene_sha256="a" * 64))
    assert len(load_runs([results])) == 3
    _edit_summary(results, "gamma_c", lambda s: s["per_scene"]["s1"].update(scene_sha256="b" * 64))
    with pytest.raises(PanoScanError, match=r"scored different files for scene 's1' \(sha256 aaaaaaaaaaaa\.\.\. "
                                            r"and bbbbbbbbbbbb\.\.\.\)"):
        load_runs([results])


def test_runs_scored_by_different_metric_versions_are_refused(results):
    name = next(iter(load_runs([results])[0].specs))
    _edit_summary(results, "alpha", lambda s: s["metric_specs"][name].update(version="2"))
    with pytest.raises(PanoScanError, match=rf"scored '{name}' with different versions of it \(1 and 2\)|"
                                            rf"scored '{name}' with different versions of it \(2 and 1\)"):
        load_runs([results])
    for label in METHODS:
        _edit_summary(results, label, lambda s: s["metric_specs"][name].update(version="2"))
    assert len(load_runs([results])) == len(METHODS)


def test_stored_gt_of_another_scene_file_is_not_shown(results):
    for label in METHODS:
        _edit_summary(results, label, lambda s: s["per_scene"]["s1"].update(scene_sha256="a" * 64))
    (results / "fix" / "_scenes" / "s1" / "scene.json").write_text(json.dumps({"scene_sha256": "b" * 64}))
    page = render_html(load_runs([results]), scenes=["s1"])
    assert 'alt="ground truth"' not in page and "ground truth: not available" in page
    (results / "fix" / "_scenes" / "s1" / "scene.json").write_text(json.dumps({"scene_sha256": "a" * 64}))
    assert 'alt="ground truth"' in render_html(load_runs([results]), scenes=["s1"])


def test_unknown_grid_scene_is_an_error(results, tmp_path, capsys):
    from panoscan.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match=r"scene 'nosuch' is in none of the runs \(their scenes: s1, s2, s3\)"):
        render_html(load_runs([results]), scenes=["s1", "nosuch"])
    assert main(["leaderboard", str(results), "--format", "html", "--scenes", "s4", "--out",
                 str(tmp_path / "x.html")]) == 1
    assert "scene 's4' is in none of the runs" in capsys.readouterr().err


@pytest.fixture(scope="module")
def bench_results(tmp_path_factory):
    """gray on a tiny dataset, and a same-named dataset of other scenes and one of another name."""
    from benchmark.harness import run_benchmark
    from benchmark.testing import make_tiny_dataset

    root = tmp_path_factory.mktemp("lbdata")
    a = make_tiny_dataset(root / "a" / "tiny", n_scenes=2, seed=3)
    b = make_tiny_dataset(root / "b" / "tiny", n_scenes=2, seed=8)
    c = make_tiny_dataset(root / "c", n_scenes=2, seed=9, name="other")
    run_benchmark("gray", a, out_dir=root / "res", metrics=["psnr"])
    return root / "res", a, b, c


def test_html_data_must_be_the_dataset_of_the_results(bench_results, results, tmp_path, capsys):
    res, a, b, c = bench_results
    runs = load_runs([res])
    page = render_html(runs, data_dir=a)
    assert page.count('alt="ground truth"') == 2
    with pytest.raises(PanoScanError, match=r"--data .* does not match the results: run 'gray' scored scene "
                                            r"'tiny0000' from a file with sha256"):
        render_html(runs, data_dir=b)  # same name, other scenes
    with pytest.raises(PanoScanError, match=r"is dataset 'other', which matches none of the results \(their "
                                            r"datasets: tiny"):
        render_html(runs, data_dir=c)
    with pytest.raises(PanoScanError, match=r"is dataset 'tiny', which matches none of the results \(their "
                                            r"datasets: fix"):
        render_html(load_runs([results]), data_dir=a)  # results without checksums: the name decides
    assert main(["leaderboard", str(res), "--format", "html", "--data", str(b), "--out",
                 str(tmp_path / "y.html")]) == 1
    assert "does not match the results" in capsys.readouterr().err and not (tmp_path / "y.html").exists()


def test_a_modified_source_tree_stays_visible_in_the_provenance(results):
    from leaderboard.html import render_html
    from panoscan.provenance import short_hash

    assert short_hash("0123456789abcdef0123+dirty") == "0123456789ab+dirty"
    assert short_hash("0123456789abcdef0123") == "0123456789ab" and short_hash(None) == "?"
    for label in METHODS:
        _edit_summary(results, label, lambda s: s["provenance"].update(git_hash="0123456789abcdef0123+dirty"))
    runs = load_runs([results])
    assert "git 0123456789ab+dirty" in render(runs, "md")
    assert "0123456789ab+dirty" in render_html(runs)


def test_no_ground_truth_drops_the_empty_full_reference_table(results):
    def drop_gt_scores(s):
        for rec in s["per_scene"].values():
            rec["metrics"] = {k: v for k, v in (rec.get("metrics") or {}).items() if k == "rf"}

    kinds = [t.key for t in build_tables(load_runs([results])) if t.split == "test" and t.alignment == "none"]
    assert kinds[0] == "full_reference"
    for label in METHODS:
        _edit_summary(results, label, drop_gt_scores)
    runs = load_runs([results])
    kinds = [t.key for t in build_tables(runs) if t.split == "test" and t.alignment == "none"]
    assert "full_reference" not in kinds and "reference_free" in kinds
    page = render_html(runs, scenes=["s1"])
    assert "<figcaption>beta: RF 0.2</figcaption>" in page and "<figcaption>alpha: no metric value</figcaption>" in page


def test_quiet_still_prints_the_table_without_out(results, tmp_path, capsys):
    assert main(["leaderboard", str(results), "-q"]) == 0
    out = capsys.readouterr().out
    assert "| method |" in out and "provenance" in out
    assert main(["leaderboard", str(results), "-q", "--out", str(tmp_path / "t.md")]) == 0
    assert capsys.readouterr().out == "" and (tmp_path / "t.md").read_text().strip()


def test_dagger_note_says_when_the_stored_poses_are_imu_estimates(results):
    from leaderboard.tables import poses_note

    assert poses_note(load_runs([results])) == "† uses ground-truth poses"
    _edit_summary(results, "alpha", lambda s: s["per_scene"]["s2"].update(poses="estimate"))
    assert "except on 1 real capture(s) where they are IMU-derived estimates" in poses_note(load_runs([results]))
    _edit_summary(results, "alpha", lambda s: [r.update(poses="estimate") for r in s["per_scene"].values()])
    note = poses_note(load_runs([results]))
    assert "IMU-derived estimates (real captures), not ground truth" in note
    assert note in render(load_runs([results]), "md")


_MEASURE = """<script>(function(){
  var vw = document.documentElement.clientWidth, wide = [];
  document.querySelectorAll('table, .scroll, ul.notes').forEach(function(el){
    var r = el.getBoundingClientRect();
    if (r.right > vw + 1 || el.scrollWidth > el.clientWidth + 1)
      wide.push((el.id || el.className || el.tagName) + ':' + Math.round(r.right) + '/' + el.scrollWidth);
  });
  document.body.setAttribute('data-vw', String(vw));
  document.body.setAttribute('data-wide', wide.join(' ') || 'none');
})();</script>"""


def test_html_page_fits_a_1280px_window(results, tmp_path):
    """No table, grid or note is wider than the viewport (nothing scrolls sideways or is cut)."""
    runs = load_runs([results])
    page = render_html(runs, scenes=["s1", "s3"])
    out = tmp_path / "lb.html"
    out.write_text(page.replace("</body>", _MEASURE + "</body>"), encoding="utf-8")
    proc = subprocess.run([_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
                           "--window-size=1280,900", "--dump-dom", out.as_uri()],
                          capture_output=True, text=True, timeout=120)
    m = re.search(r'data-vw="(\d+)"[^>]*data-wide="([^"]*)"', proc.stdout)
    assert m, proc.stderr[-2000:]
    assert 1200 <= int(m.group(1)) <= 1280 and m.group(2) == "none", m.group(2)


# labels and stage names as long as the real ones (a version tag, a gauge suffix, a checkpoint hash)
_WIDE_LABELS = ["e2pano-gtpose@gauge-none", "cmax-slam+smt-mapping@ckpt-3f2a9c81", "e2vid-stitching@ckpt-77c0d1ee",
                "epba-refined@gauge-trajectory", "emba-hierarchical-levels4", "accumulate-frames-baseline",
                "cnn-small-distilled@builtin-cpu"]
_WIDE_STAGES = ["event_loading_and_binning", "feature_extraction", "tracking_and_mapping_frontend",
                "bundle_adjustment_solve", "panorama_blending", "rotation_estimation", "photometric_refinement"]


def _wide_results(results: Path) -> Path:
    """The fixture plus runs with long labels, each reporting every long-named stage (varying timings)."""
    for k, label in enumerate(_WIDE_LABELS):
        dst = results / "fix" / "test" / label
        shutil.copytree(results / "fix" / "test" / "beta", dst)

        def edit(s, k=k, label=label):
            s["label"] = label
            for j, rec in enumerate(s["per_scene"].values()):
                if rec["status"] == "ok":
                    rec["timings"]["stages"] = {st: 1234.5678 / (10 ** ((i + k + j) % 7)) + 0.0123 * j
                                                for i, st in enumerate(_WIDE_STAGES)}
        _edit_summary(results, label, edit)
    return results


_LAYOUT = """<script>(function(){
  function textBox(el){  // the union of the rectangles the element's text occupies
    var r = document.createRange(); r.selectNodeContents(el);
    var rs = Array.prototype.slice.call(r.getClientRects()).filter(function(b){ return b.width > 0; });
    if (!rs.length) return null;
    return {left: Math.min.apply(null, rs.map(function(b){ return b.left; })),
            right: Math.max.apply(null, rs.map(function(b){ return b.right; })),
            top: Math.min.apply(null, rs.map(function(b){ return b.top; })),
            bottom: Math.max.apply(null, rs.map(function(b){ return b.bottom; }))};
  }
  var vw = document.documentElement.clientWidth, bad = [];
  document.querySelectorAll('table, .scroll, ul.notes, figure, figcaption').forEach(function(el){
    var r = el.getBoundingClientRect();
    if (r.right > vw + 1 || el.scrollWidth > el.clientWidth + 1)
      bad.push('wide:' + (el.id || el.className || el.tagName) + ':' + Math.round(r.right) + '/' + el.scrollWidth);
  });
  if (document.documentElement.scrollWidth > vw + 1) bad.push('page:' + document.documentElement.scrollWidth);
  document.querySelectorAll('table.grid tr:first-child').forEach(function(tr){
    var boxes = Array.prototype.map.call(tr.cells, function(th){ return [th, th.getBoundingClientRect(), textBox(th)]; });
    boxes.forEach(function(b, i){
      var cell = b[1], txt = b[2];
      if (txt && (txt.left < cell.left - 0.5 || txt.right > cell.right + 0.5))
        bad.push('title-outside-cell:' + i + ':' + b[0].textContent);
      var next = boxes[i + 1];
      if (txt && next && next[2] && txt.right > next[2].left + 0.5 && txt.bottom > next[2].top && next[2].bottom > txt.top)
        bad.push('titles-overlap:' + i + ':' + b[0].textContent);
    });
  });
  document.body.setAttribute('data-vw', String(vw));
  document.body.setAttribute('data-bad', bad.join(' | ') || 'none');
})();</script>"""


@pytest.mark.parametrize("width", [1280, 1400])
def test_wide_leaderboard_fits_the_window_and_grid_titles_do_not_overlap(results, tmp_path, width):
    """Many runs with long labels and long stage names: the timing table wraps instead of scrolling sideways,
    every table, grid and caption fits the viewport, and the grid's column titles stay inside their cells."""
    runs = load_runs([_wide_results(results)])
    page = render_html(runs, scenes=["s1"])
    out = tmp_path / "lb.html"
    out.write_text(page.replace("</body>", _LAYOUT + "</body>"), encoding="utf-8")
    proc = subprocess.run([_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
                           f"--window-size={width},900", "--dump-dom", out.as_uri()],
                          capture_output=True, text=True, timeout=120)
    m = re.search(r'data-vw="(\d+)"[^>]*data-bad="([^"]*)"', proc.stdout)
    assert m, proc.stderr[-2000:]
    assert width - 80 <= int(m.group(1)) <= width and m.group(2) == "none", m.group(2)
    timing = re.search(r'<table[^>]*id="t-fix-test-none-timing".*?</table>', proc.stdout, re.S).group(0)
    text = timing.replace("<wbr>", "")  # the break hints change no text
    assert "tracking_and_mapping_frontend" in text and "e2pano-gtpose@gauge-none" in text


def test_timing_cells_print_three_significant_digits():
    from leaderboard.tables import Cell, _clip, _num

    assert _num(Cell(value=0.000182, std=5.1e-06, decimals=None), " ± ") == "0.000182 ± 0.000005"
    assert _num(Cell(value=12.345, std=0.678, decimals=None), " ± ") == "12.3 ± 0.7"
    assert _num(Cell(value=1234.0, std=51.2, decimals=None), " ± ") == "1234 ± 51"
    assert _clip("the dagger marks the methods that read ground-truth poses", 30) == "the dagger marks the methods…"


def test_gauge_note_reads_failed_scenes_whose_gauge_is_the_option_string():
    """A failed scene's record carries the run's --gauge option (a string), a scored one the fit (a dict)."""
    from types import SimpleNamespace

    from leaderboard.tables import gauge_note

    run = SimpleNamespace(label="own", summary={"gauge": "trajectory"}, per_scene={
        "a": {"status": "ok", "gauge": {"mode": "trajectory", "R0_axis_angle_deg": [0, 0, 1]}},
        "b": {"status": "error", "gauge": "trajectory"}})
    note = gauge_note([run])
    assert note and "gauge-aligned: own" in note
