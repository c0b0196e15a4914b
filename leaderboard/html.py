"""The leaderboard as one self-contained HTML page: sortable tables and a qualitative grid.

Everything is inline (CSS, a few lines of vanilla JS, images as base64 ``data:`` URIs), so the file can be
mailed or published as is. Tables sort by clicking a header; ``#sort=TABLE_ID:COLUMN:asc|desc`` in the URL
sorts on load (several, comma-separated). The grid shows, for each chosen scene, the ground truth, the
event image and every method's reconstruction, each with a crop box drawn on it and the crop enlarged
beneath. The crop is the window of the ground truth (else the event image) with the largest variance
inside the scanned region. A method's image is shown only for scenes its run reconstructed (status ``ok``
in its summary); a failed, timed-out or absent scene gets a placeholder saying so, never an older file.
Each (dataset, split, alignment) group has its own section, tables and grid.

The ground truth comes from ``data_dir`` when given, else from the results' ``_scenes/<id>/gt.png``; either
is used only when it is of the scene file the runs scored: ``data_dir``'s scene checksums (its manifest's,
else the files') must match those the results record (for results without checksums, schema 2, the
dataset's name must match), or :func:`render_html` raises; a stored ``gt.png`` made from another scene file
(its ``scene.json``) is not shown. Unknown ``scenes`` ids raise, with the ids the runs have.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import numpy as np

from leaderboard.results import Run
from leaderboard.tables import Cell, Table, _header_text, _num, build_tables
from panoscan.dataset import open_dataset, read_json, scene_checksums
from panoscan.errors import PanoScanError, UnknownNameError, did_you_mean
from panoscan.provenance import short_hash

__all__ = ["render_html", "choose_crop", "check_scenes", "check_data_dir", "DEFAULT_GRID_SCENES"]

DEFAULT_GRID_SCENES = 3

#: Tables with more columns than this (a timing table with many stages) get smaller type and padding.
_DENSE_COLUMNS = 9

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1.5em;color:#222}
h1{font-size:1.5em}h2{font-size:1.25em;margin-top:2em}h3{font-size:1.05em;margin-top:1.5em}
table.lb{border-collapse:collapse;margin:.5em 0;font-size:.92em;max-width:100%}
table.lb th,table.lb td{padding:.3em .5em;border-bottom:1px solid #ddd;text-align:right;white-space:normal}
table.lb td span.n{white-space:nowrap}
table.lb.dense{font-size:.8em}table.lb.dense th,table.lb.dense td{padding:.25em .3em}
table.lb th,table.lb td:first-child{overflow-wrap:break-word}
table.lb th:first-child,table.lb td:first-child{text-align:left}
table.lb thead th{border-bottom:2px solid #444;cursor:pointer;user-select:none;vertical-align:bottom}
table.lb thead th[aria-sort=ascending]::after{content:" \\25B2"}
table.lb thead th[aria-sort=descending]::after{content:" \\25BC"}
td.best{font-weight:bold;background:#eef6ee}
ul.notes{font-size:.85em;color:#555;overflow-wrap:anywhere}
table.grid{border-collapse:collapse;table-layout:fixed;width:100%}table.grid td{vertical-align:top;padding:3px}
table.grid th{font-size:.85em;vertical-align:bottom;padding:3px;overflow-wrap:anywhere}
table.grid th:first-child,table.grid td:first-child{width:6em;overflow-wrap:anywhere}
.scroll{overflow-x:auto}
figure{margin:0;width:100%;max-width:480px}figure img{display:block;width:100%;image-rendering:pixelated}
figure img.crop{margin-top:3px}
figcaption{font-size:.78em;color:#444;text-align:center;white-space:normal;overflow-wrap:anywhere}
.meta{font-size:.8em;color:#666;overflow-wrap:anywhere}
div.ph{width:100%;max-width:480px;aspect-ratio:2/1;display:flex;align-items:center;justify-content:center;background:#f4f4f4;
color:#a33;border:1px dashed #caa;font-size:.9em;overflow-wrap:anywhere;text-align:center}
"""

