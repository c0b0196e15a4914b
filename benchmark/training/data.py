"""The training data of a dataset folder: its train and val scenes, and the identity a checkpoint records."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from panoscan.dataset import open_dataset, scene_checksums
from panoscan.errors import PanoScanError

__all__ = ["SceneRef", "TrainingData", "training_data"]


@dataclass(frozen=True)
class SceneRef:
    """One scene of a split: its id, file and sha256 (the manifest's when it lists one, else the file's)."""

    scene_id: str
    path: Path
    sha256: str


@dataclass(frozen=True)
class TrainingData:
    """A dataset folder's train and val scenes.

    Attributes:
        root: the dataset folder.
        name: the dataset's name.
        train, val: the split's scenes in file order.
        identity: what a checkpoint records of it: name, folder, ``manifest_sha256`` (of manifest.json's
            bytes), the manifest's ``config_hash`` and the split sizes.
    """

    root: Path
    name: str
    train: tuple[SceneRef, ...]
    val: tuple[SceneRef, ...]
    identity: dict[str, Any]


def training_data(data_dir: str | os.PathLike[str], *, require_val: bool = True) -> TrainingData:
    """Open a dataset folder's train and val splits for training.

    Args:
        data_dir: the dataset folder (``manifest.json``, ``splits/``, ``scenes/``).
        require_val: refuse a dataset without val scenes (per-epoch validation needs them).

    Raises:
        PanoScanError: not a dataset folder, an empty train (or val) split, or a listed scene that is missing
            or not complete.
    """
    ds = open_dataset(Path(data_dir))
    refs: dict[str, tuple[SceneRef, ...]] = {}
    sizes: dict[str, int] = {}
    for split in ("train", "val"):
        ids = ds.split(split) if ds.has_split(split) else []
        bad = ds.incomplete(ids)
        if bad:
            raise PanoScanError(f"{ds.root}: {len(bad)} {split} scene(s) are missing or not complete "
                                f"({', '.join(bad[:5])}); finish the dataset with its generate command first")
        sha = scene_checksums(ds, ids)
        refs[split] = tuple(SceneRef(i, ds.scene_path(i), sha[i]) for i in ids)
        sizes[split] = len(ids)
    if not refs["train"]:
        raise PanoScanError(f"{ds.root}: the train split is empty; training needs train scenes "
                            "(generate a dataset with train scenes, e.g. `panoscan generate --preset quick`)")
    if require_val and not refs["val"]:
        raise PanoScanError(f"{ds.root}: the val split is empty; per-epoch validation needs val scenes")
    mpath = ds.root / "manifest.json"
    identity = {"name": ds.name, "data_dir": str(ds.root.resolve()),
                "manifest_sha256": hashlib.sha256(mpath.read_bytes()).hexdigest() if mpath.is_file() else None,
                "config_hash": ds.manifest.get("config_hash"), "split_sizes": sizes}
    return TrainingData(root=ds.root, name=ds.name, train=refs["train"], val=refs["val"], identity=identity)
