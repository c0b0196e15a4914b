"""Check scene files (schema v1) and datasets; print each problem as ``path: field: message``.

Each PATH is a scene file (``.h5``) or a dataset folder (``manifest.json``, ``scenes/``, ``splits/``):
for a folder, every scene the manifest lists as complete is validated and its SHA-256 compared with the
manifest's; scene files the manifest does not list and split entries it does not know are reported too.
Exit code 1 when anything is wrong. ``--json`` prints the problems as a list of {path, field, message}.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from panoscan.commands._out import emit, say

NAME = "validate"
HELP = "check scene files and datasets against the scene-file schema"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan validate``."""
    p.add_argument("paths", nargs="+", metavar="PATH", help="scene files (.h5) or dataset folders")
    p.add_argument("--no-checksum", action="store_true", help="skip comparing files with manifest checksums")


def _dataset(folder: Path, checksum: bool) -> tuple[list[Any], int]:
    """Problems of a dataset folder and the number of scene files checked."""
    from panoscan.format import Problem, Scene, file_sha256, validate

    problems: list[Any] = []
    man_path = folder / "manifest.json"
    scene_dir = folder / "scenes"
    listed: set[Path] = set()
    n = 0
    records: dict[str, Any] = {}
    manifest: Any = None
    failed_ids: list[str] = []
    if not man_path.exists():
        problems.append(Problem(str(man_path), "manifest", "missing: not a dataset folder"))
    else:
        try:
            manifest = json.loads(man_path.read_text())
        except (OSError, ValueError) as exc:
            manifest = None
            problems.append(Problem(str(man_path), "manifest", f"not readable JSON ({' '.join(str(exc).split())})"))
        if manifest is not None:
            recs = manifest.get("scenes") if isinstance(manifest, dict) else None
            if not isinstance(recs, dict):
                problems.append(Problem(str(man_path), "scenes", "missing or not a dict of scene_id -> record"))
            else:
                records = recs
    for sid, rec in sorted(records.items()):
        if not isinstance(rec, dict):
            problems.append(Problem(str(man_path), f"scenes/{sid}", "record is not a dict"))
            continue
        status = rec.get("status")
        path = folder / str(rec.get("file") or f"scenes/{sid}.h5")
        listed.add(path.resolve())
        if status == "failed":
            failed_ids.append(sid)  # reported once below, with the unfinished ones
            continue
        if status != "complete":
            problems.append(Problem(str(man_path), f"scenes/{sid}.status",
                                    f"{status!r}, expected 'complete' or 'failed'"))
            continue
        if not path.exists():
            problems.append(Problem(str(path), "file", "listed as complete in manifest.json but missing"))
            continue
        n += 1
        found = validate(path)
        problems += found
        if checksum and rec.get("sha256"):
            sha = file_sha256(path)
            if sha != rec["sha256"]:
                problems.append(Problem(str(path), "sha256", f"{sha[:16]}... differs from manifest.json's "
                                                             f"{str(rec['sha256'])[:16]}..."))
        if not any(p.field == "file" for p in found):
            try:
                with Scene(path) as sc:
                    attrs = sc.attrs
                got, got_split, want_split = attrs.get("scene_id"), attrs.get("split"), rec.get("split")
                if got is not None and got != sid:
                    problems.append(Problem(str(path), "attrs/scene_id", f"{got!r}, manifest.json says {sid!r}"))
                if want_split is not None and got_split != want_split:
                    problems.append(Problem(str(path), "attrs/split",
                                            f"{got_split!r}, manifest.json says {want_split!r}"))
            except Exception:  # noqa: BLE001 - validate() has reported why the file is unreadable
                pass
    loose = sorted(scene_dir.glob("*.h5")) if scene_dir.is_dir() else []
    if not man_path.exists():
        loose += sorted(folder.glob("*.h5"))
    if loose:
        for path in loose:
            if man_path.exists() and records and path.resolve() not in listed:
                problems.append(Problem(str(path), "manifest", "scene file not listed in manifest.json"))
            if not man_path.exists() or not records:
                n += 1
                problems += validate(path)
    split_dir = folder / "splits"
    in_splits: set[str] = set()
    planned = _planned_ids(manifest)
    not_yet: list[str] = []
    if (records or planned) and split_dir.is_dir():
        for sp in sorted(split_dir.glob("*.txt")):
            for line_no, sid in enumerate(sp.read_text().split(), 1):
                in_splits.add(sid)
                rec = records.get(sid)
                if rec is None and sid in planned:
                    not_yet.append(sid)  # a planned scene of an unfinished run: reported once below
                elif rec is None:
                    problems.append(Problem(str(sp), f"line {line_no}", f"{sid!r} is not in manifest.json"))
                elif isinstance(rec, dict) and rec.get("split") not in (None, sp.stem):
                    problems.append(Problem(str(sp), f"line {line_no}",
                                            f"{sid!r} is in split {rec.get('split')!r} in manifest.json"))
    if not_yet or failed_ids:
        from panoscan.generate import last_command

        cmd = last_command(manifest)
        parts = [f"{len(not_yet)} are not generated yet (e.g. {min(not_yet)})"] if not_yet else []
        if failed_ids:
            err = str(records[min(failed_ids)].get("error") or "?").splitlines()[0][:200]
            parts.append(f"{len(failed_ids)} failed (e.g. {min(failed_ids)}: {err})")
        of = f"of the {len(planned)} planned scenes, " if planned else ""
        problems.append(Problem(str(man_path), "scenes", (
            f"incomplete: {of}{' and '.join(parts)}; rerun " + (f"`{cmd}`" if cmd else "the same generate command")
            + " to finish")))
    if records:
        for sid, rec in sorted(records.items()):
            if isinstance(rec, dict) and rec.get("status") == "complete" and sid not in in_splits:
                problems.append(Problem(str(split_dir), sid, "complete scene is in no split file"))
    return problems, n


def _planned_ids(manifest: Any) -> set[str]:
    """The scene ids a dataset's generate run plans (``n`` in its manifest); empty when unknown."""
    from panoscan.generate import scene_id

    n = manifest.get("n") if isinstance(manifest, dict) else None
    return {scene_id(i) for i in range(n)} if isinstance(n, int) and not isinstance(n, bool) and n > 0 else set()


def run(args: argparse.Namespace) -> int:
    """Validate every path; exit 1 when any problem is found."""
    from panoscan.format import Problem, validate

    problems: list[Any] = []
    n = 0
    for raw in args.paths:
        path = Path(raw)
        if path.is_dir():
            found, k = _dataset(path, not args.no_checksum)
            n += k
        elif not path.exists():
            found = [Problem(str(path), "file", "no such file or folder")]
        else:
            found = validate(path)
            n += 1
        problems += found
        if not args.json:
            for p in found:
                print(str(p))
    if args.json:
        emit(args, [p.to_dict() for p in problems])
    say(args, f"{n} scene file(s) checked: " + (f"{len(problems)} problem(s)" if problems else "all valid"))
    return 1 if problems else 0
