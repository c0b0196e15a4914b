"""Leaderboard tables from result files: Markdown, CSV and LaTeX (booktabs); HTML lives in :mod:`.html`.

Tables (one set per dataset, split and alignment: runs on different splits or alignments never share a
table; each table's title names all three and its last note is a provenance line: panoscan version, git
hash and date of the runs):

- one per metric kind that the runs recorded: ``full_reference`` (Table 1 of the paper: methods x PSNR /
  SSIM / LPIPS), ``reference_free`` and ``trajectory`` (shown only when some value exists); columns with
  higher-is-better metrics first, then lower-is-better ones, each group in registry order. Each cell is the
  mean ± standard deviation (population, ddof 0) over the scenes the method reconstructed; the best mean
  of each column is marked by the metric's recorded direction (``higher_is_better``); methods that read
  ground-truth poses carry a dagger; every row counts its reconstructed scenes against the split's scene
  count (``2/5``) and its failed and timed-out scenes, which are never averaged in. A run that does not
  cover every scene of the split (a ``--scenes`` run, or ``--complete-only`` on an incomplete dataset) is
  *partial*: its row is flagged with a double dagger and never marked best, since its means are over
  another subset of scenes; the footnote says how many scenes it lacks and why. Footnotes list the real
  metric errors and the undefined values (NaN with a recorded reason) per method, with their counts;
- ``timing`` (Table 3): the mean time of each stage the methods report, set-up, event reading,
  end-to-end time (event loading to final panorama), peak memory of the method's process;
- per scene: a long CSV, one row per method x scene with every metric, the timings and the error.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass, field
from typing import Any

from leaderboard.results import Run
from panoscan.errors import PanoScanError
from panoscan.provenance import short_hash

__all__ = ["Cell", "Column", "Table", "metric_table", "timing_table", "build_tables", "per_scene_rows",
           "group_split", "missing_from_dataset", "is_partial", "poses_note", "checkpoint_note",
           "to_markdown", "to_latex", "to_csv", "per_scene_csv", "FORMATS", "KIND_TITLES",
           "provenance_line"]

FORMATS: tuple[str, ...] = ("md", "csv", "latex", "html")
KIND_TITLES: dict[str, str] = {
    "full_reference": "Full-reference metrics (ground-truth panorama)",
    "reference_free": "Reference-free metrics",
    "trajectory": "Trajectory metrics",
}
_KIND_ORDER = ("full_reference", "reference_free", "trajectory")


@dataclass
class Column:
    """A column header: its text, optional unit and the direction that is better (``up``/``down``)."""

    text: str
    unit: str = ""
    better: str | None = None
    numeric: bool = True


@dataclass
class Cell:
    """One table cell: a number (with optional ± std) or a text; ``best`` marks the column's best.

    Numbers are printed with ``decimals`` places, or, when ``decimals`` is None, with three significant
    digits (timings).
    """

    value: float | None = None
    std: float | None = None
    decimals: int | None = 3
    text: str | None = None
    best: bool = False
    mark: bool = False  # the dagger of methods that use ground-truth poses
    partial: bool = False  # the double dagger of runs that do not cover the split (never marked best)

    @property
    def sort_value(self) -> float | None:
        """The number to sort by (None for text or missing)."""
        return self.value


@dataclass
class Table:
    """A titled table for one dataset, split and alignment; ``provenance`` is also its last note."""

    key: str
    title: str
    dataset: str
    columns: list[Column]
    rows: list[list[Cell]]
    notes: list[str] = field(default_factory=list)
    split: str = "?"
    alignment: str = "none"
    provenance: str = ""

    @property
    def heading(self) -> str:
        """``<dataset>, split <split>, alignment <alignment>: <title>``."""
        return f"{self.dataset}, split {self.split}, alignment {self.alignment}: {self.title}"


def _one_group(runs: list[Run]) -> tuple[str, str, str]:
    """The (dataset, split, alignment) of runs that may share a table.

    Raises:
        PanoScanError: the runs are of different datasets, splits or alignments.
    """
    groups = sorted({r.group for r in runs})
    if len(groups) > 1:
        raise PanoScanError("runs of different datasets, splits or alignments cannot share a table: "
                            + "; ".join(f"{d}/{s} (alignment {a})" for d, s, a in groups))
    return groups[0]


def provenance_line(runs: list[Run]) -> str:
    """Where a table's numbers come from: dataset, split, alignment, panoscan version(s), git hash(es), dates."""
    ds, split, alignment = _one_group(runs)
    provs = [r.summary.get("provenance") or {} for r in runs]
    versions = sorted({str(p.get("panoscan_version") or "?") for p in provs})
    hashes = sorted({short_hash(p.get("git_hash")) for p in provs})
    dates = sorted({str(p.get("created") or "?") for p in provs})
    when = dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}"
    ds = f"{ds}{made_from(runs[0].summary.get('dataset_identity') or {})}"
    return (f"provenance: dataset {ds}, split {split}, alignment {alignment}; panoscan {', '.join(versions)}, "
            f"git {', '.join(hashes)}; runs of {when}")


