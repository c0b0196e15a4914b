"""Checkpoints: tensors in safetensors, everything else in a JSON sidecar; loading never unpickles.

A checkpoint is two files: ``NAME.safetensors`` (a flat ``name -> tensor`` map, e.g. a model's
``state_dict()``) and ``NAME.json`` beside it (the sidecar: method, configuration, versions, git hash,
training dataset, epochs, validation metrics, and the ``sha256`` of the tensor file). Both are written
atomically (a temporary file in the same folder, then ``os.replace``), the tensors first: an interrupted
write leaves the previous checkpoint intact and never a sidecar that describes missing tensors.

The sha256 of the ``.safetensors`` file is the checkpoint's identity: the benchmark's run key uses it (not
the path), results and the leaderboard show its first 12 hex digits (:func:`short_sha`).

The training state (:func:`save_training_state`) is a checkpoint too: model, optimizer tensors, RNG states
as uint8 tensors; the optimizer's and scheduler's non-tensor parts go in the sidecar as JSON. Nothing here
imports torch at module import.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from panoscan.errors import MissingDependencyError, PanoScanError

__all__ = ["resolve_checkpoint", "save_checkpoint", "load_checkpoint", "load_sidecar", "checkpoint_identity", "sidecar_path",
           "file_sha256", "short_sha", "save_training_state", "load_training_state", "FORMAT", "CheckpointError"]

#: The sidecar's ``format`` field.
FORMAT = "panoscan-checkpoint/1"


class CheckpointError(PanoScanError):
    """A checkpoint file is missing, unreadable or does not match its sidecar."""


def _safetensors() -> Any:
    try:
        import safetensors.torch as st
    except ImportError as exc:
        raise MissingDependencyError("checkpoints need safetensors and torch: pip install 'panoscan[torch]'") from exc
    return st


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The JSON sidecar of a checkpoint: the same path with the suffix ``.json``."""
    return Path(path).with_suffix(".json")


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The sha256 hex digest of a file (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def short_sha(sha256: str, n: int = 12) -> str:
    """The first ``n`` hex digits of a checkpoint's sha256, as tables show it."""
    return str(sha256)[:n]


def _jsonable(obj: Any, where: str) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:  # numpy / torch scalars
        return _jsonable(obj.item(), where)
    raise CheckpointError(f"checkpoint sidecar: {where} is a {type(obj).__name__}, which JSON cannot hold")


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".partial", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(path: str | os.PathLike[str], state_dict: Mapping[str, Any], sidecar: Mapping[str, Any]) -> str:
    """Write ``state_dict`` (name -> tensor) as safetensors and ``sidecar`` as JSON beside it.

    Tensors are made contiguous and moved to the CPU; tensors sharing storage are written as copies
    (safetensors refuses shared storage). The sidecar gets ``format``, ``sha256`` (of the tensor file) and
    ``tensors`` (their count) added.

    Args:
        path: the ``.safetensors`` file to write.
        state_dict: name -> torch tensor.
        sidecar: JSON-able description (method, config, dataset, metrics...).

    Returns:
        The sha256 of the written ``.safetensors`` file.

    Raises:
        CheckpointError: a value is not a tensor, the path does not end in ``.safetensors``, or the sidecar is
            not JSON-able.
    """
    st = _safetensors()
    import torch

    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path {path} must end in .safetensors")
    tensors = {}
    for k, v in state_dict.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"checkpoint entry {k!r} is a {type(v).__name__}, expected a torch tensor")
        tensors[str(k)] = v.detach().to("cpu").contiguous().clone()
    meta = _jsonable(dict(sidecar), "sidecar")
    _atomic_write(path, lambda tmp: st.save_file(tensors, tmp, metadata={"format": FORMAT}))
    sha = file_sha256(path)
    meta.update({"format": FORMAT, "sha256": sha, "tensors": len(tensors)})
    text = json.dumps(meta, indent=1, sort_keys=True)
    _atomic_write(sidecar_path(path), lambda tmp: Path(tmp).write_text(text))
    return sha


