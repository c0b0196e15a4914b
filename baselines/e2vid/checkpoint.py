"""Loading E2VID weights: PanoScan checkpoints (safetensors + JSON) and the official checkpoints' layout.

Official files (``torch.save`` pickles) come in two layouts, both holding ``state_dict`` with keys under
``unetrecurrent.``:

- uzh-rpg/rpg_e2vid (``E2VID_lightweight.pth.tar``): ``{"arch", "model": {...}, "state_dict"}``; the network
  ends in a sigmoid and takes voxels normalised over their non-zero entries;
- TimoStoff/event_cnn_minimal (E2VID+, ``.pth``): ``{"arch", "state_dict", "config": <ConfigParser>, ...}``;
  no final activation, raw voxels.

They are read with ``torch.load(weights_only=True)``: nothing is executed. Objects of classes the safe
unpickler does not know (event_cnn_minimal's ``ConfigParser``, ``pathlib`` paths) are rebuilt as inert data
holders (:class:`_Inert`) under their module/name, so their attributes can be read and no code of theirs runs.
The network's shape (bins, channels, encoders, residual blocks, kernel) is read from the tensor shapes.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from panoscan.errors import MissingDependencyError, PanoScanError

__all__ = ["OFFICIAL_KEY_MAP", "map_official_keys", "infer_net_config", "load_official", "load_model",
           "default_checkpoint", "CheckpointLoadError"]

#: Official key pattern -> ours (``{i}``: a layer index).
OFFICIAL_KEY_MAP: tuple[tuple[str, str], ...] = (
    (r"head\.conv2d\.(weight|bias)", r"head.\1"),
    (r"encoders\.(\d+)\.conv\.conv2d\.(weight|bias)", r"encoders.\1.down.\2"),
    (r"encoders\.(\d+)\.recurrent_block\.Gates\.(weight|bias)", r"encoders.\1.lstm.gates.\2"),
    (r"resblocks\.(\d+)\.conv([12])\.(weight|bias)", r"resblocks.\1.conv\2.\3"),
    (r"decoders\.(\d+)\.conv2d\.(weight|bias)", r"decoders.\1.conv.\2"),
    (r"pred\.conv2d\.(weight|bias)", r"pred.\1"),
)
_PREFIXES = ("module.", "unetrecurrent.")


class CheckpointLoadError(PanoScanError):
    """A weight file cannot be read or does not have the E2VID layout."""


def default_checkpoint() -> Path:
    """The committed ``cpu`` checkpoint shipped with the package."""
    return Path(__file__).resolve().parent / "weights" / "e2vid_cpu.safetensors"


def map_official_keys(state: dict[str, Any]) -> dict[str, Any]:
    """The official ``state_dict`` with our key names.

    Raises:
        CheckpointLoadError: a key that is not part of the recurrent E2VID layout (e.g. a ConvGRU, BN or a
            flow head), named.
    """
    out: dict[str, Any] = {}
    for key, value in state.items():
        k = key
        for p in _PREFIXES:
            if k.startswith(p):
                k = k[len(p):]
        for pat, rep in OFFICIAL_KEY_MAP:
            if re.fullmatch(pat, k):
                out[re.sub(pat, rep, k)] = value
                break
        else:
            raise CheckpointLoadError(f"official checkpoint key {key!r} is not part of the E2VID recurrent "
                                      "(ConvLSTM, no normalisation) layout this loader maps")
    return out


def infer_net_config(state: dict[str, Any], **overrides: Any) -> Any:
    """A :class:`~baselines.e2vid.model.NetConfig` read from the shapes of a state dict in our layout."""
    from baselines.e2vid.model import NetConfig

    if "head.weight" not in state:
        raise CheckpointLoadError("state dict has no head.weight: not an E2VID network")
    head = state["head.weight"]
    enc = {int(m.group(1)) for k in state if (m := re.match(r"encoders\.(\d+)\.", k))}
    res = {int(m.group(1)) for k in state if (m := re.match(r"resblocks\.(\d+)\.", k))}
    kw = dict(num_bins=int(head.shape[1]), base_channels=int(head.shape[0]), num_encoders=len(enc),
              num_residual_blocks=len(res), kernel_size=int(head.shape[-1]))
    kw.update(overrides)
    return NetConfig(**kw)


class _Inert:
    """Holds the state of a pickled object whose class the safe unpickler does not know; runs nothing."""

    def __setstate__(self, state: Any) -> None:
        self.__dict__["_state"] = state
        if isinstance(state, dict):
            self.__dict__.update(state)

    def __reduce__(self) -> Any:  # pragma: no cover - never re-pickled
        raise TypeError("inert placeholder")


def _inert_class(qualified: str) -> type:
    module, _, name = qualified.rpartition(".")
    cls = type(name, (_Inert,), {"__module__": module, "__qualname__": name})
    if module.startswith("pathlib"):
        # PosixPath(*parts) is rebuilt by calling the class: keep the parts
        def new(c: type, *args: Any) -> Any:
            obj = object.__new__(c)
            obj.__dict__["parts"] = args
            return obj
        cls.__new__ = new  # type: ignore[assignment]
    return cls


def _torch_load_safe(path: Path) -> Any:
    import torch

    stubs: list[type] = []
    for _ in range(16):
        try:
            with torch.serialization.safe_globals(stubs):
                return torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises UnpicklingError naming the refused global
            m = re.search(r"GLOBAL ([\w.]+)", str(exc))
            if m is None or any(f"{s.__module__}.{s.__qualname__}" == m.group(1) for s in stubs):
                raise CheckpointLoadError(f"{path}: cannot be read with torch.load(weights_only=True): "
                                          f"{type(exc).__name__}: {str(exc).splitlines()[0]}") from exc
            stubs.append(_inert_class(m.group(1)))
    raise CheckpointLoadError(f"{path}: too many unknown classes in the pickle")


def _config_activation(cfg: Any) -> str | None:
    """event_cnn_minimal's ``config['arch']['args']['unet_kwargs']['final_activation']`` when readable."""
    inner = getattr(cfg, "_config", None) if not isinstance(cfg, dict) else cfg
    try:
        act = inner["arch"]["args"]["unet_kwargs"].get("final_activation", "")
    except (TypeError, KeyError, AttributeError):
        return None
    return "sigmoid" if act == "sigmoid" else "none"