def made_from(identity: dict[str, Any]) -> str:
    """`` (paper preset, test split)``: the dataset's preset and, after ``generate --split``, its splits.

    Empty when the dataset's manifest records no preset.
    """
    preset = identity.get("preset")
    if not preset:
        return ""
    only = identity.get("splits_generated")
    if not only:
        return f" ({preset} preset)"
    return f" ({preset} preset, {' + '.join(only)} split{'s' if len(only) > 1 else ''})"


def _clip(text: str, n: int) -> str:
    """``text`` cut to at most ``n`` characters at a word boundary, with an ellipsis when cut."""
    if len(text) <= n:
        return text
    cut = text[: n - 1].rsplit(" ", 1)[0] if " " in text[: n - 1] else text[: n - 1]
    return cut.rstrip(" ,;:") + "…"


def _decimals(means: list[float | None]) -> int:
    """Three decimals for a column whose values are all below 10 in magnitude (SSIM, LPIPS), else two."""
    vals = [abs(m) for m in means if m is not None]
    return 3 if vals and max(vals) < 10 else 2


def _stats(values: list[float]) -> tuple[float | None, float | None]:
    """(mean, std) over the finite values, (inf, None) when every value is infinite (printed "inf").

    An infinite PSNR (a perfect scene) is left out of both: it would swamp the other scenes.
    """
    if not values:
        return None, None
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return values[0], None
    mean = sum(finite) / len(finite)
    var = sum((v - mean) ** 2 for v in finite) / len(finite)
    return mean, math.sqrt(var)


def _mark_best(rows: list[list[Cell]], col: int, higher: bool) -> None:
    """Mark the best value of a column among the rows of runs that cover the split (not partial ones)."""
    ranked = [r for r in rows if not r[0].partial]
    vals = [r[col].value for r in ranked if r[col].value is not None]
    if not vals:
        return
    best = max(vals) if higher else min(vals)
    for r in ranked:
        v = r[col].value
        if v is not None and abs(v - best) <= 1e-12 * max(1.0, abs(best)):
            r[col].best = True


def group_split(runs: list[Run]) -> list[str]:
    """The split's scenes for runs of one group: every scene any of them saw in the split, in order.

    A scene that every run found missing from the dataset (never generated) is left out: no run could
    cover it, so it must not make every run partial (:func:`missing_from_dataset` names them).
    """
    ids: list[str] = []
    for run in runs:
        ids += [sid for sid in run.split_ids if sid not in ids]
    gone = set(missing_from_dataset(runs))
    return [sid for sid in ids if sid not in gone]


def missing_from_dataset(runs: list[Run]) -> list[str]:
    """The split's scenes that every run of the group found missing from the dataset, in order."""
    if not runs:
        return []
    common = set.intersection(*(set(r.dataset_missing) for r in runs))
    ids: list[str] = []
    for run in runs:
        ids += [sid for sid in run.split_ids if sid in common and sid not in ids]
    return ids


def is_partial(run: Run, split_ids: list[str]) -> bool:
    """Whether the run lacks a result (ok, failed or timed out) for some scene of the split."""
    return any(sid not in run.per_scene for sid in split_ids)


def _method_cell(run: Run, split_ids: list[str]) -> Cell:
    return Cell(text=run.label, mark=run.uses_gt_poses, partial=is_partial(run, split_ids))


