"""The one plugin protocol of the four registry groups (docs/PLUGINS.md).

Every plugin - a method, a renderer, a scene source, a metric - declares the same things: ``name`` (its
registry name), ``requires`` (the extras it needs, checked by :func:`check_requires` before it is built),
``version`` (bumped when its output changes) and ``Config`` (a frozen dataclass: its defaults, defined
once), and is built by ``from_config(config_or_overrides)``. :class:`Plugin` gives a class all of that;
:func:`check_requires` is the one check of extras for plugins and weight files alike.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from panoscan.config import apply_overrides
from panoscan.errors import MissingDependencyError, PanoScanError

__all__ = ["EXTRA_MODULES", "EmptyConfig", "Plugin", "check_requires", "make_config"]

#: The module whose presence shows that an extra is installed.
EXTRA_MODULES: dict[str, str] = {"torch": "torch", "mitsuba": "mitsuba", "dask": "distributed"}


@dataclasses.dataclass(frozen=True)
class EmptyConfig:
    """The configuration of a plugin without parameters."""


def check_requires(requires: Sequence[str], who: str) -> None:
    """Raise :class:`MissingDependencyError` naming the install command when an extra is missing.

    Only looks the module up (``importlib.util.find_spec``); nothing is imported.

    Args:
        requires: extras (``torch``, ``mitsuba``, ``dask``) or plain module names.
        who: what needs them, for the message (``"method 'e2pano'"``).
    """
    missing = [extra for extra in requires
               if importlib.util.find_spec(EXTRA_MODULES.get(extra, extra)) is None]
    if missing:
        extras = ",".join(missing)
        raise MissingDependencyError(f"{who} needs the extra(s) {extras}: pip install 'panoscan[{extras}]'")


def make_config(cfg_cls: type, config: Any = None, /, **overrides: Any) -> Any:
    """An instance of the dataclass ``cfg_cls`` from a Config, a dict, ``key=value`` strings or None.

    Keyword ``overrides`` apply last. Unknown fields and bad values raise (with the known fields).

    Raises:
        PanoScanError: ``config`` is of another type, or a field is unknown or has a bad value.
    """
    if not (dataclasses.is_dataclass(cfg_cls) and isinstance(cfg_cls, type)):
        raise PanoScanError(f"Config must be a dataclass, got {cfg_cls!r}")
    if config is None:
        cfg = cfg_cls()
    elif isinstance(config, cfg_cls):
        cfg = config
    elif isinstance(config, Mapping):
        cfg = apply_overrides(cfg_cls(), dict(config))
    elif isinstance(config, (list, tuple)):
        cfg = apply_overrides(cfg_cls(), list(config))
    else:
        raise PanoScanError(f"a {cfg_cls.__name__} must come from a {cfg_cls.__name__}, a dict, key=value "
                            f"strings or None, got {type(config).__name__}")
    return apply_overrides(cfg, overrides) if overrides else cfg


class Plugin:
    """The declarations every plugin class carries, and :meth:`from_config`.

    Attributes:
        name: the registry name.
        requires: extras the plugin needs (``("torch",)``); checked before it is built.
        Config: a frozen dataclass of the plugin's parameters (its defaults live there, once).
        version: bumped when the plugin's output changes.
    """

    name: ClassVar[str] = ""
    requires: ClassVar[tuple[str, ...]] = ()
    Config: ClassVar[type] = EmptyConfig
    version: ClassVar[str] = "1"

    @classmethod
    def from_config(cls, config: Any = None, /, **overrides: Any) -> Any:
        """Build the plugin from a Config, a dict or ``key=value`` strings (and keyword overrides).

        Raises:
            MissingDependencyError: an extra in ``requires`` is not installed.
            PanoScanError: a config field is unknown or has a bad value.
        """
        check_requires(tuple(cls.requires or ()), f"{cls.__name__} {cls.name or ''}".strip())
        return cls(make_config(cls.Config, config, **overrides))
