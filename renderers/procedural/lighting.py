"""Light for the procedural worlds: the sky baked into an envmap, the sun as an analytic light, a split integrator.

Mitsuba's ``sunsky`` is evaluated once per world on a small lat-long grid with the sun removed
(``sun_scale = 0``) and handed to an ``envmap`` emitter (importance-sampled, cheap to evaluate). The sun
becomes an analytic directional light: its irradiance is the sunsky sun radiance integrated over its disc
(so colour and strength follow the sunsky model and turbidity) and it is lit by one shadow ray per shading
point, which is noise-free. The disc itself is added where a camera ray escapes within the sun's aperture.

The integrator ``panoscan_split`` (registered from Python) writes the light of each sample in separate
channels so that only the noisy part is filtered (:mod:`renderers.procedural.denoise`):

- ``emit``: light seen directly (sky, sun disc, lamps); exact.
- ``sun``: the sun's direct light at the first hit (BSDF times irradiance, shadow ray); exact up to
  pixel antialiasing, so sun shadows stay sharp at full resolution.
- ``rest`` (only when ``rest=True``): everything else up to two bounces (sky and lamps by next-event
  estimation with MIS at the first hit, one BSDF-sampled bounce lit by sun, sky and lamps).
- ``albedo``, ``normal``, ``position``: the guides of the filter (first hit; zero where the ray escapes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["SunSky", "INTEGRATOR_NAME", "CHANNELS", "bake_sunsky", "register_split_integrator"]

#: The Mitsuba plugin name of the integrator.
INTEGRATOR_NAME = "panoscan_split"
#: Output channels of the integrator after Mitsuba's RGB (name, width); the RGB is ``emit + sun``.
CHANNELS: tuple[tuple[str, int], ...] = (("rest", 3), ("albedo", 3), ("normal", 3), ("position", 3), ("hit", 1))
#: Sunsky's local frame has +z up, ours -y up: this rotation maps local (x, y, z) to world (x, -z, y).
SKY_TO_WORLD = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
#: Sunsky's default sun aperture (degrees, full angle).
SUN_APERTURE_DEG = 0.5358

_registered: set[str] = set()


@dataclass(frozen=True)
class SunSky:
    """A baked sky and an analytic sun, both in the PanoScan world frame.

    Attributes:
        envmap: ``h x 2h x 3`` float32 sky radiance in Mitsuba's envmap layout (identity ``to_world``).
        sun_direction: unit vector towards the sun.
        sun_irradiance: RGB irradiance of the sun on a surface facing it.
        sun_radiance: mean RGB radiance of the disc (``sun_irradiance / solid angle``).
        cos_aperture: cosine of the disc's angular radius.
    """

    envmap: np.ndarray
    sun_direction: tuple[float, float, float]
    sun_irradiance: tuple[float, float, float]
    sun_radiance: tuple[float, float, float]
    cos_aperture: float


def envmap_directions(height: int) -> np.ndarray:
    """Directions of the texel centres of an ``h x 2h`` Mitsuba envmap with identity ``to_world``."""
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(2 * height) + 0.5) / (2 * height)
    theta, phi = np.meshgrid(v * np.pi, u * 2 * np.pi, indexing="ij")
    # Mitsuba's envmap: u = atan2(x, -z) / 2pi, v = acos(y) / pi
    return np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], axis=-1)


def _eval_emitter(mi: Any, emitter: Any, d: np.ndarray) -> np.ndarray:
    import drjit as dr

    d = np.asarray(d, np.float64).reshape(-1, 3)
    si = dr.zeros(mi.SurfaceInteraction3f, d.shape[0])
    si.wi = mi.Vector3f(*(mi.Float(np.ascontiguousarray(-d[:, k], np.float32)) for k in range(3)))
    out = np.asarray(emitter.eval(si), np.float64)
    return out.reshape(3, -1).T if out.shape[0] == 3 and out.ndim == 2 and out.shape[1] == d.shape[0] else out


def bake_sunsky(mi: Any, sky: dict, sun_direction: np.ndarray, height: int = 256) -> SunSky:
    """Bake the sunsky of ``sky`` (world parameters) into an envmap plus an analytic sun.

    Args:
        mi: the Mitsuba module (variant set).
        sky: the world's sky parameters (turbidity, ground_albedo, sun_scale, sky_scale).
        sun_direction: unit vector towards the sun (world frame).
        height: envmap rows (width 2 x height).
    """
    sun = np.asarray(sun_direction, np.float64)
    sun = sun / np.linalg.norm(sun)
    base = {"type": "sunsky", "sun_direction": [float(c) for c in sun], "turbidity": float(sky["turbidity"]),
            "albedo": float(sky.get("ground_albedo", 0.3)), "to_world": mi.ScalarTransform4f(SKY_TO_WORLD)}
    sky_only = mi.load_dict({**base, "sun_scale": 0.0, "sky_scale": float(sky.get("sky_scale", 1.0))})
    env = _eval_emitter(mi, sky_only, envmap_directions(height).reshape(-1, 3))
    env = np.maximum(np.nan_to_num(env, nan=0.0, posinf=0.0), 0.0).reshape(height, 2 * height, 3)
    # the sun: integrate the disc radiance on a fine grid of directions around it
    r = np.deg2rad(SUN_APERTURE_DEG) / 2
    n = 48
    g = (np.arange(n) + 0.5) / n * 2.4 * r - 1.2 * r
    a, b = np.meshgrid(g, g, indexing="ij")
    t1 = np.cross(sun, [0.0, 1.0, 0.0] if abs(sun[1]) < 0.9 else [1.0, 0.0, 0.0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(sun, t1)
    dirs = sun + a[..., None] * t1 + b[..., None] * t2
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    sun_only = mi.load_dict({**base, "sun_scale": float(sky.get("sun_scale", 1.0)), "sky_scale": 0.0})
    rad = np.nan_to_num(_eval_emitter(mi, sun_only, dirs.reshape(-1, 3)), nan=0.0, posinf=0.0)
    cell = (2.4 * r / n) ** 2  # solid angle of a grid cell (small-angle)
    irr = np.maximum(rad, 0.0).sum(axis=0) * cell
    omega = 2 * np.pi * (1 - np.cos(r))
    return SunSky(envmap=env.astype(np.float32), sun_direction=tuple(float(c) for c in sun),
                  sun_irradiance=tuple(float(c) for c in irr), sun_radiance=tuple(float(c) for c in irr / omega),
                  cos_aperture=float(np.cos(r)))


def register_split_integrator(mi: Any) -> str:
    """Register the ``panoscan_split`` integrator for the current variant (idempotent); returns its name.

    Properties: ``rest`` (bool, compute the indirect channel), ``max_depth`` (1: emission only, 2: direct
    light, 3: one indirect bounce), ``sun_x/y/z`` (towards the sun),
    ``sun_er/eg/eb`` (irradiance), ``sun_lr/lg/lb`` (disc radiance), ``sun_cos`` (cos of the disc radius).
    """
    variant = mi.variant()
    if variant in _registered:
        return INTEGRATOR_NAME
    import drjit as dr

    def mis(a: Any, b: Any) -> Any:
        a2 = a * a
        return dr.detach(dr.select(a > 0, a2 / (a2 + b * b), 0.0))

    class SplitIntegrator(mi.SamplingIntegrator):
        """Emission, sun and the rest of the light in separate channels (see the module docstring)."""

        def __init__(self, props: Any) -> None:
            super().__init__(props)
            self.rest = bool(props.get("rest", False))
            self.depth = int(props.get("max_depth", 3))
            self.sun_d = mi.ScalarVector3f(props.get("sun_x", 0.0), props.get("sun_y", -1.0),
                                           props.get("sun_z", 0.0))
            self.sun_e = mi.ScalarColor3f(props.get("sun_er", 0.0), props.get("sun_eg", 0.0),
                                          props.get("sun_eb", 0.0))
            self.sun_l = mi.ScalarColor3f(props.get("sun_lr", 0.0), props.get("sun_lg", 0.0),
                                          props.get("sun_lb", 0.0))
            self.sun_cos = float(props.get("sun_cos", 1.0))
            self.has_sun = bool(max(self.sun_e) > 0)

        def aov_names(self) -> list[str]:
            return [f"{name}.{c}" if width > 1 else name for name, width in CHANNELS for c in "XYZ"[:width]
                    if self.rest or name != "rest"]

        def _sun(self, scene: Any, si: Any, bsdf: Any, ctx: Any, active: Any) -> Any:
            if not self.has_sun:
                return mi.Color3f(0.0)
            d = mi.Vector3f(self.sun_d)
            val = bsdf.eval(ctx, si, si.to_local(d), active)
            lit = active & ~scene.ray_test(si.spawn_ray(d), active)
            return dr.select(lit, val * mi.Color3f(self.sun_e), 0.0)

        def _vertex2(self, scene: Any, sampler: Any, ctx: Any, ray2: Any, si2: Any, active: Any) -> Any:
            """Sun and light-sampled sky and lamps at a second vertex."""
            v2 = active & si2.is_valid()
            bsdf2 = si2.bsdf(ray2)
            light2 = self._sun(scene, si2, bsdf2, ctx, v2)
            smooth2 = v2 & mi.has_flag(bsdf2.flags(), mi.BSDFFlags.Smooth)
            ds3, em_w3 = scene.sample_emitter_direction(si2, sampler.next_2d(smooth2), True, smooth2)
            ok = smooth2 & (ds3.pdf != 0)
            b3 = bsdf2.eval(ctx, si2, si2.to_local(ds3.d), ok)
            return light2 + dr.select(ok, b3 * em_w3, 0.0)

        def sample(self, scene: Any, sampler: Any, ray: Any, medium: Any = None, active: Any = True) -> Any:
            ray = mi.Ray3f(ray)
            ctx = mi.BSDFContext()
            ctx_smooth = mi.BSDFContext()
            ctx_smooth.type_mask = int(mi.BSDFFlags.Smooth)
            ctx_delta = mi.BSDFContext()
            ctx_delta.type_mask = int(mi.BSDFFlags.Delta)
            si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
            valid = active & si.is_valid()
            emit = mi.Color3f(si.emitter(scene, active).eval(si, active))
            if self.has_sun:
                disc = active & ~valid & (dr.dot(ray.d, mi.Vector3f(self.sun_d)) > self.sun_cos)
                emit += dr.select(disc, mi.Color3f(self.sun_l), 0.0)
            bsdf = si.bsdf(ray)
            sun = self._sun(scene, si, bsdf, ctx, valid) if self.depth >= 2 else mi.Color3f(0.0)
            albedo = dr.select(valid, mi.Color3f(bsdf.eval_diffuse_reflectance(si, valid)), 0.0)
            normal = dr.select(valid, si.sh_frame.n, 0.0)
            pos = dr.select(valid, mi.Vector3f(si.p), 0.0)
            rest = mi.Color3f(0.0)
            if self.depth >= 2:
                # mirror-like lobes (window glass): one reflected ray, kept out of the filtered light
                has_delta = valid & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Delta)
                bs, b_w = bsdf.sample(ctx_delta, si, sampler.next_1d(has_delta), sampler.next_2d(has_delta),
                                      has_delta)
                go = has_delta & (bs.pdf > 0) & (dr.max(b_w) > 0)
                ray2 = si.spawn_ray(si.to_world(bs.wo))
                si2 = scene.ray_intersect(ray2, ray_flags=mi.RayFlags.All, coherent=False, active=go)
                spec = mi.Color3f(si2.emitter(scene, go).eval(si2, go))
                if self.has_sun:
                    glint = go & ~si2.is_valid() & (dr.dot(ray2.d, mi.Vector3f(self.sun_d)) > self.sun_cos)
                    spec += dr.select(glint, mi.Color3f(self.sun_l), 0.0)
                spec += self._vertex2(scene, sampler, ctx, ray2, si2, go)
                emit += dr.select(go, b_w * spec, 0.0)
            if self.rest and self.depth >= 2:
                # next-event estimation of sky and lamps, MIS with the BSDF
                smooth = valid & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                ds, em_w = scene.sample_emitter_direction(si, sampler.next_2d(valid), True, smooth)
                ok = smooth & (ds.pdf != 0)
                b_val, b_pdf = bsdf.eval_pdf(ctx_smooth, si, si.to_local(ds.d), ok)
                w = dr.select(ds.delta, 1.0, mis(ds.pdf, b_pdf))
                rest += dr.select(ok, em_w * b_val * w, 0.0)
            if self.rest and self.depth >= 3:
                # one BSDF-sampled bounce
                bs, b_w = bsdf.sample(ctx_smooth, si, sampler.next_1d(valid), sampler.next_2d(valid), valid)
                go = valid & (bs.pdf > 0)
                ray2 = si.spawn_ray(si.to_world(bs.wo))
                si2 = scene.ray_intersect(ray2, ray_flags=mi.RayFlags.All, coherent=False, active=go)
                delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                em2 = si2.emitter(scene, go)
                ds2 = mi.DirectionSample3f(scene, si2, si)
                pdf_em = scene.pdf_emitter_direction(si, ds2, go & ~delta)
                w2 = dr.select(delta, 1.0, mis(bs.pdf, pdf_em))
                rest += dr.select(go, b_w * mi.Color3f(em2.eval(si2, go)) * w2, 0.0)
                # the second vertex, lit by the sun and by light sampling of sky and lamps
                rest += dr.select(go & si2.is_valid(), b_w * self._vertex2(scene, sampler, ctx, ray2, si2, go), 0.0)
            out = emit + sun
            aovs = [rest.x, rest.y, rest.z] if self.rest else []
            aovs += [albedo.x, albedo.y, albedo.z, normal.x, normal.y, normal.z,
                    pos.x, pos.y, pos.z, dr.select(valid, 1.0, 0.0)]
            return mi.Spectrum(out), active, aovs

        def to_string(self) -> str:
            return f"SplitIntegrator[rest={self.rest}]"

    mi.register_integrator(INTEGRATOR_NAME, lambda props: SplitIntegrator(props))
    _registered.add(variant)
    return INTEGRATOR_NAME