def _ok_cell(run: Run, split_ids: list[str]) -> Cell:
    ok = run.status_counts()["ok"]
    return Cell(value=float(ok), text=f"{ok}/{len(split_ids)}", decimals=0)


def _count_cells(run: Run, split_ids: list[str]) -> list[Cell]:
    c = run.status_counts()
    return [_ok_cell(run, split_ids), Cell(value=float(c["error"]), decimals=0),
            Cell(value=float(c["timeout"]), decimals=0)]


def _partial_note(runs: list[Run], split_ids: list[str]) -> list[str]:
    """The footnote of runs that do not cover the split: how many scenes each lacks, and why."""
    parts = []
    for run in runs:
        lacking = [sid for sid in split_ids if sid not in run.per_scene]
        if not lacking:
            continue
        gone = set(run.dataset_missing)
        stale = set(str(i) for i in (run.summary.get("stale") or []))
        n_gone = sum(sid in gone for sid in lacking)
        n_stale = sum(sid in stale for sid in lacking)
        n_bad = sum(sid in set(run.dataset_corrupt) and sid not in gone and sid not in stale for sid in lacking)
        n_never = len(lacking) - n_gone - n_stale - n_bad
        why = [f"{n_never} never run (bench the whole split)"] if n_never else []
        why += [f"{n_stale} with results of another configuration or scene file"] if n_stale else []
        why += [f"{n_gone} missing from the dataset (finish it with panoscan generate)"] if n_gone else []
        why += [f"{n_bad} with a corrupt scene file (a dataset error, not the method's: regenerate them)"] \
            if n_bad else []
        parts.append(f"{run.label}: {len(split_ids) - len(lacking)} of {len(split_ids)} scenes ({', '.join(why)})")
    if not parts:
        return []
    return [f"‡ partial run, not ranked (never marked best): it covers only some of the split's {len(split_ids)} "
            "scenes, so its means are over another subset (a result on every scene of the split ranks it): "
            + "; ".join(parts)]


def _metric_notes(runs: list[Run], names: list[str]) -> list[str]:
    """Footnotes of metric errors and undefined values (NaN with a reason), per run and metric, with counts."""
    errors, undefined = [], []
    for run in runs:
        ok_recs = [rec for rec in run.per_scene.values() if rec.get("status") == "ok"]
        for n in names:
            n_err = n_und = 0
            reason = ""
            for rec in ok_recs:
                und = rec.get("metric_undefined") or {}
                metrics = rec.get("metrics") or {}
                if n in und:
                    n_und += 1
                    reason = reason or _clip(str(und[n]).splitlines()[0], 160)
                elif n in (rec.get("metric_errors") or {}) or (
                        "metric_errors" not in rec and n in metrics and metrics[n] is None):
                    n_err += 1
            if n_err:
                errors.append(f"{run.label}: {n} on {n_err} of {len(ok_recs)} reconstructed scenes")
            if n_und:
                undefined.append(f"{run.label}: {n} on {n_und} of {len(ok_recs)} reconstructed scenes ({reason})")
    out = []
    if errors:
        out.append("metric failed on some scenes (a metric error, recorded per scene; not averaged in): "
                   + "; ".join(errors))
    if undefined:
        out.append("metric undefined on some scenes (NaN with its reason, recorded per scene; a result, not "
                   "averaged in): " + "; ".join(undefined))
    return out


_COUNT_COLUMNS = [Column("scenes ok"), Column("failed"), Column("timed out")]


def _metric_names(runs: list[Run], kind: str) -> tuple[list[str], dict[str, dict[str, Any]]]:
    names: dict[str, dict[str, Any]] = {}
    for run in runs:
        for name, spec in run.specs.items():
            if spec.get("kind") == kind and name not in names:
                names[name] = spec
    return list(names), names