_JS = r"""
(function(){
  function key(cell){
    var v = cell.getAttribute('data-v');
    if (v !== null && v !== '') return parseFloat(v);
    return null;
  }
  function sortTable(t, col, dir){
    var tb = t.tBodies[0], rows = Array.prototype.slice.call(tb.rows);
    var numeric = t.tHead.rows[0].cells[col].getAttribute('data-numeric') === '1';
    rows.sort(function(a, b){
      var ca = a.cells[col], cb = b.cells[col];
      if (numeric){
        var x = key(ca), y = key(cb);
        if (x === null && y === null) return 0;
        if (x === null) return 1;
        if (y === null) return -1;
        return dir === 'asc' ? x - y : y - x;
      }
      var s = ca.textContent.localeCompare(cb.textContent);
      return dir === 'asc' ? s : -s;
    });
    rows.forEach(function(r){ tb.appendChild(r); });
    var ths = t.tHead.rows[0].cells;
    for (var i = 0; i < ths.length; i++) ths[i].removeAttribute('aria-sort');
    ths[col].setAttribute('aria-sort', dir === 'asc' ? 'ascending' : 'descending');
    t.setAttribute('data-sorted', col + ':' + dir);
  }
  document.querySelectorAll('table.sortable').forEach(function(t){
    var ths = t.tHead.rows[0].cells;
    for (var i = 0; i < ths.length; i++) (function(col){
      ths[col].addEventListener('click', function(){
        var cur = t.getAttribute('data-sorted') || '';
        var better = ths[col].getAttribute('data-better');
        var dir = better === 'down' ? 'asc' : 'desc';
        if (ths[col].getAttribute('data-numeric') !== '1') dir = 'asc';
        if (cur === col + ':' + dir) dir = dir === 'asc' ? 'desc' : 'asc';
        sortTable(t, col, dir);
      });
    })(i);
  });
  var m = /(?:^#|[#&])sort=([^&]*)/.exec(window.location.hash || '');
  if (m) decodeURIComponent(m[1]).split(',').forEach(function(spec){
    var p = spec.split(':'), t = document.getElementById(p[0]);
    if (t && p.length >= 2) sortTable(t, parseInt(p[1], 10), p[2] === 'asc' ? 'asc' : 'desc');
  });
  document.body.setAttribute('data-ready', '1');
})();
"""


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", s).strip("-").lower() or "x"


def table_id(t: Table) -> str:
    """The element id of a table (``t-<dataset>-<split>-<alignment>-<key>``), usable in ``#sort=``."""
    return f"t-{_slug(t.dataset)}-{_slug(t.split)}-{_slug(t.alignment)}-{_slug(t.key)}"


def _breakable(text: str, after: str = "_-@+/") -> str:
    """``text`` escaped, with a line-break opportunity after each of the characters ``after``.

    Long stage names and run labels (``tracking_and_mapping``, ``e2pano-gtpose@gauge-none``) then wrap at
    their parts instead of widening a column (or, in the grid's fixed layout, running into the next one),
    and a column is never narrower than its longest part (no word cut in the middle).
    """
    return re.sub(f"([{re.escape(after)}])", r"\1<wbr>", html.escape(text))


def _number_html(c: Cell) -> str:
    """A cell's number; ``value ± std`` as two unbreakable parts, so a narrow column wraps before the ±."""
    text = _num(c, " ± ")
    if c.text is None and c.value is not None and c.std is not None and " ± " in text:
        value, std = text.split(" ± ", 1)
        return f'<span class="n">{html.escape(value)}</span> <span class="n">± {html.escape(std)}</span>'
    return html.escape(text)


def _cell_html(c: Cell) -> str:
    # a run label breaks after - @ + (not _, nor the / of "2/3"); the text itself is unchanged
    text = (_breakable(c.text, "-@+") if c.text is not None else _number_html(c)) + (" &dagger;" if c.mark else "") + (" &Dagger;" if c.partial else "")
    attrs = ""
    if c.value is not None:
        attrs += f' data-v="{c.value!r}"'
    if c.best:
        attrs += ' class="best"'
    return f"<td{attrs}>{text}</td>"


