"""One small, lazy plugin registry: name -> ``"module:attr"``.

Entries come from the built-in mapping below and from the entry-point groups ``panoscan.methods``,
``panoscan.renderers``, ``panoscan.scenes`` and ``panoscan.metrics``. Nothing is imported until a plugin
is asked for, so listing names costs no heavy imports. Adding a built-in plugin is one file plus one line
here; a third-party package adds one line to its own ``[project.entry-points."panoscan.methods"]``.
"""

from __future__ import annotations

import importlib
from importlib import metadata
from typing import Any

from panoscan.errors import DuplicateNameError, PanoScanError, unknown_name

__all__ = ["GROUPS", "BUILTINS", "entries", "names", "problems", "get", "register", "unregister", "target"]

GROUPS: tuple[str, ...] = ("methods", "renderers", "scenes", "metrics")

#: Built-in plugins. Keep each group sorted by name.
BUILTINS: dict[str, dict[str, str]] = {
    "methods": {
        "accumulate": "baselines.accumulate:Accumulate",
        "cmax-slam": "baselines.cmax_slam:CMaxSLAM",
        "cmax-slam-smt": "baselines.cmax_slam:CMaxSLAMSMT",
        "cnn-small": "baselines.cnn_small:CNNSmall",
        "e2pano": "baselines.e2pano:E2Pano",
        "e2pano-gtpose": "baselines.e2pano:E2PanoGTPose",
        "e2vid-gtpose": "baselines.e2vid:E2VIDGTPose",
        "e2vid-stitch": "baselines.e2vid:E2VIDStitch",
        "emba": "baselines.epba:Emba",
        "epba": "baselines.epba:Epba",
        "es-icp-accumulate": "baselines.es_icp.method:EsIcpAccumulate",
        "gray": "baselines.gray:Gray",
    },
    "renderers": {
        "mitsuba": "renderers.mitsuba_render:MitsubaRenderer",
        "remap": "renderers.remap:RemapRenderer",
    },
    "scenes": {
        "folder": "renderers.sources:FolderSource",
        "procedural": "renderers.procedural:ProceduralSource",
        "synthetic": "renderers.synthetic:SyntheticSource",
    },
    "metrics": {
        "brisque": "benchmark.metrics.brisque_live:BRISQUE",
        "e_align": "benchmark.metrics.reference_free:E_ALIGN",
        "js_divergence": "benchmark.metrics.reference_free:JS_DIVERGENCE",
        "lpips": "benchmark.metrics.lpips_alex:LPIPS",
        "psnr": "benchmark.metrics.full_reference:PSNR",
        "rotation_rmse": "benchmark.metrics.trajectory:ROTATION_RMSE",
        "rotation_rmse_global": "benchmark.metrics.trajectory:ROTATION_RMSE_GLOBAL",
        "ssim": "benchmark.metrics.full_reference:SSIM",
    },
}

_runtime: dict[str, dict[str, str]] = {g: {} for g in GROUPS}
#: group -> (merged built-in and entry-point names, name -> why an entry point was left out)
_cache: dict[str, tuple[dict[str, str], dict[str, str]]] = {}
_loaded: dict[tuple[str, str], Any] = {}


def _check_group(group: str) -> None:
    if group not in GROUPS:
        raise unknown_name("registry group", group, GROUPS)


def _merged(group: str) -> tuple[dict[str, str], dict[str, str]]:
    """(built-ins and the entry points that do not clash, entry-point name -> why it was left out).

    An entry point that reuses a built-in's name, or a name two entry points give different targets, is
    left out with its reason: it never hides a built-in, and the other plugins stay usable.
    """
    if group not in _cache:
        merged = dict(BUILTINS[group])
        problems: dict[str, str] = {}
        found: dict[str, str] = {}
        for ep in metadata.entry_points(group=f"panoscan.{group}"):
            if ep.name in found and found[ep.name] != ep.value:
                problems[ep.name] = (f"{group} plugin {ep.name!r} is registered twice by entry points: "
                                     f"{found[ep.name]!r} and {ep.value!r}")
            found.setdefault(ep.name, ep.value)
        for name, value in found.items():
            if name in problems:
                continue
            if name in merged and merged[name] != value:
                problems[name] = (f"{group} plugin {name!r} from an entry point ({value!r}) clashes with the "
                                  f"built-in {merged[name]!r}; rename the entry point")
                continue
            merged[name] = value
        _cache[group] = (merged, problems)
    return _cache[group]


def problems(group: str) -> dict[str, str]:
    """Entry points of a group that were left out (a name clash), with why: ``ls`` lists them."""
    _check_group(group)
    return dict(sorted(_merged(group)[1].items()))


def entries(group: str) -> dict[str, str]:
    """All usable names of a group with their ``module:attr`` targets, sorted by name.

    Entry points whose name clashes are left out (see :func:`problems`); they never break the others.
    """
    _check_group(group)
    merged = dict(_merged(group)[0])
    for name, value in _runtime[group].items():
        merged[name] = value
    return dict(sorted(merged.items()))


def names(group: str) -> list[str]:
    """The registered names of a group."""
    return list(entries(group))


def target(group: str, name: str) -> str:
    """The ``module:attr`` string behind a name (no import).

    Raises:
        UnknownNameError: the name is not registered.
        DuplicateNameError: only clashing entry points carry the name.
    """
    known = entries(group)
    if name not in known:
        left_out = _merged(group)[1]
        if name in left_out:
            raise DuplicateNameError(left_out[name])
        raise unknown_name(group.rstrip("s"), name, list(known))
    return known[name]


def get(group: str, name: str) -> Any:
    """Import and return the object registered under ``name`` in ``group``.

    Raises:
        UnknownNameError: the name is not registered (the message lists known names and a suggestion).
        PanoScanError: the target cannot be imported (the message names it).
    """
    ref = target(group, name)
    key = (group, name)
    if key not in _loaded or _loaded[key][0] != ref:
        module_name, _, attr = ref.partition(":")
        try:
            obj: Any = importlib.import_module(module_name)
        except ImportError as exc:
            if isinstance(exc, PanoScanError):
                raise
            raise PanoScanError(f"{group} plugin {name!r}: cannot import {module_name!r}: {exc}") from exc
        for part in filter(None, attr.split(".")):
            try:
                obj = getattr(obj, part)
            except AttributeError as exc:
                raise PanoScanError(f"{group} plugin {name!r}: {ref!r} has no attribute {part!r}") from exc
        _loaded[key] = (ref, obj)
    return _loaded[key][1]


def register(group: str, name: str, ref: str, *, replace: bool = False) -> None:
    """Add a plugin at run time (tests, notebooks); ``ref`` is ``"module:attr"``.

    Raises:
        DuplicateNameError: the name exists and ``replace`` is false.
    """
    _check_group(group)
    if ":" not in ref:
        raise PanoScanError(f"plugin target {ref!r} must look like 'module:attr'")
    if not replace and name in entries(group):
        raise DuplicateNameError(f"{group} plugin {name!r} already exists ({entries(group)[name]!r})")
    _runtime[group][name] = ref


def unregister(group: str, name: str) -> None:
    """Remove a plugin added with :func:`register` (built-ins and entry points stay)."""
    _check_group(group)
    _runtime[group].pop(name, None)
    _loaded.pop((group, name), None)
