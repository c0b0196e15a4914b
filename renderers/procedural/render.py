"""Translate a :class:`~renderers.procedural.geometry.World` into a Mitsuba scene and path-trace it.

Mitsuba is imported lazily. The variant is set once per call (``llvm_ad_rgb`` preferred; ``scalar_rgb``
with a warning when LLVM is unavailable). Rendering is split into passes of at most
``max_samples_per_pass`` samples (memory), each with its own sampler seed; passes use a power-of-two
sample count so that every pixel's samples run in one thread and the result is bitwise reproducible.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from panoscan.errors import MissingDependencyError, PanoScanError
from renderers.procedural.geometry import Material, World
from renderers.procedural.sensor import register_spherical_sensor

__all__ = ["import_mitsuba", "build_scene", "render_world"]

#: Sunsky's local frame has +z up, ours -y up: this rotation maps local (x, y, z) to world (x, -z, y).
_SKY_TO_WORLD = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def import_mitsuba(variant: str = "llvm_ad_rgb", fallback: str = "scalar_rgb") -> tuple[Any, str]:
    """Import Mitsuba and set ``variant`` (or ``fallback`` with a warning); returns (mi, variant set)."""
    try:
        import mitsuba as mi
    except ImportError as exc:
        raise MissingDependencyError(
            "procedural scenes need Mitsuba 3: pip install 'panoscan[mitsuba]'") from exc
    if mi.variant() == variant:
        return mi, variant
    try:
        mi.set_variant(variant)
        return mi, variant
    except Exception as exc:  # LLVM missing or a variant not compiled in
        if not fallback or fallback == variant:
            raise PanoScanError(f"mitsuba variant {variant!r} is unavailable ({exc})") from exc
        warnings.warn(f"mitsuba variant {variant!r} unavailable ({exc}); falling back to {fallback!r} "
                      "(10-30x slower)", RuntimeWarning, stacklevel=2)
        mi.set_variant(fallback)
        return mi, fallback


def _texture(mi: Any, arr: np.ndarray) -> dict:
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    return {"type": "bitmap", "bitmap": mi.Bitmap(arr), "raw": True, "filter_type": "bilinear",
            "wrap_mode": "repeat"}


def _albedo(mi: Any, mat: Material) -> Any:
    if mat.texture is not None:
        return _texture(mi, np.clip(mat.texture, 0.0, 0.95))
    rgb = mat.rgb if mat.rgb is not None else (0.5, 0.5, 0.5)
    return {"type": "rgb", "value": [float(np.clip(c, 0.0, 0.95)) for c in rgb]}


def _bsdf(mi: Any, mat: Material) -> dict:
    if mat.kind == "diffuse":
        inner: dict = {"type": "diffuse", "reflectance": _albedo(mi, mat)}
    elif mat.kind == "glossy":
        inner = {"type": "roughplastic", "diffuse_reflectance": _albedo(mi, mat), "alpha": float(mat.alpha),
                 "nonlinear": False}
    elif mat.kind == "metal":
        rgb = mat.rgb if mat.rgb is not None else (0.8, 0.8, 0.8)
        inner = {"type": "roughconductor", "alpha": float(mat.alpha),
                 "specular_reflectance": {"type": "rgb", "value": [float(c) for c in rgb]}}
    elif mat.kind == "facade":
        if mat.mask is None:
            raise PanoScanError("facade material needs a mask")
        inner = {"type": "blendbsdf", "weight": _texture(mi, mat.mask),
                 "bsdf_0": {"type": "diffuse", "reflectance": _albedo(mi, mat)},
                 "bsdf_1": {"type": "plastic", "diffuse_reflectance": _albedo(mi, mat), "nonlinear": False}}
    elif mat.kind == "emitter":
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    else:
        raise PanoScanError(f"unknown material kind {mat.kind!r} (known: diffuse, glossy, metal, facade, "
                            "emitter)")
    return {"type": "twosided", "bsdf": inner}


def _mesh(mi: Any, name: str, world: World, mat: Material) -> Any | None:
    verts, faces, uvs = world.meshes[name].arrays()
    if not len(faces):
        return None
    verts = world.to_camera_frame(verts).astype(np.float32)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(_bsdf(mi, mat))
    if mat.kind == "emitter":
        rad = mat.radiance if mat.radiance is not None else (1.0, 1.0, 1.0)
        props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb",
                                                                       "value": [float(c) for c in rad]}})
    mesh = mi.Mesh(name, len(verts), len(faces), has_vertex_normals=False, has_vertex_texcoords=True,
                   props=props)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(verts.ravel())
    params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    params["vertex_texcoords"] = mi.Float(uvs.astype(np.float32).ravel())
    params.update()
    return mesh


def build_scene(mi: Any, world: World, *, height: int, max_depth: int) -> Any:
    """The Mitsuba scene of a world with the equirectangular sensor at the origin (H x 2H film)."""
    sensor = register_spherical_sensor(mi)
    desc: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth), "rr_depth": max(3, int(max_depth) - 1)},
        "sensor": {"type": sensor,
                   "film": {"type": "hdrfilm", "width": 2 * int(height), "height": int(height),
                            "rfilter": {"type": "box"}, "pixel_format": "rgb", "sample_border": False},
                   "sampler": {"type": "independent", "sample_count": 1}},
    }
    if world.sky:
        sun = world.sun_direction()
        desc["sky"] = {"type": "sunsky", "sun_direction": [float(c) for c in sun],
                       "turbidity": float(world.sky["turbidity"]),
                       "albedo": float(world.sky.get("ground_albedo", 0.3)),
                       "sun_scale": float(world.sky.get("sun_scale", 1.0)),
                       "sky_scale": float(world.sky.get("sky_scale", 1.0)),
                       "to_world": mi.ScalarTransform4f(_SKY_TO_WORLD)}
    for name, mat in world.materials.items():
        mesh = _mesh(mi, name, world, mat)
        if mesh is not None:
            desc[f"mesh_{len(desc)}"] = mesh
    return mi.load_dict(desc)


def render_world(world: World, *, height: int, spp: int, max_depth: int, seed: int,
                 variant: str = "llvm_ad_rgb", fallback: str = "scalar_rgb", max_samples_per_pass: int = 1 << 24,
                 progress: Any = None) -> tuple[np.ndarray, str]:
    """Path-trace a world into an ``H x 2H x 3`` float32 linear RGB panorama; returns (rgb, variant used).

    Args:
        world: the scene description.
        height: panorama rows H (the film is 2H wide).
        spp: samples per pixel (split into power-of-two passes).
        max_depth: path depth (2 = direct light only).
        seed: sampler seed (uint32 range); pass k uses a seed derived from (seed, k).
        variant: Mitsuba variant to use; ``fallback`` (with a warning) when it cannot be set.
        fallback: see ``variant``.
        max_samples_per_pass: bound on H*W*spp_pass per ``mi.render`` call (memory).
        progress: optional callable ``(done_passes, total_passes)``.
    """
    if height < 2 or spp < 1 or max_depth < 1:
        raise PanoScanError(f"render_world: need height >= 2, spp >= 1, max_depth >= 1; got height={height}, "
                            f"spp={spp}, max_depth={max_depth}")
    mi, used = import_mitsuba(variant, fallback)
    scene = build_scene(mi, world, height=height, max_depth=max_depth)
    pixels = 2 * height * height
    per_pass = max(1, min(spp, max_samples_per_pass // pixels))
    per_pass = 1 << int(math.floor(math.log2(per_pass)))
    passes = []
    left = spp
    while left > 0:
        k = min(per_pass, 1 << int(math.floor(math.log2(left))))
        passes.append(k)
        left -= k
    acc = np.zeros((height, 2 * height, 3), np.float64)
    for i, k in enumerate(passes):
        pass_seed = int(np.random.SeedSequence([seed & 0xFFFFFFFF, i]).generate_state(1)[0])
        img = np.asarray(mi.render(scene, spp=k, seed=pass_seed), dtype=np.float64)[..., :3]
        acc += img * k
        if progress is not None:
            progress(i + 1, len(passes))
    rgb = acc / spp
    rgb = np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0)
    return np.maximum(rgb, 0.0).astype(np.float32), used