def load_sidecar(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON sidecar of checkpoint ``path``.

    Raises:
        CheckpointError: the sidecar is missing or not JSON.
    """
    side = sidecar_path(path)
    if not side.is_file():
        raise CheckpointError(f"checkpoint sidecar {side} is missing (a checkpoint is NAME.safetensors + NAME.json)")
    try:
        return json.loads(side.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{side}: not valid JSON ({exc})") from None


_identities: dict[tuple[str, int, int], dict[str, Any]] = {}


def checkpoint_identity(path: str | os.PathLike[str], field: str = "checkpoint") -> dict[str, Any]:
    """What results and the leaderboard record of a weight file a method's configuration names.

    Any file works (a PanoScan checkpoint or, e.g., an official ``.pth``): ``sha256`` (of the file's bytes,
    the run key's identity of the weights), ``short`` (:func:`short_sha`), ``file`` (its name), ``field``
    (the Config field naming it). With a readable PanoScan sidecar also ``method``, ``config_name``,
    ``epoch``, ``val`` and ``dataset`` (the training dataset's name, manifest sha256 and split sizes).
    Hashes are remembered per path, size and modification time within the process.
    """
    p = Path(path).expanduser()
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _identities:
        sha = file_sha256(p)
        ident: dict[str, Any] = {"field": field, "sha256": sha, "short": short_sha(sha), "file": p.name}
        side = sidecar_path(p)
        try:
            meta = json.loads(side.read_text()) if side.is_file() else None
        except (OSError, json.JSONDecodeError):
            meta = None
        if isinstance(meta, dict) and meta.get("sha256") in (None, sha):
            ds = meta.get("dataset") if isinstance(meta.get("dataset"), dict) else {}
            ident.update({"method": meta.get("method"), "config_name": meta.get("config_name"),
                          "epoch": meta.get("epoch"), "val": meta.get("val"),
                          "dataset": {k: ds.get(k) for k in ("name", "manifest_sha256", "config_hash",
                                                             "split_sizes")}})
        _identities[key] = ident
    return {**_identities[key], "field": field}


def load_checkpoint(path: str | os.PathLike[str], *, verify: bool = True,
                    device: str = "cpu") -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a checkpoint: ``(state_dict, sidecar)``; safetensors only, nothing is unpickled.

    Args:
        path: the ``.safetensors`` file.
        verify: check the file's sha256 against the sidecar's (a mismatch means the pair was mixed up).
        device: where the tensors are loaded.

    Raises:
        CheckpointError: a file is missing, unreadable, or the sha256 does not match the sidecar.
    """
    st = _safetensors()
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    sidecar = load_sidecar(path)
    if verify:
        sha = file_sha256(path)
        if sidecar.get("sha256") not in (None, sha):
            raise CheckpointError(f"{path}: sha256 {sha} does not match its sidecar's {sidecar.get('sha256')} "
                                  "(the .safetensors and .json files are not one checkpoint)")
    try:
        state = st.load_file(str(path), device=device)
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: not a readable safetensors file ({type(exc).__name__}: {exc})") from exc
    return dict(state), sidecar


# -- training state: model + optimizer + scheduler + RNG -------------------------------------------------------
def _split_tensors(obj: Any, prefix: str, out: dict[str, Any]) -> Any:
    """Replace every tensor in a nested structure by ``{"__tensor__": key}``, collecting them in ``out``."""
    import torch

    if isinstance(obj, torch.Tensor):
        out[prefix] = obj
        return {"__tensor__": prefix}
    if isinstance(obj, Mapping):
        return {"__dict__": [[_key_json(k), _split_tensors(v, f"{prefix}.{k}", out)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_split_tensors(v, f"{prefix}.{i}", out) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_split_tensors(v, f"{prefix}.{i}", out) for i, v in enumerate(obj)]
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    return _jsonable(obj, prefix)


def _key_json(k: Any) -> Any:
    if isinstance(k, (int, str)):
        return k
    raise CheckpointError(f"training state key {k!r} is a {type(k).__name__}: only int and str keys are kept")


def _join_tensors(obj: Any, tensors: Mapping[str, Any]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__dict__" in obj:
            return {k: _join_tensors(v, tensors) for k, v in obj["__dict__"]}
        if "__tuple__" in obj:
            return tuple(_join_tensors(v, tensors) for v in obj["__tuple__"])
        if "__float__" in obj:
            return float(obj["__float__"])
        return {k: _join_tensors(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join_tensors(v, tensors) for v in obj]
    return obj


def save_training_state(path: str | os.PathLike[str], state: Mapping[str, Any], sidecar: Mapping[str, Any]) -> str:
    """Write a nested training state (dicts/lists/tuples of tensors and plain values) without pickle.

    Tensors go to the ``.safetensors`` file under dotted names; the structure and every plain value go to
    the sidecar's ``state`` field (JSON), so :func:`load_training_state` rebuilds the same nesting.

    Returns:
        The sha256 of the tensor file.
    """
    tensors: dict[str, Any] = {}
    skeleton = _split_tensors(dict(state), "s", tensors)
    return save_checkpoint(path, tensors, {**dict(sidecar), "state": skeleton})


def load_training_state(path: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read what :func:`save_training_state` wrote: ``(state, sidecar)`` (the sidecar without ``state``)."""
    tensors, sidecar = load_checkpoint(path)
    skeleton = sidecar.pop("state", None)
    if skeleton is None:
        raise CheckpointError(f"{path} is a model checkpoint, not a training state (its sidecar has no 'state')")
    return _join_tensors(skeleton, tensors), sidecar


def resolve_checkpoint(value: str, builtins: Mapping[str, str], weights_dir: Path, *, who: str,
                       how_to_train: str) -> Path:
    """The checkpoint file a method's config value names: ``builtin:NAME`` (shipped in ``weights_dir``) or a path.

    Args:
        value: the config value.
        builtins: builtin name -> file name in ``weights_dir``.
        weights_dir: the folder of the shipped checkpoints.
        who: the method's name, for the errors.
        how_to_train: what the missing-file error tells the user to run.

    Raises:
        PanoScanError: an unknown builtin name or a missing file.
    """
    if value.startswith("builtin:"):
        key = value.split(":", 1)[1]
        if key not in builtins:
            raise PanoScanError(f"{who}: no builtin checkpoint {key!r} (have: {', '.join(builtins)})")
        path = Path(weights_dir) / builtins[key]
    else:
        path = Path(value).expanduser()
    if not path.is_file():
        raise PanoScanError(f"{who}: checkpoint {path} does not exist ({how_to_train} and pass --method-arg "
                            "checkpoint=RUN/final.safetensors)")
    return path
