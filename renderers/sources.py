"""Scene sources: equirectangular panoramas from a folder of image files, and :func:`open_source`.

The ``folder`` source (registry group ``scenes``) reads JPEG / PNG / TIFF (sRGB-encoded 8- or 16-bit,
decoded to linear light with colour-science; float TIFFs are taken as linear), Radiance ``.hdr`` (linear,
via OpenCV) and OpenEXR ``.exr`` (linear, via the ``OpenEXR`` package). Each file becomes one
:class:`~renderers.panorama.Panorama` with linear Rec.709 luminance, the linear RGB, the sha256 of the
file's bytes, and ``y_white`` = 1 for LDR files or the ``hdr_white_percentile``-th percentile of the
luminance for HDR files (the 99th by default: the brightest 1 % of the sphere, typically the sun or lamps,
clips to white in the ground-truth luma, the rest keeps its contrast).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import MissingDependencyError, PanoScanError
from renderers.panorama import Panorama, check_scene_source

__all__ = ["FolderSource", "open_source", "read_panorama", "PANORAMA_EXTENSIONS"]

#: File name endings the folder source reads (case-insensitive).
PANORAMA_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".hdr", ".exr")


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - cv2 is a core dependency
        raise MissingDependencyError(
            "reading panoramas needs OpenCV: pip install opencv-python-headless") from exc
    return cv2


def _decode_exr(path: Path) -> tuple[np.ndarray, bool]:
    """(pixels float32 HxWx3 or HxW, has_colour) of an OpenEXR file."""
    try:
        import OpenEXR
    except ImportError as exc:  # pragma: no cover - OpenEXR is a core dependency
        raise MissingDependencyError("reading .exr panoramas needs OpenEXR: pip install OpenEXR") from exc
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = {name: np.asarray(ch.pixels) for name, ch in f.channels().items()}
    except Exception as exc:  # the binding raises RuntimeError / ValueError with the library's message
        raise PanoScanError(f"{path}: cannot decode as OpenEXR ({exc})") from None
    if all(c in channels for c in "RGB"):
        rgb = np.stack([channels[c].astype(np.float32) for c in "RGB"], axis=-1)
        return rgb, True
    if "Y" in channels:
        return channels["Y"].astype(np.float32), False
    raise PanoScanError(f"{path}: OpenEXR file has no R, G, B or Y channels (found: "
                        f"{', '.join(sorted(channels)) or 'none'})")


def _decode(path: Path, data: bytes) -> tuple[np.ndarray, bool, bool, str]:
    """Decode one file to linear float32: (pixels HxWx3 RGB or HxW, has_colour, is_hdr, encoding)."""
    from renderers.color import decode_srgb_integer

    suffix = path.suffix.lower()
    if suffix == ".exr":
        pixels, colour = _decode_exr(path)
        return pixels, colour, True, "exr-linear"
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise PanoScanError(f"{path}: cannot decode as an image (corrupt or not a {suffix[1:].upper()} file)")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[..., 0]
        elif img.shape[2] in (3, 4):
            img = img[..., 2::-1]  # BGR(A) -> RGB, alpha dropped
        else:
            raise PanoScanError(f"{path}: unsupported channel count {img.shape[2]} (expected 1, 3 or 4)")
    colour = img.ndim == 3
    if img.dtype in (np.uint8, np.uint16):
        if suffix == ".hdr":  # pragma: no cover - OpenCV always decodes RGBE to float
            raise PanoScanError(f"{path}: Radiance file decoded to integers")
        bits = 8 if img.dtype == np.uint8 else 16
        return decode_srgb_integer(img), colour, False, f"srgb-{bits}bit"
    if img.dtype in (np.float32, np.float64, np.float16):
        return img.astype(np.float32), colour, True, "radiance-linear" if suffix == ".hdr" else "float-linear"
    raise PanoScanError(f"{path}: unsupported pixel type {img.dtype} (expected 8/16-bit or float)")


def read_panorama(path: str | Path, *, max_width: int = 4096, hdr_white_percentile: float = 99.0,
                  panorama_id: str | None = None) -> Panorama:
    """Read one equirectangular image file as a linear :class:`Panorama`.

    Args:
        path: the image file.
        max_width: wider images are reduced (area-averaged in linear light) to this width.
        hdr_white_percentile: percentile of the luminance used as ``y_white`` for HDR files.
        panorama_id: the id to give it (default: the file stem).

    Raises:
        PanoScanError: one line naming the file: it cannot be read or decoded, is not 2:1 (+-1 px), or
            holds NaN / Inf values.
    """
    from renderers.color import rgb_to_luminance

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PanoScanError(f"{path}: cannot read ({exc.strerror or exc})") from None
    pixels, colour, hdr, encoding = _decode(path, data)
    h, w = pixels.shape[:2]
    if h < 2 or abs(w - 2 * h) > 1:
        raise PanoScanError(f"{path}: not a 2:1 equirectangular image ({w}x{h}; expected width = 2 x height "
                            f"+-1 px)")
    if hdr:
        finite = np.isfinite(pixels)
        if not finite.all():
            bad = int(pixels.size - np.count_nonzero(finite))
            raise PanoScanError(f"{path}: {bad} pixel value(s) are NaN or Inf (expected finite linear values)")
        # Slightly negative values (out-of-gamut colour, lossy compression) are not light: clamp to 0.
        pixels = np.maximum(pixels, 0.0, dtype=np.float32)
    out_w = min(2 * h if w != 2 * h else w, max_width)
    out_w -= out_w % 2
    out_h = out_w // 2
    if (out_h, out_w) != (h, w):
        from renderers.gt import area_resize

        pixels = area_resize(pixels, out_h, out_w)
    rgb = np.ascontiguousarray(pixels, dtype=np.float32) if colour else None
    lum = rgb_to_luminance(rgb) if colour else np.ascontiguousarray(pixels, dtype=np.float32)
    if hdr:
        y_white = float(np.percentile(lum, hdr_white_percentile))
        if not y_white > 0.0:
            y_white = float(lum.max()) if lum.max() > 0 else 1.0
    else:
        y_white = 1.0
    meta = {
        "path": str(path.resolve()),
        "format": path.suffix.lower().lstrip("."),
        "encoding": encoding,
        "hdr": hdr,
        "original_size": [int(h), int(w)],
        "size": [int(out_h), int(out_w)],
        "y_white_rule": f"percentile {hdr_white_percentile:g} of luminance" if hdr else "1 (LDR)",
    }
    return Panorama(id=panorama_id or path.stem, luminance=lum, sha256=hashlib.sha256(data).hexdigest(),
                    rgb=rgb, y_white=y_white, meta=meta)


@dataclass(frozen=True)
class FolderConfig:
    """Configuration of the folder scene source.

    Attributes:
        path: a folder of panoramas (read non-recursively, sorted by name) or a single image file.
        max_width: panoramas wider than this are reduced with an antialiased area resize.
        skip_bad: skip unreadable / non-2:1 / non-finite files (recorded in ``source.skipped``) instead of
            failing; costs one decode of every file when the source is first used.
        hdr_white_percentile: percentile of the HDR luminance displayed as white in the ground truth.
        extensions: file name endings that are read; other files in the folder are ignored.
    """

    path: str = ""
    max_width: int = 4096
    skip_bad: bool = False
    hdr_white_percentile: float = 99.0
    extensions: tuple[str, ...] = PANORAMA_EXTENSIONS


class FolderSource:
    """Panoramas from image files (registry ``scenes`` / ``folder``).

    Construct as ``FolderSource(path, max_width=..., skip_bad=...)``, ``FolderSource(**config_fields)``
    or ``FolderSource(config=FolderSource.Config(...))``. ``panorama(index, seed)`` returns file
    ``index % len(source)`` (the seed is unused: a file has one panorama), so any number of scenes can draw
    from a small folder deterministically.
    """

    name = "folder"
    requires: tuple[str, ...] = ()
    accepts_visible = False  # a file is read whole
    Config = FolderConfig

    def __init__(self, path: str | Path | FolderConfig | None = None, *, config: FolderConfig | None = None,
                 **kwargs: Any) -> None:
        if isinstance(path, FolderConfig):
            config, path = path, None
        cfg = config or FolderConfig()
        if path is not None:
            kwargs["path"] = str(path)
        if kwargs:
            from panoscan.config import from_dict

            fields = {**dataclasses.asdict(cfg), **kwargs}
            cfg = from_dict(FolderConfig, fields)
        self.config = cfg
        self._validate()
        self._files = self._list_files()
        self._good: list[Path] | None = None if cfg.skip_bad else self._files
        #: ``(path, message)`` of every file skipped because of ``skip_bad``.
        self.skipped: list[tuple[str, str]] = []
        self._ids = self._make_ids(self._files)

    def _validate(self) -> None:
        cfg = self.config
        if not cfg.path:
            raise PanoScanError("folder source: no path given (use --source folder:PATH)")
        if cfg.max_width < 8:
            raise PanoScanError(f"folder source: max_width must be >= 8, got {cfg.max_width}")
        if not 0.0 < cfg.hdr_white_percentile <= 100.0:
            raise PanoScanError(f"folder source: hdr_white_percentile must be in (0, 100], got "
                                f"{cfg.hdr_white_percentile}")

    def _list_files(self) -> list[Path]:
        root = Path(self.config.path).expanduser()
        exts = tuple(e.lower() if e.startswith(".") else f".{e.lower()}" for e in self.config.extensions)
        if root.is_file():
            files = [root]
        elif root.is_dir():
            files = sorted(p for p in root.iterdir()
                           if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in exts)
        else:
            raise PanoScanError(f"folder source: {root} does not exist")
        if not files:
            raise PanoScanError(f"folder source: no panoramas ({', '.join(exts)}) in {root}")
        return files

    @staticmethod
    def _make_ids(files: list[Path]) -> dict[Path, str]:
        stems: dict[str, int] = {}
        for p in files:
            stems[p.stem] = stems.get(p.stem, 0) + 1
        return {p: (p.stem if stems[p.stem] == 1 else p.name.replace(".", "_")) for p in files}

    def _read(self, path: Path) -> Panorama:
        return read_panorama(path, max_width=self.config.max_width,
                             hdr_white_percentile=self.config.hdr_white_percentile,
                             panorama_id=self._ids[path])

    def _scan(self) -> list[Path]:
        if self._good is None:
            good = []
            for p in self._files:
                try:
                    self._read(p)
                except PanoScanError as exc:
                    self.skipped.append((str(p), str(exc)))
                else:
                    good.append(p)
            if not good:
                raise PanoScanError(f"folder source: every file in {self.config.path} is unreadable "
                                    f"(first: {self.skipped[0][1]})")
            self._good = good
        return self._good

    @property
    def files(self) -> list[Path]:
        """The panorama files used (after skipping bad ones when ``skip_bad``)."""
        return list(self._scan())

    def __len__(self) -> int:
        """Number of (usable) files."""
        return len(self._scan())

    def panorama(self, index: int, seed: int = 0) -> Panorama:
        """The panorama of file ``index % len(self)`` (``seed`` is unused)."""
        files = self._scan()
        if int(index) < 0:
            raise PanoScanError(f"folder source: index must be >= 0, got {index}")
        return self._read(files[int(index) % len(files)])

    def __iter__(self):
        for i in range(len(self)):
            yield self.panorama(i, 0)

    def __repr__(self) -> str:
        return f"FolderSource({self.config.path!r}, {len(self._files)} files)"


def open_source(spec: str, **config: Any) -> Any:
    """Open a scene source from a ``--source`` spec.

    ``"NAME"`` or ``"NAME:ARG"``: NAME is a ``scenes`` registry name (``folder``, ``procedural``, ...),
    resolved lazily; ARG, when given, is passed as the first positional argument (the folder's path).
    Extra keyword arguments are the source's config fields.

    Raises:
        UnknownNameError: NAME is not registered.
        PanoScanError: the spec is empty, ``folder`` has no path, or the object the name makes is no scene
            source (:func:`renderers.panorama.check_scene_source`).
    """
    from panoscan import registry

    spec = str(spec).strip()
    if not spec:
        raise PanoScanError("empty --source spec (expected e.g. 'folder:PATH' or 'procedural')")
    name, sep, arg = spec.partition(":")
    name = name.strip().lower()
    cls = registry.get("scenes", name)
    if sep and not arg:
        raise PanoScanError(f"--source {spec!r}: nothing after ':' (expected {name}:ARG)")
    source = cls(arg, **config) if sep else cls(**config)
    check_scene_source(source, f"--source {spec!r}:")
    return source
