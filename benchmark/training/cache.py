"""Per-scene caches of what a learned method derives from a scene's events (event voxels, event images...).

An entry is keyed by the scene file's sha256, the derivation's name and a hash of the derivation's
configuration: ``<scene_id>-<sha16>-<derivation>-<cfg12>.npz`` in the cache folder, holding the arrays and a
``__key__`` JSON record. When the scene file or the configuration changes the key changes, the entry is
built again and the stale entries of that scene and derivation are removed. Writes are atomic; an
unreadable entry is rebuilt. Arrays are loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["SceneCache", "config_hash"]

_KEY = "__key__"
_SAFE = str.maketrans({c: "_" for c in "/\\: "})


def config_hash(config: Any) -> str:
    """A stable hash of a derivation's configuration (a dataclass or a JSON-able mapping)."""
    import dataclasses

    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    text = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


class SceneCache:
    """A folder of derived per-scene arrays.

    Args:
        cache_dir: the folder (created on the first write).

    Attributes:
        hits, builds: how many :meth:`get` calls found an entry and how many built one.
    """

    def __init__(self, cache_dir: str | os.PathLike[str]) -> None:
        self.root = Path(cache_dir)
        self.hits = 0
        self.builds = 0
        self._sha: dict[tuple[str, int, int], str] = {}

    def scene_sha256(self, scene_path: str | os.PathLike[str]) -> str:
        """The sha256 of a scene file (memoised per path, size and modification time)."""
        from panoscan.format import file_sha256

        p = Path(scene_path)
        st = p.stat()
        key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
        if key not in self._sha:
            self._sha[key] = file_sha256(p)
        return self._sha[key]

    def path(self, scene_id: str, scene_sha256: str, derivation: str, config: Any) -> Path:
        """Where the entry of this (scene, derivation, configuration) lives."""
        if not derivation or derivation != derivation.translate(_SAFE) or "-" in derivation:
            raise PanoScanError(f"cache derivation name {derivation!r} must be non-empty, without '-', '/', ':' "
                                "or spaces")
        sid = str(scene_id).translate(_SAFE)
        return self.root / f"{sid}-{scene_sha256[:16]}-{derivation}-{config_hash(config)[:12]}.npz"

    def get(self, scene_id: str, scene_path: str | os.PathLike[str], derivation: str, config: Any,
            build: Callable[[], Mapping[str, np.ndarray]], *, scene_sha256: str | None = None) -> dict[str, np.ndarray]:
        """The cached arrays, built by ``build()`` and stored when missing, stale or unreadable.

        Args:
            scene_id: names the entry file.
            scene_path: the scene file (hashed unless ``scene_sha256`` is given, e.g. from the manifest).
            derivation: the derivation's name (e.g. ``"voxel"``).
            config: its configuration (dataclass or JSON-able mapping); part of the key.
            build: computes the arrays (name -> numpy array) from the scene.
            scene_sha256: the scene file's sha256 when already known.

        Returns:
            name -> array (fresh arrays: changing them changes nothing in the cache).
        """
        sha = scene_sha256 or self.scene_sha256(scene_path)
        path = self.path(scene_id, sha, derivation, config)
        want = {"scene_sha256": sha, "derivation": derivation, "config_sha256": config_hash(config)}
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    if json.loads(str(z[_KEY])) == want:
                        self.hits += 1
                        return {k: z[k] for k in z.files if k != _KEY}
            except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError):
                pass  # unreadable or foreign: rebuilt below
        arrays = {str(k): np.asarray(v) for k, v in build().items()}
        if _KEY in arrays:
            raise PanoScanError(f"cache derivation {derivation!r} returned the reserved array name {_KEY!r}")
        self.root.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".partial", dir=self.root)
        os.close(fd)
        try:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays, **{_KEY: np.asarray(json.dumps(want, sort_keys=True))})
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        sid = str(scene_id).translate(_SAFE)
        stale = re.compile(re.escape(sid) + r"-[0-9a-f]{16}-" + re.escape(derivation) + r"-[0-9a-f]{12}\.npz")
        for old in self.root.glob(f"{glob.escape(sid)}-*.npz"):
            if old != path and stale.fullmatch(old.name):
                old.unlink(missing_ok=True)
        self.builds += 1
        return {k: v.copy() for k, v in arrays.items()}