def metric_table(runs: list[Run], kind: str) -> Table | None:
    """The table of one metric kind for runs of one dataset; None when no run has such a metric.

    Tables other than ``full_reference`` are also None when no scene has a value.
    """
    if not runs:
        return None
    ds, split, alignment = _one_group(runs)
    names, specs = _metric_names(runs, kind)
    names.sort(key=lambda n: not specs[n].get("higher_is_better"))  # stable: higher-is-better columns first
    if not names:
        return None
    if kind != "full_reference" and not any(run.values(n) for run in runs for n in names):
        return None
    columns = [Column("method", numeric=False)]
    for n in names:
        spec = specs[n]
        columns.append(Column(n.upper(), unit=spec.get("unit", ""),
                              better="up" if spec.get("higher_is_better") else "down"))
    columns += _COUNT_COLUMNS
    split_ids = group_split(runs)
    rows = []
    for run in runs:
        row = [_method_cell(run, split_ids)]
        for n in names:
            mean, std = _stats(run.values(n))
            row.append(Cell(value=mean, std=std))
        rows.append(row + _count_cells(run, split_ids))
    for i, n in enumerate(names, start=1):
        dec = _decimals([r[i].value for r in rows])
        for r in rows:
            r[i].decimals = dec
        _mark_best(rows, i, bool(specs[n].get("higher_is_better")))
    notes = [f"mean ± std over the scenes each method reconstructed; scenes ok counted against the split's "
             f"{len(split_ids)} scene{'s' if len(split_ids) != 1 else ''}; best in each column (among the runs that cover the split) marked by the "
             "metric's direction (↑ higher is better, ↓ lower is better)"]
    notes += _run_notes(runs, split_ids)
    if any(r[i].value is None for r in rows for i in range(1, len(names) + 1)):
        notes.append("–: no value (the metric was not requested for that run, does not apply to its scenes, "
                     "or failed or was undefined on all of them)")
    notes += _metric_notes(runs, names)
    notes += _failure_notes(runs)
    prov = provenance_line(runs)
    return Table(key=kind, title=KIND_TITLES.get(kind, kind), dataset=ds, columns=columns, rows=rows,
                 notes=notes + [prov], split=split, alignment=alignment, provenance=prov)


def poses_note(runs: list[Run]) -> str | None:
    """The dagger's footnote: the marked methods read the scenes' stored poses; what those poses are.

    On generated scenes they are the ground truth; on captures (``trajectory_source.ground_truth`` false)
    an IMU-derived estimate, which the note then says, with how many scenes.
    """
    marked = [r for r in runs if r.uses_gt_poses]
    if not marked:
        return None
    recs = [(sid, rec) for r in marked for sid, rec in r.per_scene.items()]
    sids = {sid for sid, rec in recs if rec.get("poses") == "estimate"}  # a summary's per-scene record
    if not sids:
        return "† uses ground-truth poses"
    if all(rec.get("poses") == "estimate" for _, rec in recs):
        return ("† uses the scenes' stored poses, which here are IMU-derived estimates (real captures), "
                "not ground truth")
    return (f"† uses the scenes' stored poses: ground truth, except on {len(sids)} real capture(s) where "
            "they are IMU-derived estimates")


def gauge_note(runs: list[Run]) -> str | None:
    """The note on gauge alignment: which runs' scores were taken in the ground-truth frame by a fitted R0.

    A method that estimates its own trajectory works in its own world frame; the harness fits the rotation
    R0 between that trajectory and the ground truth's and re-samples the panorama into the ground-truth
    frame before scoring (``bench --gauge trajectory``, the default). Runs scored with ``--gauge none``
    although they returned a trajectory are named.
    """
    def fitted(r: Run) -> int:
        # a scored scene records the fit (a dict); a failed one only the run's option (a string)
        return sum(1 for rec in r.per_scene.values()
                   if isinstance(rec.get("gauge"), dict) and rec["gauge"].get("mode") == "trajectory")

    aligned = [r.label for r in runs if fitted(r)]
    unaligned = [r.label for r in runs if r.summary.get("gauge") == "none"
                 and any((rec.get("reconstruction") or {}).get("has_trajectory") for rec in r.per_scene.values())]
    notes = []
    if aligned:
        notes.append(f"gauge-aligned: {', '.join(aligned)} estimate their own trajectory; their panoramas are "
                     "re-sampled into the ground truth's world frame by the rotation R0 fitted between their "
                     "trajectory and the ground truth's (least squares on SO(3); R0 per scene in the result "
                     "files) before scoring")
    if unaligned:
        notes.append(f"not gauge-aligned (--gauge none): {', '.join(unaligned)}, scored in their own world frame")
    return "; ".join(notes) or None