def _table_html(t: Table) -> str:
    head = "".join(
        f'<th data-numeric="{int(c.numeric)}" data-better="{c.better or ""}" title="click to sort">'
        f"{_breakable(_header_text(c, 'html'))}</th>" for c in t.columns)
    body = "\n".join("<tr>" + "".join(_cell_html(c) for c in row) + "</tr>" for row in t.rows)
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in t.notes)
    dense = " dense" if len(t.columns) > _DENSE_COLUMNS else ""  # many stages: smaller type to fit the window
    return (f"<h3 title=\"{html.escape(t.heading)}\">{html.escape(t.title)}</h3>\n<div class=\"scroll\"><table class=\"lb sortable{dense}\" "
            f"id=\"{table_id(t)}\"><thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody></table></div>\n"
            f"<ul class=\"notes\">{notes}</ul>")


# ------------------------------------------------------------------------------------------------- images
def _png_uri(img: np.ndarray) -> str:
    import cv2

    a = img[..., ::-1] if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise PanoScanError(f"cannot encode an image of shape {img.shape}")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _read_png(path: Path | None) -> np.ndarray | None:
    if path is None or not path.is_file():
        return None
    from panoscan.images import read_png

    try:
        img = read_png(path)
    except PanoScanError:
        return None
    return img if img.ndim == 2 else img.mean(axis=2).astype(np.uint8)


