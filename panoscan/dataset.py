"""The dataset folder (docs/FORMAT.md "Dataset"): manifest, splits, scene paths and records, checksums.

A dataset is a folder holding ``manifest.json``, ``splits/<split>.txt`` and ``scenes/<scene_id>.h5``. This
module is the one place that knows that layout: ``generate`` and ``capture`` write it through the atomic
writers here, ``validate``, the benchmark harness and the leaderboard read it through :func:`open_dataset`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from panoscan.errors import PanoScanError
from panoscan.format import Problem, Scene, file_sha256, validate

__all__ = ["SPLITS", "MANIFEST_SCHEMA_VERSION", "Dataset", "open_dataset", "scene_checksums", "scene_id",
           "load_manifest", "last_command", "read_json", "write_text_atomic", "write_json_atomic",
           "write_splits", "planned_ids", "validate_dataset", "verify_scene_files"]

SPLITS: tuple[str, ...] = ("train", "val", "test")
MANIFEST_SCHEMA_VERSION = 1


def scene_id(index: int) -> str:
    """The id (and file stem) of generated scene ``index``."""
    return f"scene_{int(index):06d}"


# ------------------------------------------------------------------------------------------ atomic files
def write_text_atomic(path: Path, text: str, *, tmp_suffix: str = ".tmp") -> None:
    """Write ``text`` to ``path`` through a temporary sibling renamed into place (never half-written)."""
    tmp = path.with_name(path.name + tmp_suffix)
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write a manifest-style JSON file (indent 1, non-JSON values as strings) atomically."""
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=False, default=str))


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object file's content; None when it is missing, unreadable or not an object."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def write_splits(folder: Path, members: Mapping[str, Sequence[str]]) -> None:
    """Write ``splits/<split>.txt`` (one scene id a line) for every split of ``members``."""
    (folder / "splits").mkdir(parents=True, exist_ok=True)
    for split, ids in members.items():
        write_text_atomic(folder / "splits" / f"{split}.txt", "".join(f"{i}\n" for i in ids))