def checkpoint_note(runs: list[Run]) -> str | None:
    """The weights of the runs whose method configuration names a checkpoint: short sha256, training dataset.

    From the method record's ``checkpoint`` (``Method.describe``): ``cnn-small: checkpoint 1a2b3c4d5e6f
    (final.safetensors, epoch 9, trained on cnn_quick: 6 train / 2 val scenes)``.
    """
    parts = []
    for r in runs:
        ck = r.method.get("checkpoint")
        if not isinstance(ck, dict) or not ck.get("sha256"):
            continue
        bits = [str(ck.get("file") or "?")] + ([f"epoch {ck['epoch']}"] if ck.get("epoch") is not None else [])
        ds = ck.get("dataset") if isinstance(ck.get("dataset"), dict) else {}
        if ds.get("name"):
            sizes = ds.get("split_sizes") if isinstance(ds.get("split_sizes"), dict) else {}
            n = " / ".join(f"{sizes[k]} {k}" for k in ("train", "val") if k in sizes)
            bits.append(f"trained on {ds['name']}" + (f": {n} scenes" if n else "")
                        + (f", manifest {short_hash(ds['manifest_sha256'])}" if ds.get("manifest_sha256") else ""))
        parts.append(f"{r.label}: checkpoint {short_hash(ck['sha256'])} ({', '.join(bits)})")
    return ("weights (sha256 of the checkpoint file, part of the run key): " + "; ".join(parts)) if parts else None


def _run_notes(runs: list[Run], split_ids: list[str]) -> list[str]:
    """The notes every table of a group carries: the dagger, gauge alignment, checkpoints, partial runs, missing."""
    notes = [n for n in (poses_note(runs), gauge_note(runs), checkpoint_note(runs)) if n]
    notes += _partial_note(runs, split_ids)
    gone = missing_from_dataset(runs)
    if gone:
        notes.append(f"{len(gone)} scene(s) of the split are missing from the dataset for every run (not generated: "
                     f"{', '.join(gone[:5])}{', ...' if len(gone) > 5 else ''}); counts and ranking leave them out")
    return notes


def _failure_notes(runs: list[Run]) -> list[str]:
    out = []
    for run in runs:
        for sid in run.scenes:
            rec = run.per_scene.get(sid) or {}
            if rec.get("status", "ok") != "ok":
                err = rec.get("error") or {}
                msg = _clip(str(err.get("message") or "").splitlines()[0], 160) if err.get("message") else ""
                out.append(f"{run.label} / {sid}: {rec.get('status')} ({err.get('type', '?')}: {msg})")
    return ["failures: " + "; ".join(out)] if out else []


def _timing_values(run: Run, key: str, stage: bool = False) -> list[float]:
    out = []
    for rec in run.per_scene.values():
        if rec.get("status") != "ok":
            continue
        tim = rec.get("timings") or {}
        v = (tim.get("stages") or {}).get(key) if stage else tim.get(key)
        if v is not None:
            out.append(float(v))
    return out


def _memory_values(run: Run) -> list[float]:
    return [float(rec["peak_memory_mb"]) for rec in run.per_scene.values()
            if rec.get("status") == "ok" and rec.get("peak_memory_mb") is not None]


def timing_table(runs: list[Run]) -> Table | None:
    """The Table-3 style timing table (seconds per scene, peak memory in MiB) for runs of one dataset."""
    if not runs:
        return None
    ds, split, alignment = _one_group(runs)
    stages: list[str] = []
    for run in runs:
        for rec in run.per_scene.values():
            for k in ((rec.get("timings") or {}).get("stages") or {}):
                if k not in stages:
                    stages.append(k)
    columns = [Column("method", numeric=False), Column("setup", "s", "down")]
    columns += [Column(s, "s", "down") for s in stages]
    columns += [Column("event I/O", "s", "down"), Column("end-to-end", "s", "down"),
                Column("peak memory", "MiB", "down"), Column("scenes ok")]
    split_ids = group_split(runs)
    rows = []
    for run in runs:
        row = [_method_cell(run, split_ids)]
        for key, stage in [("setup_s", False)] + [(s, True) for s in stages] + [("event_io_s", False),
                                                                              ("end_to_end_s", False)]:
            mean, std = _stats(_timing_values(run, key, stage))
            row.append(Cell(value=mean, std=std, decimals=None))
        mem = _memory_values(run)
        row.append(Cell(value=max(mem) if mem else None, decimals=0))
        row.append(_ok_cell(run, split_ids))
        rows.append(row)
    n = len(columns)
    _mark_best(rows, n - 3, higher=False)
    _mark_best(rows, n - 2, higher=False)
    notes = ["seconds per scene, mean ± std over the reconstructed scenes; end-to-end = from event loading "
             "to the final panorama (set-up such as loading weights not included); peak memory = the largest "
             "resident set of the method's process (max over scenes); timings depend on the machine "
             "recorded in each summary"]
    notes += _run_notes(runs, split_ids)
    prov = provenance_line(runs)
    return Table(key="timing", title="Run time and memory", dataset=ds, columns=columns, rows=rows,
                 notes=notes + [prov], split=split, alignment=alignment, provenance=prov)


