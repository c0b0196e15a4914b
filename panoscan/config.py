"""Plain frozen dataclass configs: to and from JSON-able dicts, and ``key=value`` overrides from the CLI."""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, TypeVar

from panoscan.errors import PanoScanError, unknown_name

__all__ = ["to_dict", "from_dict", "apply_overrides", "parse_overrides"]

T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-able dict of a dataclass instance (tuples become lists)."""
    if not dataclasses.is_dataclass(cfg):
        raise PanoScanError(f"expected a dataclass config, got {type(cfg).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=_jsonable))


def _jsonable(obj: Any) -> Any:
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        if isinstance(value, str) and value.lower() in ("none", "null") and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except PanoScanError as exc:
                errors.append(str(exc))
        raise PanoScanError(f"{where}: cannot read {value!r} as {tp}")
    if origin in (tuple, list):
        if isinstance(value, str):
            value = json.loads(value) if value.strip().startswith("[") else [v for v in value.split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise PanoScanError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise PanoScanError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, where) for v in value]
        return tuple(out) if origin is tuple else out
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
            return False
        if isinstance(value, (int,)) and value in (0, 1):
            return bool(value)
        raise PanoScanError(f"{where}: expected true/false, got {value!r}")
    if tp in (int, float, str):
        try:
            if tp is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            return tp(value)
        except (TypeError, ValueError):
            raise PanoScanError(f"{where}: expected {tp.__name__}, got {value!r}") from None
    if origin is dict or tp is dict:
        if isinstance(value, str):
            value = json.loads(value)
        return dict(value)
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return from_dict(tp, value)
    return value


def from_dict(cls: type[T], data: dict[str, Any], *, strict: bool = True) -> T:
    """Build a dataclass from a dict, converting values to the field types.

    Raises:
        UnknownNameError: a key is not a field (when ``strict``).
        PanoScanError: a value cannot be converted.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            if strict:
                raise unknown_name(f"{cls.__name__} field", key, list(fields))
            continue
        kwargs[key] = _coerce(value, hints.get(key, Any), f"{cls.__name__}.{key}")
    return cls(**kwargs)


def parse_overrides(items: list[str] | tuple[str, ...] | None) -> dict[str, str]:
    """Parse ``["key=value", ...]`` (CLI ``--method-arg``) into a dict of strings."""
    out: dict[str, str] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise PanoScanError(f"expected key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def apply_overrides(cfg: T, overrides: dict[str, Any] | list[str] | None) -> T:
    """A copy of a frozen dataclass with some fields changed (strings converted to the field types)."""
    if overrides is None:
        return cfg
    if isinstance(overrides, (list, tuple)):
        overrides = parse_overrides(list(overrides))
    merged = {**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.init}}
    base = from_dict(type(cfg), overrides)
    for key in overrides:
        merged[key] = getattr(base, key)
    return dataclasses.replace(cfg, **{k: merged[k] for k in overrides})
