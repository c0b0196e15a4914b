"""Translate a :class:`~renderers.procedural.geometry.World` into a Mitsuba scene and render it.

The scene holds the meshes and the sky baked into an ``envmap``; the sun is analytic and everything is
rendered by the split integrator of :mod:`renderers.procedural.lighting` (emission + sun exact at full
resolution; the rest of the light at a reduced resolution, filtered by :mod:`renderers.procedural.denoise`
and upsampled). The sampler is ``multijitter`` (stratified: +3 dB over ``independent`` at 16 spp, same cost).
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
from renderers.procedural.lighting import CHANNELS, SunSky, bake_sunsky, register_split_integrator
from renderers.procedural.sensor import register_band_sampler, register_spherical_sensor

__all__ = ["import_mitsuba", "build_scene", "render_world", "band_rows", "full_rows"]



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


def _follow_thread_budget() -> None:
    """Give Dr.Jit the thread count numba has here: the budget of this worker (``panoscan.pipeline.execution``).

    Dr.Jit otherwise starts one thread per core in every process, so K generate workers ran K times the
    machine's cores while rendering, and a one-thread worker spent ~20 % more CPU on a panorama.
    """
    import drjit as dr
    import numba

    n = int(numba.get_num_threads())
    if dr.thread_count() != n:
        dr.set_thread_count(n)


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


def build_scene(mi: Any, world: World, *, height: int, sky: SunSky | None = None) -> Any:
    """The Mitsuba scene of a world: its meshes, the baked sky ``envmap`` and the equirectangular sensor (H x 2H).

    The sun is not a Mitsuba emitter: the split integrator lights it analytically (see
    :mod:`renderers.procedural.lighting`).
    """
    desc: dict[str, Any] = {"type": "scene", "sensor": _sensor(mi, height)}
    if sky is not None:
        # with lamps in the scene (interiors), most sky samples would hit walls: sample the lamps more
        lamps = any(m.kind == "emitter" for m in world.materials.values())
        desc["sky"] = {"type": "envmap", "bitmap": mi.Bitmap(sky.envmap),
                       "sampling_weight": SKY_SAMPLING_WEIGHT_WITH_LAMPS if lamps else 1.0}
    for name, mat in world.materials.items():
        mesh = _mesh(mi, name, world, mat)
        if mesh is not None:
            desc[f"mesh_{len(desc)}"] = mesh
    return mi.load_dict(desc)


def _sensor(mi: Any, height: int, band: tuple[int, int] | None = None) -> dict:
    """The sensor of an ``height x 2 height`` film; ``band = (row0, rows)``: of those rows only.

    A band is a film of its own (``rows x 2 height``) whose sensor maps it into the full film
    (:mod:`renderers.procedural.sensor`), not a cropped film: a crop offset is a literal in Mitsuba's
    kernels, so every band would compile its own.
    """
    rows = int(height) if band is None else int(band[1])
    film: dict[str, Any] = {"type": "hdrfilm", "width": 2 * int(height), "height": rows,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb", "sample_border": False}
    desc: dict[str, Any] = {"type": register_spherical_sensor(mi), "film": film,
                            "sampler": {"type": "multijitter", "sample_count": 1}}
    if band is not None:
        desc.update(band_row0=int(band[0]), full_height=int(height))
        desc["sampler"]["type"] = register_band_sampler(mi)
    return desc


def band_rows(height: int, max_band_pixels: int) -> int:
    """Rows of the bands a ``height``-row render is split into (``height``: one band).

    The largest power of two dividing ``height`` whose band (``rows x 2 height`` pixels) fits in
    ``max_band_pixels`` (at least 1 row); a band of a power-of-two number of rows starting at a multiple of
    it renders bit-identical pixels (see :mod:`renderers.procedural.sensor`).
    """
    if 2 * height * height <= max_band_pixels:
        return height
    rows = height & -height  # largest power of two dividing height
    while rows > 1 and 2 * height * rows > max_band_pixels:
        rows //= 2
    return rows


def _integrator(mi: Any, sky: SunSky | None, *, rest: bool, max_depth: int) -> Any:
    props: dict[str, Any] = {"type": register_split_integrator(mi), "rest": bool(rest), "max_depth": int(max_depth)}
    if sky is not None:
        for k, c in enumerate("xyz"):
            props[f"sun_{c}"] = float(sky.sun_direction[k])
        for k, c in enumerate("rgb"):
            props[f"sun_e{c}"] = float(sky.sun_irradiance[k])
            props[f"sun_l{c}"] = float(sky.sun_radiance[k])
        props["sun_cos"] = float(sky.cos_aperture)
    return mi.load_dict(props)


def _passes(spp: int, pixels: int, max_samples_per_pass: int) -> list[int]:
    """Power-of-two sample counts (at most 16) summing to ``spp``, each pass within the sample budget."""
    # at most 16 a pass: the multijitter sampler stratifies 1, 2, 4, 8, 16 samples exactly (32 -> 5 x 7)
    per_pass = max(1, min(spp, 16, max_samples_per_pass // max(pixels, 1)))
    per_pass = 1 << int(math.floor(math.log2(per_pass)))
    out, left = [], spp
    while left > 0:
        k = min(per_pass, 1 << int(math.floor(math.log2(left))))
        out.append(k)
        left -= k
    return out


def _render(mi: Any, scene: Any, sensor: Any, integrator: Any, spp: int, seed: int, max_samples_per_pass: int,
            tick: Any) -> np.ndarray:
    """Average of ``spp`` samples per pixel (float32 ``H x W x C``), in bitwise-reproducible passes.

    A row-band sensor (:func:`_sensor` with ``band``) gives the band's rows of the full film's render: the
    passes are those of the full film and the sampler's streams are shifted to the band's first sample.
    """
    size = sensor.film().size()
    row0 = int(getattr(sensor, "band_row0", -1))
    full = (int(size[0]), int(size[1]) if row0 < 0 else int(sensor.full_height))
    passes = _passes(spp, full[0] * full[1], max_samples_per_pass)
    acc: np.ndarray | None = None
    for i, k in enumerate(passes):
        pass_seed = int(np.random.SeedSequence([seed & 0xFFFFFFFF, i]).generate_state(1)[0])
        if row0 >= 0:
            sampler = sensor.sampler()
            sampler.offset = row0 * full[0] * k
            sampler.band = (row0, full[0])
        img = np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=k, seed=pass_seed),
                       dtype=np.float32, copy=True)  # own the memory: Mitsuba's tensor is freed here
        if len(passes) > 1:
            img *= np.float32(k / spp)
        if acc is None:
            acc = img
        else:
            acc += img
        del img
        tick()
    if acc is None:
        raise PanoScanError("render_world: no render pass ran")
    return _sanitize(acc)


def _sanitize(x: np.ndarray) -> np.ndarray:
    """Zero NaN/Inf in place (rare Mitsuba outliers); cheaper than ``np.nan_to_num`` on large images."""
    bad = ~np.isfinite(x)
    if bad.any():
        x[bad] = 0.0
    return x


#: Emitter-sampling weight of the sky (lamps: 1) in worlds that have lamps.
SKY_SAMPLING_WEIGHT_WITH_LAMPS = 0.3
#: Albedo floor (per channel) when dividing the light by the albedo (black materials, metals).
ALBEDO_FLOOR = 0.02


def _split(img: np.ndarray, rest: bool) -> dict[str, np.ndarray]:
    out = {"rgb": img[..., :3]}
    k = 3
    for name, width in CHANNELS:
        if name == "rest" and not rest:
            continue
        out[name] = img[..., k:k + width]
        k += width
    hit = out.pop("hit")
    out["valid"] = hit[..., 0] > 0
    cov = np.maximum(hit, np.float32(1e-6))
    # guides per hit (antialiased pixels at silhouettes mix hits and sky)
    out["position"] = out["position"] / cov
    out["guide_albedo"] = out["albedo"] / cov
    n = out["normal"]
    out["normal"] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), np.float32(1e-6))
    return out


def render_world(world: World, *, height: int, spp: int, max_depth: int, seed: int,
                 variant: str = "llvm_ad_rgb", fallback: str = "scalar_rgb", max_samples_per_pass: int = 1 << 24,
                 progress: Any = None, lighting_scale: int = 1, lighting_spp: int | None = None,
                 denoise: bool = True, sky_height: int = 256, timings: dict | None = None,
                 max_band_pixels: int = 1 << 21, visible: tuple[int, int] | None = None) -> tuple[np.ndarray, str]:
    """Render a world into an ``H x 2H x 3`` float32 linear RGB panorama; returns (rgb, variant used).

    The light seen directly and the sun's direct light are rendered at ``height`` with ``spp`` samples;
    the rest (sky, lamps, one bounce) at ``height / lighting_scale`` with ``lighting_spp`` samples in two
    independent halves, divided by the albedo, filtered (:func:`renderers.procedural.denoise.atrous`,
    noise from the halves' difference), upsampled to ``height`` and multiplied by the full-resolution
    albedo. With ``lighting_scale = 1`` one render gives everything.

    Args:
        world: the scene description.
        height: panorama rows H (the film is 2H wide).
        spp: samples per pixel of the full-resolution render.
        max_depth: 1 = emitters seen directly, 2 = direct light, 3 = plus one indirect bounce (larger = 3).
        seed: sampler seed (uint32 range); each render pass uses a seed derived from it.
        variant: Mitsuba variant to use; ``fallback`` (with a warning) when it cannot be set.
        fallback: see ``variant``.
        max_samples_per_pass: bound on H*W*spp_pass per ``mi.render`` call (memory).
        progress: optional callable ``(done_passes, total_passes)``.
        lighting_scale: integer reduction of the resolution of the noisy light (1, 2, 4, ...).
        lighting_spp: samples per pixel of that render (default ``spp``); >= 2 to denoise.
        denoise: filter the noisy light (else it is averaged as rendered).
        sky_height: rows of the baked sky envmap.
        timings: optional dict that receives the seconds of each stage.
        max_band_pixels: bound on the pixels of one band of the full-resolution render (memory: about
            100 bytes a pixel); the bands give bit-identical pixels (:func:`band_rows`).
        visible: rows ``(r0, r1)`` that some view will sample (None: all). With the split light
            (``lighting_scale > 1``) only the full-resolution bands that hold them are rendered, and those rows
            come out bit-identical to a render of the whole panorama; the other rows show the light of the
            low-resolution render (filtered like the rest, texture and sun at that resolution): a preview of
            what no sensor pixel sees. Other settings render everything.
    """
    import time

    lspp = int(spp if lighting_spp is None else lighting_spp)
    if height < 2 or spp < 1 or max_depth < 1 or lspp < 1 or lighting_scale < 1:
        raise PanoScanError(f"render_world: need height >= 2, spp >= 1, max_depth >= 1, lighting_spp >= 1, "
                            f"lighting_scale >= 1; got height={height}, spp={spp}, max_depth={max_depth}, "
                            f"lighting_spp={lspp}, lighting_scale={lighting_scale}")
    if max_band_pixels < 1:
        raise PanoScanError(f"render_world: max_band_pixels must be >= 1, got {max_band_pixels}")
    if height % lighting_scale or (height // lighting_scale) < 2:
        raise PanoScanError(f"render_world: height {height} must be a multiple of lighting_scale "
                            f"{lighting_scale} with at least 2 rows left")
    if visible is not None and not (0 <= int(visible[0]) < int(visible[1]) <= height):
        raise PanoScanError(f"render_world: visible rows must be (r0, r1) with 0 <= r0 < r1 <= height = {height}, "
                            f"got {visible}")
    t: dict = timings if timings is not None else {}
    t0 = time.perf_counter()
    mi, used = import_mitsuba(variant, fallback)
    _follow_thread_budget()
    sky = bake_sunsky(mi, world.sky, world.sun_direction(), sky_height) if world.sky else None
    scene = build_scene(mi, world, height=height, sky=sky)
    t["scene"] = time.perf_counter() - t0
    need_rest = max_depth >= 2
    halves = need_rest and denoise and lspp >= 2
    lo_h = height // lighting_scale
    full, band = _view_plan(height, lighting_scale, max_depth, max_band_pixels, visible)
    n_lo = (2 if halves else 1) * len(_passes(lspp // 2 if halves else lspp, 2 * lo_h * lo_h, max_samples_per_pass))
    rows = band if need_rest and lighting_scale > 1 else height
    n_hi = len(_passes(spp, 2 * height * height, max_samples_per_pass)) if lighting_scale > 1 or not need_rest else 0
    n_hi *= (full[1] - full[0]) // rows
    total, done = n_lo * need_rest + n_hi, [0]

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    t0 = time.perf_counter()
    if not need_rest:
        hi = _split(_render(mi, scene, scene.sensors()[0], _integrator(mi, sky, rest=False, max_depth=max_depth),
                            spp, seed, max_samples_per_pass, tick), rest=False)
        t["render"] = time.perf_counter() - t0
        return _finish(hi["rgb"]), used
    integ = _integrator(mi, sky, rest=True, max_depth=max_depth)
    sensor_lo = scene.sensors()[0] if lighting_scale == 1 else mi.load_dict(_sensor(mi, lo_h))
    if halves:
        a = _split(_render(mi, scene, sensor_lo, integ, lspp // 2, seed ^ 0x5A5A5A5A, max_samples_per_pass, tick),
                   rest=True)
        b = _split(_render(mi, scene, sensor_lo, integ, lspp - lspp // 2, seed ^ 0x3C3C3C3C,
                           max_samples_per_pass, tick), rest=True)
        wa = np.float32((lspp // 2) / lspp)
        lo = {k: (a[k] * wa + b[k] * (1 - wa) if k != "valid" else a[k] | b[k]) for k in a}
    else:
        a = b = None
        lo = _split(_render(mi, scene, sensor_lo, integ, lspp, seed ^ 0x5A5A5A5A, max_samples_per_pass, tick),
                    rest=True)
    t["render_light"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if not denoise:
        if lighting_scale == 1:
            return _finish(lo["rgb"] + lo["rest"]), used
        irr = _demodulate(lo)
    else:
        from renderers.procedural.denoise import atrous, luminance_variance

        if halves:
            ia, ib = _demodulate(a), _demodulate(b)
            irr = ia * wa + ib * (1 - wa)
            var = luminance_variance(ia, ib, lo["valid"])
            del ia, ib
        else:
            irr = _demodulate(lo)
            var = np.full(irr.shape[:2], np.float32(np.mean(irr) ** 2 + 1e-6))
        irr = atrous(irr, var, lo["normal"], lo["position"], lo["guide_albedo"], lo["valid"])
        del var
    del a, b
    t["denoise"] = time.perf_counter() - t0
    if lighting_scale == 1:
        t["render_full"] = 0.0
        t0 = time.perf_counter()
        rgb = _remodulate(irr, lo)
        t["denoise"] += time.perf_counter() - t0
        return _finish(rgb), used
    from renderers.procedural.denoise import upsample

    # the full resolution in row bands (memory), each upsampled and combined as it comes: the same pixels
    # as one full-film render (see _render and renderers.procedural.sensor)
    integ_hi = _integrator(mi, sky, rest=False, max_depth=max_depth)
    out = np.empty((height, 2 * height, 3), np.float32)
    t["render_full"] = 0.0
    if full != (0, height):  # the rows no view samples: the light at its own resolution (a preview)
        t0 = time.perf_counter()
        preview = _remodulate(irr.copy(), lo)
        for r_a, r_b in ((0, full[0]), (full[1], height)):
            if r_b > r_a:  # whole low-resolution rows (the bands are multiples of the scale)
                block = preview[r_a // lighting_scale:r_b // lighting_scale]
                out[r_a:r_b] = np.repeat(np.repeat(block, lighting_scale, axis=0), lighting_scale, axis=1)
        del preview
        t["denoise"] += time.perf_counter() - t0
    for r0 in range(full[0], full[1], rows):
        t0 = time.perf_counter()
        sensor = scene.sensors()[0] if rows == height else mi.load_dict(_sensor(mi, height, (r0, rows)))
        hi = _split(_render(mi, scene, sensor, integ_hi, spp, seed, max_samples_per_pass, tick), rest=False)
        del sensor
        t["render_full"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        band = upsample(irr, lo["normal"], lo["position"], lo["guide_albedo"], lo["valid"], hi["normal"],
                        hi["position"], hi["guide_albedo"], hi["valid"], row0=r0, full_height=height)
        out[r0:r0 + rows] = _remodulate(band, hi)
        del hi, band
        t["denoise"] += time.perf_counter() - t0
    return _finish(out, copy=False), used


def full_rows(height: int, lighting_scale: int, visible: tuple[int, int] | None, *, max_depth: int = 3,
              max_band_pixels: int = 1 << 21) -> tuple[int, int] | None:
    """The rows :func:`render_world` renders in full for ``visible`` rows with these settings (None: all)."""
    full, _ = _view_plan(height, lighting_scale, max_depth, max_band_pixels, visible)
    return None if full == (0, height) else full


def _view_plan(height: int, scale: int, max_depth: int, max_band_pixels: int,
               visible: tuple[int, int] | None) -> tuple[tuple[int, int], int]:
    """(rows rendered at full resolution, rows per band of that render).

    Without ``visible`` (or without a split light) every row in bands of :func:`band_rows`. With it, the
    whole bands of about 1/16 of the height (a power of two, at least ``scale``) that hold the visible rows.
    """
    rows = band_rows(height, max_band_pixels)
    if visible is None or max_depth < 2 or scale < 2:
        return (0, height), rows
    while rows > scale and rows * 16 > height:
        rows //= 2
    r0 = int(visible[0]) // rows * rows
    r1 = min(height, -(-int(visible[1]) // rows) * rows)
    return (r0, r1), rows


def _demodulate(g: dict) -> np.ndarray:
    """The indirect light of a render divided by its albedo (floored): what the filters work on."""
    return g["rest"] / np.maximum(g["albedo"], ALBEDO_FLOOR)


def _remodulate(irr: np.ndarray, g: dict) -> np.ndarray:
    """Light back on the surfaces of render ``g``: ``irr`` x albedo (0 on misses) + direct light, in place.

    ``irr`` is the filtered, demodulated indirect light; it is returned.
    """
    irr *= np.maximum(g["albedo"], ALBEDO_FLOOR)
    irr[~g["valid"]] = 0.0
    irr += g["rgb"]
    return irr


def _finish(rgb: np.ndarray, copy: bool = True) -> np.ndarray:
    rgb = _sanitize(np.array(rgb, dtype=np.float32, copy=True) if copy else rgb)
    return np.maximum(rgb, 0.0, out=rgb)