def _has_values(table: Table) -> bool:
    """Whether any metric cell of a metric table has a value (the count columns aside)."""
    n = len(table.columns) - len(_COUNT_COLUMNS)
    return any(c.value is not None for row in table.rows for c in row[1:n])


def build_tables(runs: list[Run]) -> list[Table]:
    """Every table, group by group of (dataset, split, alignment) (metric kinds first, then timing).

    The full-reference table is left out when none of its cells has a value and another metric table
    exists (a dataset without ground truth); when it is the only one it stays, with its counts.
    """
    out: list[Table] = []
    for key in sorted({r.group for r in runs}):
        group = [r for r in runs if r.group == key]
        kinds = list(_KIND_ORDER) + sorted({s.get("kind") for r in group for s in r.specs.values()
                                            if s.get("kind") not in _KIND_ORDER})
        tables = [t for t in (metric_table(group, kind) for kind in kinds) if t is not None]
        if len(tables) > 1 and tables[0].key == "full_reference" and not _has_values(tables[0]):
            tables = tables[1:]  # no ground truth (real captures): the reference-free tables say it all
        out += tables
        t = timing_table(group)
        if t is not None:
            out.append(t)
    return out


# ---------------------------------------------------------------------------------------------- per scene
def per_scene_rows(runs: list[Run]) -> tuple[list[str], list[list[Any]]]:
    """A long table: one row per method x scene, every metric, the timings, peak memory and the error."""
    metrics: list[str] = []
    for kind in _KIND_ORDER:
        for run in runs:
            for n, s in run.specs.items():
                if s.get("kind") == kind and n not in metrics:
                    metrics.append(n)
    for run in runs:
        metrics += [n for n in run.specs if n not in metrics]
    header = ["dataset", "split", "alignment", "method", "gt_poses", "scene_id", "status", *metrics, "setup_s",
              "end_to_end_s",
              "event_io_s", "peak_memory_mb", "error_type", "error_message"]
    rows = []
    for run in runs:
        for sid in run.scenes:
            rec = run.per_scene.get(sid) or {}
            m = rec.get("metrics") or {}
            tim = rec.get("timings") or {}
            err = rec.get("error") or {}
            rows.append([run.dataset, run.split, run.alignment, run.label, int(run.uses_gt_poses), sid,
                         rec.get("status", "error"),
                         *[m.get(n) for n in metrics], tim.get("setup_s"), tim.get("end_to_end_s"),
                         tim.get("event_io_s"), rec.get("peak_memory_mb"), err.get("type"),
                         (err.get("message") or "").splitlines()[0] if err.get("message") else None])
    return header, rows


def per_scene_csv(runs: list[Run]) -> str:
    """The per-scene table as CSV (empty fields for missing values)."""
    header, rows = per_scene_rows(runs)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------- rendering
def _num(cell: Cell, pm: str) -> str:
    if cell.text is not None:
        return cell.text
    if cell.value is None:
        return "–"
    if cell.decimals is None:  # timings: 3 significant digits of the value, the std to the same place
        if not math.isfinite(cell.value) or cell.value == 0:
            return f"{cell.value:.3g}"
        places = max(0, 2 - math.floor(math.log10(abs(cell.value))))
        s = f"{cell.value:.{places}f}"
        return s + (f"{pm}{cell.std:.{places}f}" if cell.std is not None else "")
    s = f"{cell.value:.{cell.decimals}f}"
    if cell.std is not None:
        s += f"{pm}{cell.std:.{cell.decimals}f}"
    return s