# -------------------------------------------------------------------------------------------- manifest
def load_manifest(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The dataset's manifest.json, or None when there is none.

    Raises:
        PanoScanError: the manifest exists but is not readable JSON.
    """
    path = Path(folder) / "manifest.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PanoScanError(f"{path}: not a readable manifest ({exc}); move it away to start anew") from None


def last_command(manifest: Any) -> str | None:
    """The command of a dataset manifest's last run (``runs[-1].command``), None when it records none."""
    runs = manifest.get("runs") if isinstance(manifest, dict) else None
    if isinstance(runs, list) and runs and isinstance(runs[-1], dict) and runs[-1].get("command"):
        return str(runs[-1]["command"])
    return None


def planned_ids(manifest: Any) -> set[str]:
    """The scene ids a dataset's generate run plans (``n`` in its manifest); empty when unknown."""
    n = manifest.get("n") if isinstance(manifest, dict) else None
    return {scene_id(i) for i in range(n)} if isinstance(n, int) and not isinstance(n, bool) and n > 0 else set()


# --------------------------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class Dataset:
    """A dataset folder (docs/FORMAT.md): ``manifest.json``, ``splits/<split>.txt``, ``scenes/<id>.h5``."""

    root: Path
    name: str
    manifest: dict[str, Any]

    def split(self, split: str) -> list[str]:
        """The scene ids of a split, in file order.

        Raises:
            PanoScanError: the split file is missing.
        """
        path = self.root / "splits" / f"{split}.txt"
        if not path.is_file():
            have = sorted(p.stem for p in (self.root / "splits").glob("*.txt"))
            raise PanoScanError(f"{self.root}: no split {split!r} ({path} missing; splits here: "
                                f"{', '.join(have) or 'none'})")
        ids = [ln.strip() for ln in path.read_text().splitlines()]
        return [i for i in ids if i and not i.startswith("#")]

    def has_split(self, split: str) -> bool:
        """Whether ``splits/<split>.txt`` exists."""
        return (self.root / "splits" / f"{split}.txt").is_file()

    def scene_path(self, scene_id: str) -> Path:
        """Where a scene's file lives."""
        return self.root / "scenes" / f"{scene_id}.h5"

    def scene_record(self, scene_id: str) -> dict[str, Any] | None:
        """The manifest's record of a scene (``status``, ``sha256``, ...), None when it lists none."""
        scenes = self.manifest.get("scenes")
        rec = scenes.get(scene_id) if isinstance(scenes, dict) else None
        return rec if isinstance(rec, dict) else None

    def incomplete(self, scene_ids: Sequence[str]) -> list[str]:
        """The scenes of ``scene_ids`` that are not complete, in order.

        A scene is not complete when its file is missing or, when the manifest tracks each scene's status
        (``panoscan generate`` does), when the manifest does not list it as ``complete``.
        """
        scenes = self.manifest.get("scenes")
        tracked = isinstance(scenes, dict) and any(isinstance(r, dict) and "status" in r for r in scenes.values())
        out = []
        for sid in scene_ids:
            if not self.scene_path(sid).is_file():
                out.append(sid)
            elif tracked and (self.scene_record(sid) or {}).get("status") != "complete":
                out.append(sid)
        return out

    def identity(self) -> dict[str, Any]:
        """What identifies the dataset in results: name, folder, the manifest's config hash and date.

        Also the preset it was generated from and, for a ``generate --split`` folder, the splits it holds
        (``splits_generated``; None: all), which the leaderboard's provenance line shows.
        """
        return {"name": self.name, "data_dir": str(self.root.resolve()),
                "config_hash": self.manifest.get("config_hash"), "created": self.manifest.get("created"),
                "preset": self.manifest.get("preset"), "splits_generated": self.manifest.get("splits_generated")}

    def last_command(self) -> str | None:
        """The command of the manifest's last run (see :func:`last_command`)."""
        return last_command(self.manifest)


def open_dataset(data_dir: str | Path) -> Dataset:
    """Open a dataset folder (its name: the manifest's ``name``, else the folder's name).

    Raises:
        PanoScanError: the folder, its ``scenes/`` or ``splits/`` is missing, or the manifest is not JSON.
    """
    root = Path(data_dir)
    if root.exists() and not root.is_dir():
        raise PanoScanError(f"{root} is not a folder (give the dataset folder, which holds manifest.json, "
                            "splits/ and scenes/)")
    if not root.is_dir():
        raise PanoScanError(f"dataset folder {root} does not exist")
    for sub in ("scenes", "splits"):
        if not (root / sub).is_dir():
            raise PanoScanError(f"{root}: not a PanoScan dataset (no {sub}/ folder; expected manifest.json, "
                                f"splits/{{train,val,test}}.txt, scenes/<id>.h5)")
    manifest: dict[str, Any] = {}
    mpath = root / "manifest.json"
    if mpath.is_file():
        try:
            manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as exc:
            raise PanoScanError(f"{mpath}: not valid JSON ({exc})") from None
    name = str(manifest.get("name") or root.resolve().name)
    name = re.sub(r"[^A-Za-z0-9._+@-]", "_", name)
    return Dataset(root=root, name=name, manifest=manifest)


def scene_checksums(ds: Dataset, scene_ids: Sequence[str], cache: Path | None = None) -> dict[str, str]:
    """The sha256 of each scene file: the manifest's checksum when it lists one, else the file's own.

    Args:
        ds: the dataset.
        scene_ids: scenes whose files exist.
        cache: a JSON file remembering the hashes computed here, keyed by path, size and modification
            time (datasets without checksums in their manifest are then hashed once, not on every call).

    Raises:
        PanoScanError: a scene file cannot be read.
    """
    out: dict[str, str] = {}
    memo: dict[str, Any] = (read_json(cache) or {}) if cache is not None else {}
    changed = False
    for sid in scene_ids:
        rec = ds.scene_record(sid) or {}
        if rec.get("sha256") and rec.get("status", "complete") == "complete":
            out[sid] = str(rec["sha256"])
            continue
        path = ds.scene_path(sid)
        st = path.stat()
        key = str(path.resolve())
        stamp = [st.st_size, st.st_mtime_ns]
        hit = memo.get(key)
        if isinstance(hit, dict) and hit.get("stamp") == stamp and hit.get("sha256"):
            out[sid] = str(hit["sha256"])
            continue
        out[sid] = file_sha256(path)
        memo[key] = {"stamp": stamp, "sha256": out[sid]}
        changed = True
    if cache is not None and changed:
        cache.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(cache, json.dumps(memo, indent=2, default=str, allow_nan=False), tmp_suffix=".partial")
    return out


def verify_scene_files(ds: Dataset, scene_ids: Sequence[str], cache: Path | None = None
                       ) -> tuple[dict[str, str], dict[str, str]]:
    """(each scene file's own sha256, the scenes whose file does not match manifest.json's checksum, with why).

    Unlike :func:`scene_checksums` this always hashes the files (once: the ``cache`` remembers a hash by
    path, size and modification time), so a file truncated or changed after generate is caught before a
    method runs on it: a dataset error, never the method's failure.

    Raises:
        PanoScanError: a scene file cannot be read.
    """
    bare = Dataset(root=ds.root, name=ds.name, manifest={})  # no manifest: scene_checksums hashes each file
    own = scene_checksums(bare, scene_ids, cache)
    bad: dict[str, str] = {}
    for sid in scene_ids:
        want = (ds.scene_record(sid) or {}).get("sha256")
        if want and str(want) != own[sid]:
            bad[sid] = (f"{ds.scene_path(sid)}: sha256 {own[sid][:12]}... differs from manifest.json's "
                        f"{str(want)[:12]}... (the file changed or was cut after it was made; regenerate it: "
                        f"rerun {'`' + str(ds.last_command()) + '`' if ds.last_command() else 'panoscan generate'})")
    return own, bad


# ------------------------------------------------------------------------------------------ validation
def _manifest_records(man_path: Path, problems: list[Problem]) -> tuple[Any, dict[str, Any]]:
    """(manifest or None, its scene records); the problems of reading it are appended to ``problems``."""
    if not man_path.exists():
        problems.append(Problem(str(man_path), "manifest", "missing: not a dataset folder"))
        return None, {}
    try:
        manifest = json.loads(man_path.read_text())
    except (OSError, ValueError) as exc:
        problems.append(Problem(str(man_path), "manifest", f"not readable JSON ({' '.join(str(exc).split())})"))
        return None, {}
    recs = manifest.get("scenes") if isinstance(manifest, dict) else None
    if not isinstance(recs, dict):
        problems.append(Problem(str(man_path), "scenes", "missing or not a dict of scene_id -> record"))
        return manifest, {}
    return manifest, recs


def _check_listed(path: Path, sid: str, rec: dict[str, Any], checksum: bool) -> list[Problem]:
    """Problems of one scene file the manifest lists as complete (schema, checksum, id and split)."""
    found = validate(path)
    problems = list(found)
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
    return problems


def _check_splits(folder: Path, manifest: Any, records: dict[str, Any], failed_ids: list[str]) -> list[Problem]:
    """Problems of the split files against the manifest, and the unfinished-dataset note."""
    problems: list[Problem] = []
    man_path = folder / "manifest.json"
    split_dir = folder / "splits"
    in_splits: set[str] = set()
    planned = planned_ids(manifest)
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
    return problems


def validate_dataset(folder: Path, checksum: bool = True) -> tuple[list[Problem], int]:
    """Problems of a dataset folder and the number of scene files checked.

    Every scene the manifest lists as complete is validated (and its SHA-256 compared with the manifest's
    when ``checksum``); scene files the manifest does not list and split entries it does not know are
    reported too, and an unfinished or partly failed run once, with the command that finishes it.
    """
    folder = Path(folder)
    man_path = folder / "manifest.json"
    scene_dir = folder / "scenes"
    problems: list[Problem] = []
    manifest, records = _manifest_records(man_path, problems)
    listed: set[Path] = set()
    n = 0
    failed_ids: list[str] = []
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
        problems += _check_listed(path, sid, rec, checksum)
    loose = sorted(scene_dir.glob("*.h5")) if scene_dir.is_dir() else []
    if not man_path.exists():
        loose += sorted(folder.glob("*.h5"))
    for path in loose:
        if man_path.exists() and records and path.resolve() not in listed:
            problems.append(Problem(str(path), "manifest", "scene file not listed in manifest.json"))
        if not man_path.exists() or not records:
            n += 1
            problems += validate(path)
    problems += _check_splits(folder, manifest, records, failed_ids)
    return problems, n