def choose_crop(ref: np.ndarray, valid: np.ndarray | None = None, size: int | None = None
                ) -> tuple[int, int, int, int]:
    """The square window ``(row, col, h, w)`` of the largest variance of ``ref`` where ``valid`` holds.

    Windows are scored by variance times the valid fraction, on a grid of quarter-window steps; the side is
    a quarter of the image height (at least 8 pixels) unless given.
    """
    r = np.asarray(ref, dtype=np.float64)
    h, w = r.shape[:2]
    s = int(size or max(8, h // 4))
    s = max(1, min(s, h, w))
    v = np.ones((h, w)) if valid is None else np.asarray(valid, dtype=np.float64)

    def integral(a: np.ndarray) -> np.ndarray:
        return np.pad(a.cumsum(0).cumsum(1), ((1, 0), (1, 0)))

    i1, i2, iv = integral(r), integral(r * r), integral(v)
    step = max(1, s // 4)
    best, pos = -1.0, (0, 0)
    n = float(s * s)
    for i in range(0, h - s + 1, step):
        for j in range(0, w - s + 1, step):
            def box(a: np.ndarray) -> float:
                return float(a[i + s, j + s] - a[i, j + s] - a[i + s, j] + a[i, j])
            mean = box(i1) / n
            var = max(box(i2) / n - mean * mean, 0.0)
            score = var * box(iv) / n
            if score > best:
                best, pos = score, (i, j)
    return pos[0], pos[1], s, s


def _boxed(img: np.ndarray, crop: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(the image as RGB with the crop box drawn in red, the enlarged crop)."""
    i, j, ch, cw = crop
    rgb = np.repeat(img[..., None], 3, axis=2).copy()
    t = 1 if img.shape[0] < 256 else 2
    red = np.array([230, 30, 30], dtype=np.uint8)
    i0, i1 = max(i - t, 0), min(i + ch + t, img.shape[0])
    j0, j1 = max(j - t, 0), min(j + cw + t, img.shape[1])
    rgb[i0:i0 + t, j0:j1] = red
    rgb[i1 - t:i1, j0:j1] = red
    rgb[i0:i1, j0:j0 + t] = red
    rgb[i0:i1, j1 - t:j1] = red
    zoom = max(1, 256 // max(ch, cw))
    patch = img[i:i + ch, j:j + cw]
    return rgb, np.repeat(np.repeat(patch, zoom, axis=0), zoom, axis=1)


def _stored_gt_matches(runs: list[Run], scene_id: str) -> bool:
    """Whether ``_scenes/<id>/gt.png`` was made from the scene file the runs scored (unknown: assumed so)."""
    import json

    try:
        made_from = json.loads((runs[0].scenes_dir / scene_id / "scene.json").read_text()).get("scene_sha256")
    except (OSError, ValueError, AttributeError):
        made_from = None
    scored = {r.scene_sha256(scene_id) for r in runs} - {None}
    return not made_from or not scored or made_from in scored


def _gt_image(runs: list[Run], scene_id: str, data_dir: Path | None
              ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(GT luma uint8, GT mask) from the dataset when given, else from the results' _scenes/ folder."""
    if data_dir is not None:
        path = Path(data_dir) / "scenes" / f"{scene_id}.h5"
        if path.is_file():
            from panoscan.format import Scene as SceneFile
            from panoscan.images import to_u8

            try:
                with SceneFile(path) as f:
                    return to_u8(np.asarray(f.gt_luma)), np.asarray(f.gt_mask).astype(bool)
            except Exception:  # a grid image is optional: fall back to the stored one
                pass
    if not _stored_gt_matches(runs, scene_id):
        return None, None  # made from another scene file (a regenerated dataset): not this run's truth
    return _read_png(runs[0].scenes_dir / scene_id / "gt.png"), None


def _caption(run: Run, scene_id: str) -> str:
    rec = run.per_scene.get(scene_id) or {}
    if rec.get("status") != "ok":
        return f"{rec.get('status', 'missing')}"
    values = rec.get("metrics") or {}
    for kind in ("full_reference", "reference_free"):  # the ground-truth scores, else the reference-free ones
        parts = [f"{name.upper()} {values[name]:.3g}" for name, spec in run.specs.items()
                 if spec.get("kind") == kind and values.get(name) is not None]
        if parts:
            return ", ".join(parts)
    return "no metric value"


_STATUS_TEXT = {"error": "failed", "timeout": "timed out", "missing": "not in this run"}


def _placeholder(run: Run, scene_id: str) -> str:
    status = run.status(scene_id)
    what = _STATUS_TEXT.get(status, status) if status != "ok" else "no stored image"
    rec = run.per_scene.get(scene_id) or {}
    err = rec.get("error") or {}
    why = f" ({err.get('type')})" if status in ("error", "timeout") and err.get("type") else ""
    cap = f"{run.label}: {what}{why}"
    return (f"<td class=\"method missing\" data-status=\"{html.escape(status)}\"><div class=\"ph\">"
            f"{html.escape(what + why)}</div><figcaption>{html.escape(cap)}</figcaption></td>")


def _grid_html(runs: list[Run], scenes: list[str] | None, data_dir: Path | None, n_default: int) -> str:
    ds = runs[0].dataset
    gid = "-".join(_slug(x) for x in runs[0].group)
    if scenes:
        chosen = [s for s in scenes if any(s in r.per_scene for r in runs)]
        if not chosen:
            return (f"<p class=\"meta\">None of the chosen scenes ({html.escape(', '.join(scenes))}) is in the runs "
                    f"of {html.escape(ds)}/{html.escape(runs[0].split)}.</p>")
    else:
        order: list[str] = []
        for r in runs:
            order += [s for s in r.scenes if s not in order and r.image(s) is not None]
        chosen = order[:n_default]
    if not chosen:
        return f"<p class=\"meta\">No reconstructions stored for the qualitative grid of {html.escape(ds)}.</p>"
    head = "<tr><th>scene</th><th>ground truth</th><th>events</th>" + "".join(
        f"<th>{_breakable(r.label)}{' &dagger;' if r.uses_gt_poses else ''}</th>" for r in runs) + "</tr>"
    rows = []
    for sid in chosen:
        gt, gt_mask = _gt_image(runs, sid, data_dir)
        events = _read_png(runs[0].scenes_dir / sid / "events.png")
        signed = (read_json(runs[0].scenes_dir / sid / "scene.json") or {}).get("events") == "signed"
        recons = [_read_png(r.image(sid)) for r in runs]
        ref = gt if gt is not None else events if events is not None else next(
            (x for x in recons if x is not None), None)
        cells = [f"<td><b>{html.escape(sid)}</b></td>"]
        if ref is None:
            rows.append("<tr>" + cells[0] + "<td colspan=\"99\">no images</td></tr>")
            continue
        no_event = 128 if signed else 0  # a signed map is mid-grey where nothing happened
        valid = gt_mask if gt_mask is not None else (np.abs(events.astype(np.int16) - no_event) > 1) \
            if events is not None else None
        crop = choose_crop(ref.astype(np.float64) / 255.0, valid)
        for k, (img, cap, cls) in enumerate([(gt, "ground truth", "gt"), (events, "net polarity (signed events)" if signed else "accumulated events", "events")]
                                            + [(img, f"{r.label}: {_caption(r, sid)}", "method")
                                               for r, img in zip(runs, recons)]):
            if cls == "method" and img is None:
                cells.append(_placeholder(runs[k - 2], sid))
                continue
            if img is None or img.shape != ref.shape:
                cells.append(f"<td class=\"{cls}\"><figcaption>{html.escape(cap)}: not available</figcaption></td>")
                continue
            full, zoom = _boxed(img, crop)
            cells.append(f"<td class=\"{cls}\"><figure><img class=\"full\" alt=\"{html.escape(cap)}\" "
                         f"src=\"{_png_uri(full)}\"><img class=\"crop\" alt=\"crop of {html.escape(cap)}\" "
                         f"src=\"{_png_uri(zoom)}\"><figcaption>{html.escape(cap)}</figcaption></figure></td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    return (f"<h3>Qualitative comparison</h3><p class=\"meta\">red box: the crop enlarged below each "
            f"panorama</p>\n<div class=\"scroll\"><table class=\"grid\" id=\"grid-{gid}\">{head}\n"
            + "\n".join(rows) + "</table></div>")


def _meta_html(runs: list[Run]) -> str:
    items = []
    for r in runs:
        p = r.summary.get("provenance") or {}
        mach = (p.get("machine") or {}).get("node", "?")
        items.append(f"<li>{html.escape(r.label)} on {html.escape(r.dataset)}/{html.escape(str(r.summary.get('split')))}: "
                     f"panoscan {html.escape(str(p.get('panoscan_version', '?')))}, git "
                     f"{html.escape(short_hash(p.get('git_hash')))}, {html.escape(str(mach))}, "
                     f"{html.escape(str(p.get('created', '?')))}, alignment "
                     f"{html.escape(str(r.summary.get('alignment', '?')))}</li>")
    return "<ul class=\"meta\">" + "".join(items) + "</ul>"


def check_scenes(runs: list[Run], scenes: list[str]) -> None:
    """Refuse grid scene ids that no run has.

    Raises:
        UnknownNameError: naming the unknown id and the ids the runs have.
    """
    known: list[str] = []
    for r in runs:
        known += [s for s in r.scenes if s not in known]
    for sid in scenes:
        if sid not in known:
            shown = ", ".join(known[:10]) + (f", ... ({len(known)} in all)" if len(known) > 10 else "")
            raise UnknownNameError(f"scene {sid!r} is in none of the runs{did_you_mean(sid, known)} (their "
                                   f"scenes: {shown or 'none'})")


def _dataset_checksums(data_dir: Path, scene_ids: list[str], results_root: Path
                       ) -> tuple[str, dict[str, str | None]]:
    """(the dataset's name, scene id -> sha256 of its file or None when absent) of a dataset folder.

    Hashes the bench run computed (for scene files whose manifest lists none) come from its cache in
    ``results_root/.cache/<dataset>/checksums.json``, so a page does not hash every scene file again.
    """
    ds = open_dataset(data_dir)
    present = [sid for sid in scene_ids if ds.scene_path(sid).is_file()]
    sums: dict[str, str | None] = dict.fromkeys(scene_ids)
    sums.update(scene_checksums(ds, present, results_root / ".cache" / ds.name / "checksums.json"))
    return ds.name, sums


def check_data_dir(runs: list[Run], data_dir: str | Path, scenes: list[str]) -> list[tuple[str, str, str]]:
    """The groups whose ground truth ``data_dir`` holds, after checking it against what the runs scored.

    A group uses the folder when it is of the same dataset (same name) or holds the very scene files the
    runs scored (a renamed copy); a same-named folder whose scene files differ from the recorded checksums
    is refused, as is a folder that matches no group.

    Args:
        runs: the loaded runs.
        data_dir: the dataset folder given for ground-truth images.
        scenes: the grid's scene ids (all of the runs' scenes when empty).

    Raises:
        PanoScanError: the folder is not a dataset, lacks a grid scene, or is not the dataset of the results.
    """
    ids: list[str] = []
    for r in runs:
        ids += [s for s in (scenes or r.scenes) if s in r.per_scene and s not in ids]
    name, sums = _dataset_checksums(Path(data_dir), ids, runs[0].scenes_dir.parent.parent)
    used: list[tuple[str, str, str]] = []
    for key in sorted({r.group for r in runs}):
        group = [r for r in runs if r.group == key]
        recorded = [(r, sid, r.scene_sha256(sid)) for r in group for sid in ids if sid in r.per_scene]
        checked = [(r, sid, sha) for r, sid, sha in recorded if sha is not None]
        same_files = bool(checked) and all(sums.get(sid) == sha for _, sid, sha in checked)
        if key[0] != name and not same_files:
            continue  # another dataset's group: its stored images are used
        for r, sid, sha in recorded:
            if sums.get(sid) is None:
                raise PanoScanError(f"--data {data_dir}: scene {sid!r} of the results ({r.label}, {r.dataset}/"
                                    f"{r.split}) is not in that dataset (no complete scene file)")
            if sha is not None and sums[sid] != sha:
                raise PanoScanError(f"--data {data_dir} does not match the results: run {r.label!r} scored scene "
                                    f"{sid!r} from a file with sha256 {sha[:12]}..., {data_dir} has "
                                    f"{str(sums[sid])[:12]}... (another dataset of the name {name!r}, or "
                                    "regenerated since): give the dataset the results were made on, or rerun "
                                    "`panoscan bench` on this one")
        used.append(key)
    if not used:
        have = ", ".join(sorted({r.dataset for r in runs}))
        raise PanoScanError(f"--data {data_dir} is dataset {name!r}, which matches none of the results (their "
                            f"datasets: {have}; scene checksums differ or are not recorded): give the dataset "
                            "the results were made on")
    return used


def render_html(runs: list[Run], scenes: list[str] | None = None, data_dir: str | Path | None = None,
                grid_scenes: int = DEFAULT_GRID_SCENES, title: str = "PanoScan leaderboard") -> str:
    """The whole page as a string.

    Args:
        runs: the loaded runs (any number of datasets).
        scenes: scene ids of the qualitative grid (default: the first ``grid_scenes`` with images).
        data_dir: the dataset folder, for ground-truth images and masks (else the harness's stored gt.png);
            checked against the scene checksums the results record (:func:`check_data_dir`).
        grid_scenes: how many scenes the grid shows by default.
        title: the page title.

    Raises:
        PanoScanError: no runs; ``data_dir`` is not the dataset the results were made on.
        UnknownNameError: a ``scenes`` id that no run has.
    """
    if not runs:
        raise PanoScanError("no results to show")
    if scenes:
        check_scenes(runs, scenes)
    data_groups = check_data_dir(runs, data_dir, list(scenes or [])) if data_dir else []
    tables = build_tables(runs)
    body = [f"<h1>{html.escape(title)}</h1>"]
    for key in sorted({r.group for r in runs}):
        group = [r for r in runs if r.group == key]
        ds, split, alignment = key
        body.append(f"<h2>{html.escape(ds)}: split {html.escape(split)}, alignment {html.escape(alignment)}</h2>")
        body += [_table_html(t) for t in tables if (t.dataset, t.split, t.alignment) == key]
        body.append(_grid_html(group, scenes, Path(data_dir) if data_dir and key in data_groups else None,
                               grid_scenes))
        body.append("<h3>Runs</h3>" + _meta_html(group))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>\n<body>\n"
            + "\n".join(body) + f"\n<script>{_JS}</script>\n</body></html>\n")