def _header_text(col: Column, fmt: str) -> str:
    unit = f" [{col.unit}]" if col.unit else ""
    if fmt == "latex":
        arrow = {"up": r" $\uparrow$", "down": r" $\downarrow$"}.get(col.better or "", "")
        return _tex(col.text + unit) + arrow
    arrow = {"up": " ↑", "down": " ↓"}.get(col.better or "", "")
    return col.text + unit + arrow


def _rendered() -> str:
    from panoscan._version import __version__
    from panoscan.provenance import git_hash, utc_now

    return f"rendered {utc_now()} by panoscan {__version__} (git {short_hash(git_hash())})"


def to_markdown(tables: list[Table]) -> str:
    """All tables as GitHub Markdown (best in bold, † for ground-truth-pose methods).

    Each table ends with its notes, the last being its provenance line; the document starts with an HTML
    comment saying when and by which panoscan it was rendered.
    """
    parts = [f"<!-- PanoScan leaderboard, {_rendered()} -->"] if tables else []
    for t in tables:
        head = [_header_text(c, "md") for c in t.columns]
        lines = [f"### {t.heading}", "", "| " + " | ".join(head) + " |",
                 "|" + "|".join(":---" if not c.numeric else "---:" for c in t.columns) + "|"]
        for row in t.rows:
            cells = []
            for c in row:
                s = _num(c, " ± ").replace("|", "\\|") + (" †" if c.mark else "") + (" ‡" if c.partial else "")
                cells.append(f"**{s}**" if c.best else s)
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        lines += [f"- {n}" for n in t.notes]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
        "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "±": r"$\pm$", "†": r"$^\dagger$",
        "‡": r"$^\ddagger$", "↑": r"$\uparrow$", "↓": r"$\downarrow$", "–": "--"}


def _tex(s: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in str(s))


def to_latex(tables: list[Table]) -> str:
    """All tables as LaTeX ``table`` environments with booktabs rules (the preamble needs booktabs)."""
    parts = [f"% PanoScan leaderboard; needs \\usepackage{{booktabs}}; {_rendered()}"]
    for t in tables:
        spec = "".join("r" if c.numeric else "l" for c in t.columns)
        label = "-".join(re.sub(r"[^A-Za-z0-9]+", "-", x) for x in (t.dataset, t.split, t.alignment, t.key))
        lines = [f"% {t.provenance}".replace("\n", " "), r"\begin{table}[t]", r"\centering",
                 rf"\caption{{{_tex(t.heading)}}}", rf"\label{{tab:{label}}}",
                 rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
                 " & ".join(_header_text(c, "latex") for c in t.columns) + r" \\", r"\midrule"]
        for row in t.rows:
            cells = []
            for c in row:
                s = _tex(_num(c, " ± ")) + (r"$^\dagger$" if c.mark else "") + (r"$^\ddagger$" if c.partial else "")
                cells.append(rf"\textbf{{{s}}}" if c.best else s)
            lines.append(" & ".join(cells) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}"]
        if t.notes:
            lines.append(r"\par\footnotesize " + _tex(" ".join(n if n.endswith(".") else n + "." for n in t.notes)))
        lines.append(r"\end{table}")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def to_csv(table: Table) -> str:
    """One table as CSV: numbers unformatted (mean and std in separate columns)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = []
    for c in table.columns:
        name = c.text + (f" [{c.unit}]" if c.unit else "")
        head += [name, f"{name} std"] if c.numeric and c.better else [name]
    w.writerow(["dataset", "split", "alignment", *head, "best"])
    for row in table.rows:
        out: list[Any] = [table.dataset, table.split, table.alignment]
        best = []
        for col, c in zip(table.columns, row):
            if not col.numeric:
                out.append(c.text + (" †" if c.mark else "") + (" ‡" if c.partial else ""))
            elif col.better:
                out += ["" if c.value is None else repr(c.value), "" if c.std is None else repr(c.std)]
            else:
                out.append("" if c.value is None else (int(c.value) if c.decimals == 0 else repr(c.value)))
            if c.best:
                best.append(col.text)
        w.writerow(out + [";".join(best)])
    return buf.getvalue()
