"""The ``procedural`` scene source: seeded 3-D worlds path-traced by Mitsuba into equirectangular panoramas.

Each (index, seed) draws one world from a family (street, park, room) with its own numpy generator
``default_rng(SeedSequence(seed, spawn_key=(index,)))`` (the same stream as ``SeedSequence(seed).spawn``'s
index-th child), builds it (:mod:`renderers.procedural.street`, ``park``, ``room``) and renders it with the
equirectangular sensor of :mod:`renderers.procedural.sensor`. Same (index, seed, config) -> identical
pixels (checked in the tests for ``llvm_ad_rgb``).

Identity: ``id = "procedural-<family>-<first 8 hex of the world hash>"`` where the world hash is the
sha256 of the canonical JSON (sorted keys, no spaces) of ``{"generator", "family", "index", "seed",
"params"}``: the same world at any resolution has the same id. ``sha256`` hashes that plus the render
settings (renderer version, height, spp, lighting spp and scale, max_depth, variant, texel density,
denoise), so it identifies the pixels.

``y_white`` is the 99.5th percentile of the luminance (:data:`Y_WHITE_PERCENTILE`): the sun disc and
specular glints (HDR, often 1e3-1e4 x the median) clip, the rest maps into [0, 1].

Rendering (see :class:`ProceduralConfig` for the split into a sharp full-resolution part and a filtered
low-resolution indirect part, and the measured cost). The default (2048 rows) follows the issue (sensor
views no blurrier than a 640 x 480, 70 degree sensor: 11 px/deg); 1024 rows (5.7 px/deg) suffice for
DAVIS346/240-class sensors, and ``height=512`` is the quick look.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from panoscan.config import apply_overrides, to_dict
from panoscan.errors import PanoScanError, unknown_name
from renderers.panorama import Panorama

__all__ = ["ProceduralConfig", "ProceduralSource", "FAMILIES", "GENERATOR_VERSION", "RENDERER_VERSION",
           "Y_WHITE_PERCENTILE",
           "make_world", "world_rng"]

#: The world families and the module:function that builds each.
FAMILIES: dict[str, str] = {
    "street": "renderers.procedural.street:build_street",
    "park": "renderers.procedural.park:build_park",
    "room": "renderers.procedural.room:build_room",
}
#: Bumped when a change to the builders changes the worlds drawn for a seed (part of every hash).
GENERATOR_VERSION = 1
#: Bumped when the renderer changes the pixels of a world (part of ``sha256``, not of the world id).
RENDERER_VERSION = 2
#: Percentile of the luminance used as ``y_white``.
Y_WHITE_PERCENTILE = 99.5
#: ``len()`` of the source: the number of distinct indices (worlds are drawn per index, unbounded in practice).
NUM_WORLDS = 2 ** 31


@dataclass(frozen=True)
class ProceduralConfig:
    """Settings of the procedural source.

    How a panorama is rendered (:func:`renderers.procedural.render.render_world`): the light seen directly
    and the sun's direct light (sharp shadows, exact per sample) at ``height`` rows with ``spp`` samples
    per pixel; the rest of the light (sky, lamps, one bounce: the noisy part) at ``lighting_height`` rows
    with ``lighting_spp`` samples, divided by the albedo, filtered edge-aware and upsampled to ``height``
    guided by full-resolution normals, positions and albedo, then multiplied by the full-resolution albedo
    (textures keep their full detail). The sky is ``sunsky`` baked into an envmap, the sun an analytic
    directional light with the sunsky sun's irradiance.

    Measured with tests/perf/perf_procedural.py on the shared 2-core machine (load ~3, other jobs running),
    world (0, 0) of each family, defaults: 2048 x 4096 in 29.7 / 23.7 / 21.2 s wall for street / park /
    room (scene 0.4-1.8 s, indirect light 8-11 s, full-resolution render 9-13 s, filtering 3 s); the
    previous 8-spp path tracer took ~118 s with speckled shadows. 512 x 1024: 9-13 s. PSNR of
    display-referred values at 512 x 1024 against the mean of two 256-spp references of the same light
    model, corrected for the references' own noise: 40.9 / 43.5 / 39.0 dB with the defaults (one
    16-spp render there, filtered; unfiltered 16 spp: 26.6 / 34.4 / 23.6 dB; the previous path tracer
    at 8 spp: 20.5 / 26.2 / 18.2 dB against its own reference); the 2048-row pipeline area-reduced to
    512 rows (same textures): 43.4 / 48.2 / 40.5 dB. Light model vs the previous one (sunsky emitter,
    path depth 4): 36.7 / 45.1 / 32.0 dB apart, 5 % darker in streets and rooms (no second bounce;
    ``y_white`` absorbs it). The trade-off: indirect light (sky occlusion, bounce light, lamp shadows) is
    only as sharp as ``lighting_height`` (512 rows = 2.8 px/deg, the GT resolution); 1024 rows would
    cost about 4x that pass. Peak memory of a 2048-row render (whole process, fresh subprocess): 1.1-1.35 GiB
    RSS, was 2.4-2.65 GiB before the full-resolution pass was rendered in 512-row bands (bit-identical pixels,
    one kernel compilation for all the bands: a new world builds ~4.9 s of kernels, ~9 s when each band
    compiled its own).

    Rendering only what a scan sees (``panorama(..., visible=(v0, v1))``, what ``panoscan generate`` asks
    unless ``--full-panoramas``): the full-resolution pass runs only in the bands of ``height / 16`` rows that
    hold the band of heights the scan's views sample; those rows are bit-identical to a whole render, the
    others show the filtered light of the ``lighting_height`` render (a preview, outside every coverage
    mask). On paper world 0 (a yaw sweep at 8.8 degrees pitch: rows 512-1280 of 2048 in full) the world took
    21.7 instead of 29.4 CPU-s (kernels cached; full-resolution pass 5.2 instead of 12.4 s); ``y_white``
    within 0.25 % of the whole render's on worlds 0 and 1, the preview rows' mean within 0.1 %.

    Attributes:
        height: panorama rows H (width 2H). 2048 gives sensor views no blurrier than a 640 x 480 sensor
            with a 70 degree lens; 512 is a quick look.
        spp: samples per pixel of the full-resolution render (antialiasing of edges and textures and of
            the sun's shadows); at ``height <= lighting_height`` one render does everything with
            ``max(spp, lighting_spp)``.
        lighting_spp: samples per pixel of the indirect-light render (two independent halves: their
            difference estimates the noise the filter adapts to).
        lighting_height: rows of the indirect-light render (``height`` divided by a power of two, at least
            this many rows).
        max_depth: 1 = emitters seen directly, 2 = direct light only, 3 = plus one indirect bounce.
        families: relative weights of (street, park, room); a zero weight excludes the family.
        variant: Mitsuba variant; ``fallback_variant`` is used with a warning when it cannot be set.
        fallback_variant: see ``variant``.
        texel_density: texture texels per metre; 0 = automatic (H / 32, clamped to [4, 64]), so small test
            renders build small textures.
        denoise: filter the indirect light (else it is only averaged: noisy at low ``lighting_spp``).
        max_samples_per_pass: bound on H * W * spp per Mitsuba call (memory; about 60 bytes a sample).
    """

    height: int = 2048
    spp: int = 4
    lighting_spp: int = 16
    lighting_height: int = 512
    max_depth: int = 3
    families: tuple[float, float, float] = (1.0, 1.0, 1.0)
    variant: str = "llvm_ad_rgb"
    fallback_variant: str = "scalar_rgb"
    texel_density: float = 0.0
    denoise: bool = True
    max_samples_per_pass: int = 1 << 24

    def __post_init__(self) -> None:
        if self.height < 4 or self.height % 2:
            raise PanoScanError(f"ProceduralConfig.height must be an even integer >= 4, got {self.height}")
        if self.spp < 1 or self.lighting_spp < 1:
            raise PanoScanError(f"ProceduralConfig.spp and lighting_spp must be >= 1, got {self.spp}, "
                                f"{self.lighting_spp}")
        if self.lighting_height < 2:
            raise PanoScanError(f"ProceduralConfig.lighting_height must be >= 2, got {self.lighting_height}")
        if self.max_depth < 1:
            raise PanoScanError(f"ProceduralConfig.max_depth must be >= 1, got {self.max_depth}")
        if len(self.families) != len(FAMILIES) or any(x < 0 for x in self.families) or not sum(self.families):
            raise PanoScanError(f"ProceduralConfig.families must be {len(FAMILIES)} non-negative weights for "
                                f"{', '.join(FAMILIES)} with a positive sum, got {self.families}")
        if self.texel_density < 0:
            raise PanoScanError(f"ProceduralConfig.texel_density must be >= 0, got {self.texel_density}")

    @property
    def lighting_scale(self) -> int:
        """Integer reduction of the indirect-light render.

        The largest power of two dividing ``height`` that leaves at least ``lighting_height`` rows (1 when
        ``height <= lighting_height``).
        """
        k = 1
        while self.height % (2 * k) == 0 and self.height // (2 * k) >= self.lighting_height:
            k *= 2
        return k

    @property
    def px_per_m(self) -> float:
        """Texture density actually used (texels per metre)."""
        return float(self.texel_density) if self.texel_density else float(min(64.0, max(4.0, self.height / 32)))


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_jsonable)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _clean(obj: Any) -> Any:
    """Round-trip through JSON so meta holds plain Python types."""
    return json.loads(_canonical(obj))


def world_rng(index: int, seed: int) -> np.random.Generator:
    """The generator a world is drawn from (the index-th child of ``SeedSequence(seed)``)."""
    if index < 0 or seed < 0:
        raise PanoScanError(f"procedural: index and seed must be >= 0, got index={index}, seed={seed}")
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))


def _import_builder(family: str) -> Any:
    import importlib

    module, _, attr = FAMILIES[family].partition(":")
    return getattr(importlib.import_module(module), attr)


def make_world(index: int, seed: int, config: ProceduralConfig, family: str | None = None) -> Any:
    """Draw and build the world of (index, seed); ``family`` forces a family (else drawn by weight).

    Returns:
        the :class:`~renderers.procedural.geometry.World`, with ``world.params`` the drawn parameters.
    """
    from renderers.procedural.geometry import World
    from renderers.procedural.kit import Kit

    rng = world_rng(index, seed)
    names = list(FAMILIES)
    weights = np.asarray(config.families, np.float64)
    drawn = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    if family is not None:
        if family not in FAMILIES:
            raise unknown_name("procedural family", family, names)
        drawn = family
    layout_seed = int(rng.integers(0, 2 ** 63))
    tex_seed = int(rng.integers(0, 2 ** 63))
    render_seed = int(rng.integers(0, 2 ** 32))
    world = World(family=drawn, camera=(0.0, 1.5, 0.0))
    kit = Kit(world, np.random.default_rng(layout_seed), np.random.SeedSequence(tex_seed), config.px_per_m)
    params = _import_builder(drawn)(kit)
    world.params = _clean({"layout_seed": layout_seed, "texture_seed": tex_seed, "render_seed": render_seed,
                           "sky": world.sky, **params})
    return world


class ProceduralSource:
    """Seeded procedural 3-D worlds (street, park, room) rendered by Mitsuba into equirectangular panoramas.

    Construct as ``ProceduralSource(config)`` or ``ProceduralSource(**overrides)`` (or both: overrides
    apply on top of ``config``; string values are converted to the field types).
    """

    name = "procedural"
    requires: tuple[str, ...] = ("mitsuba",)
    #: :meth:`panorama` renders the rows around ``visible`` in full, the rest as a cheap preview.
    accepts_visible = True
    Config = ProceduralConfig

    def __init__(self, config: ProceduralConfig | None = None, **overrides: Any) -> None:
        cfg = config if config is not None else ProceduralConfig()
        if not isinstance(cfg, ProceduralConfig):
            raise PanoScanError(f"ProceduralSource: config must be a ProceduralConfig, got {type(cfg).__name__}")
        self.config = apply_overrides(cfg, overrides) if overrides else cfg
        self.last_variant: str | None = None
        #: seconds per stage of the last :meth:`panorama` (scene, render_light, render_full, denoise).
        self.last_timings: dict[str, float] = {}

    def __len__(self) -> int:
        """Distinct indices (:data:`NUM_WORLDS`); each index draws a fresh world, so it is effectively unbounded."""
        return NUM_WORLDS

    def world(self, index: int, seed: int, family: str | None = None) -> Any:
        """The world (geometry, materials, parameters) of (index, seed) without rendering it."""
        return make_world(index, seed, self.config, family)

    def panorama(self, index: int, seed: int, family: str | None = None, progress: Any = None,
                 visible: tuple[float, float] | None = None) -> Panorama:
        """Render the panorama of (index, seed); ``family`` forces a family (tests, inspection).

        ``visible = (v0, v1)``: the band of heights (fractions of the panorama's height, 0 = top edge, 1 =
        bottom) that some view will sample. Rows around it are rendered in full (bit-identical to a whole
        render), the rest as a cheap preview (:func:`renderers.procedural.render.render_world`), and
        ``meta["full_rows"]`` says which. ``y_white`` is still the percentile of the whole panorama (of a band
        it would jump where the sun's disc fills more than its share of it), preview rows included.
        """
        from renderers.color import rgb_to_luminance
        from renderers.procedural.render import full_rows, render_world

        cfg = self.config
        world = self.world(index, seed, family)
        ident = {"generator": GENERATOR_VERSION, "family": world.family, "index": int(index), "seed": int(seed),
                 "params": world.params}
        world_hash = hashlib.sha256(_canonical(ident).encode()).hexdigest()
        scale = cfg.lighting_scale
        rows = None
        if visible is not None:
            v0, v1 = (float(v) for v in visible)
            if not (0.0 <= v0 < v1 <= 1.0):
                raise PanoScanError(f"procedural: visible must be (v0, v1) with 0 <= v0 < v1 <= 1, got {visible}")
            rows = (int(math.floor(v0 * cfg.height)), max(int(math.ceil(v1 * cfg.height)), 1))
        full = full_rows(cfg.height, scale, rows, max_depth=cfg.max_depth)
        spp = cfg.spp if scale > 1 else max(cfg.spp, cfg.lighting_spp)
        render_cfg = {"renderer": RENDERER_VERSION, "height": cfg.height, "spp": spp,
                      "lighting_spp": cfg.lighting_spp, "lighting_scale": scale, "max_depth": cfg.max_depth,
                      "px_per_m": cfg.px_per_m, "denoise": bool(cfg.denoise)}
        if full is not None:
            render_cfg["full_rows"] = list(full)
        self.last_timings = {}
        rgb, used = render_world(world, height=cfg.height, spp=spp, max_depth=cfg.max_depth,
                                 seed=int(world.params["render_seed"]), variant=cfg.variant,
                                 fallback=cfg.fallback_variant, max_samples_per_pass=cfg.max_samples_per_pass,
                                 progress=progress, lighting_scale=scale, lighting_spp=spp if scale == 1 else
                                 cfg.lighting_spp, denoise=bool(cfg.denoise), timings=self.last_timings,
                                 visible=rows)
        self.last_variant = used
        _release_render_memory()
        lum = np.maximum(rgb_to_luminance(rgb), 0.0).astype(np.float32)
        sha = hashlib.sha256(_canonical({**ident, "render": {**render_cfg, "variant": used}}).encode()).hexdigest()
        y_white = float(np.percentile(lum, Y_WHITE_PERCENTILE))
        if not math.isfinite(y_white) or y_white <= 0:
            y_white = float(lum.max()) if lum.max() > 0 else 1.0
        meta = {"family": world.family, "index": int(index), "seed": int(seed), "generator": GENERATOR_VERSION,
                "world_sha256": world_hash, "render": {**render_cfg, "variant": used},
                "full_rows": None if full is None else list(full),
                "y_white_percentile": Y_WHITE_PERCENTILE, "params": world.params, "config": to_dict(cfg)}
        return Panorama(id=f"procedural-{world.family}-{world_hash[:8]}", luminance=lum, sha256=sha, rgb=rgb,
                        y_white=y_white, meta=meta)


def _release_render_memory() -> None:
    """Hand the memory of a finished render back to the system.

    Dr.Jit keeps freed buffers in its own allocation cache for reuse: after a 2048-row world ~390 MB of
    it stayed resident (measured RSS 920 -> 532 MB), held through the whole scan that follows.
    """
    import drjit as dr

    dr.flush_malloc_cache()