def load_official(path: str | Path) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """Read an official E2VID / E2VID+ checkpoint: ``(state_dict in our layout, NetConfig, info)``.

    Raises:
        CheckpointLoadError: unreadable, no ``state_dict``, or keys outside the layout.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointLoadError(f"E2VID checkpoint {path} does not exist")
    raw = _torch_load_safe(path)
    if not isinstance(raw, dict) or "state_dict" not in raw:
        raise CheckpointLoadError(f"{path}: expected a dict with 'state_dict' (the official layout), got "
                                  f"{type(raw).__name__}{' keys ' + str(sorted(raw)) if isinstance(raw, dict) else ''}")
    state = map_official_keys(dict(raw["state_dict"]))
    if "model" in raw:  # rpg_e2vid: sigmoid + normalised voxels
        flavour, act, norm = "rpg_e2vid", "sigmoid", True
    else:
        flavour, act, norm = "event_cnn_minimal", _config_activation(raw.get("config")) or "none", False
    cfg = infer_net_config(state, final_activation=act, normalise_input=norm)
    return state, cfg, {"format": flavour, "arch": str(raw.get("arch", "")), "path": str(path)}


def load_model(path: str | Path | None = None) -> tuple[Any, dict[str, Any]]:
    """Build the network with weights: ours (``.safetensors`` + ``.json``) or an official ``.pth[.tar]``.

    Args:
        path: the weight file; None or "" = the committed ``cpu`` checkpoint.

    Returns:
        (model in eval mode, info: format, path, sha256 for ours, the network config).

    Raises:
        MissingDependencyError: the file is missing (the message says how to make or pass one).
        CheckpointLoadError: unreadable or not the E2VID layout.
    """
    from baselines.e2vid.model import E2VIDNet, NetConfig

    p = Path(path) if path else default_checkpoint()
    if not p.is_file():
        raise MissingDependencyError(
            f"E2VID weights {p} not found: train them with `make e2vid-weights` (or `panoscan train e2vid "
            "--config cpu`), or pass an official E2VID / E2VID+ checkpoint with --method-arg checkpoint=PATH")
    if p.suffix == ".safetensors":
        from benchmark.training.checkpoints import load_checkpoint

        try:
            state, side = load_checkpoint(p)
        except PanoScanError as exc:
            raise CheckpointLoadError(str(exc)) from exc
        net_cfg = (side.get("checkpoint_config") or {}).get("net") or side.get("net") or {}
        cfg = NetConfig(**net_cfg) if net_cfg else infer_net_config(state)
        info = {"format": "panoscan", "path": str(p), "sha256": side.get("sha256", ""), "net": cfg.to_dict()}
    else:
        state, cfg, info = load_official(p)
        info["net"] = cfg.to_dict()
    model = E2VIDNet(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointLoadError(f"{p}: weights do not fit the network {cfg}: missing {sorted(missing)[:6]}, "
                                  f"unexpected {sorted(unexpected)[:6]}")
    return model.eval(), info
