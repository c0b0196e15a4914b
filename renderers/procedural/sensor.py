"""A spherical (equirectangular) Mitsuba sensor that follows the docs/FORMAT.md mapping exactly.

Mitsuba has no spherical sensor, so one is registered from Python (``mi.register_sensor``). The film
position sample ``s = ((j + dx) / W, (i + dy) / H)`` of pixel (row i, col j) is the continuous panorama
coordinate ``(u, v) = (s_x W, s_y H)``; with a box reconstruction filter the pixel averages the directions
of ``[j, j+1) x [i, i+1)``. The ray direction, in OUR world frame (OpenCV camera frame at the identity
rotation: x right, y down, z forward), is

    phi = (u / W - 0.5) 2 pi,   theta = (v / H - 0.5) pi,
    d = (cos(theta) sin(phi), sin(theta), cos(theta) cos(phi)),

the inverse of ``phi = atan2(d_x, d_z)``, ``theta = asin(d_y)`` (positive down). Scene geometry is built in
that frame (the ground is at +y) with the camera at the origin.

Row bands (memory): rows ``[r0, r0 + h)`` of the film, ``h`` a power of two and ``r0`` a multiple of ``h``,
render as a film of their own (``h`` rows, sensor properties ``band_row0 = r0`` and ``full_height = H``) and
give exactly the pixels of the whole film. Mitsuba hands the sensor band positions ``s_y = p'_y / h``, which
it maps back to ``(s_y + r0 / h) h (1 / H)`` with ``r0 / h`` an opaque value: one compiled kernel serves
every band (a cropped film would bake its crop offset into each band's kernel as a literal, one
compilation of ~1.4 s each). :func:`register_band_sampler`'s sampler draws the full film's random streams
for the band's lanes and rounds the film position sample ``dy`` as the full film's ``p_y = row + dy`` is
rounded (``dy' = fl(row + dy) - row``), so that ``p'_y = (row - r0) + dy'`` is ``p_y - r0`` exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SENSOR_NAME", "SAMPLER_NAME", "register_spherical_sensor", "register_band_sampler", "equirect_direction", "direction_to_pixel"]

#: The Mitsuba plugin name of the sensor.
SENSOR_NAME = "panoscan_equirect"
#: The Mitsuba plugin name of the band sampler.
SAMPLER_NAME = "panoscan_band_multijitter"

_registered: set[str] = set()
_registered_sampler: set[str] = set()


def equirect_direction(u: np.ndarray, v: np.ndarray, height: int, width: int) -> np.ndarray:
    """Unit directions (``[..., 3]`` float64) of continuous panorama coordinates (numpy twin of the sensor)."""
    phi = (np.asarray(u, dtype=np.float64) / width - 0.5) * 2.0 * np.pi
    theta = (np.asarray(v, dtype=np.float64) / height - 0.5) * np.pi
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta), np.cos(theta) * np.cos(phi)], axis=-1)


def direction_to_pixel(d: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (u, v) of directions ``[..., 3]`` (docs/FORMAT.md: u = (phi/2pi + 0.5) W, v = (theta/pi + 0.5) H)."""
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    phi = np.arctan2(d[..., 0], d[..., 2])
    theta = np.arcsin(np.clip(d[..., 1], -1.0, 1.0))
    return (phi / (2 * np.pi) + 0.5) * width, (theta / np.pi + 0.5) * height


def register_spherical_sensor(mi: Any) -> str:
    """Register the sensor class for the current Mitsuba variant (idempotent); returns its plugin name."""
    variant = mi.variant()
    if variant in _registered:
        return SENSOR_NAME
    import drjit as dr

    class EquirectSensor(mi.Sensor):
        """Equirectangular sensor in the PanoScan world frame (see the module docstring)."""

        def __init__(self, props: Any) -> None:
            super().__init__(props)
            self._origin = mi.ScalarPoint3f(0.0, 0.0, 0.0)
            #: first row of the band in the full film (-1: the film is the whole panorama)
            self.band_row0 = int(props.get("band_row0", -1))
            self.full_height = int(props.get("full_height", 0))

        def _ray(self, time: Any, sample2: Any) -> Any:
            y = sample2.y
            if self.band_row0 >= 0:  # a row band: back to full-film coordinates
                rows = int(self.film().size().y)
                # the band's index opaque: one compiled kernel for every band (a literal made one each)
                y = (y + dr.opaque(mi.Float, float(self.band_row0 // rows))) * float(rows)
                y = y * float(np.float32(1.0) / np.float32(self.full_height))
            phi = (sample2.x - 0.5) * dr.two_pi
            theta = (y - 0.5) * dr.pi
            st, ct = dr.sincos(theta)
            sp, cp = dr.sincos(phi)
            d = mi.Vector3f(ct * sp, st, ct * cp)
            return mi.Ray3f(mi.Point3f(self._origin), d, time)

        def sample_ray(self, time: Any, sample1: Any, sample2: Any, sample3: Any, active: Any = True) -> Any:
            return self._ray(time, sample2), mi.Spectrum(1.0)

        def sample_ray_differential(self, time: Any, sample1: Any, sample2: Any, sample3: Any,
                                    active: Any = True) -> Any:
            return mi.RayDifferential3f(self._ray(time, sample2)), mi.Spectrum(1.0)

        def bbox(self) -> Any:
            return mi.ScalarBoundingBox3f(self._origin)

        def to_string(self) -> str:
            return f"EquirectSensor[origin={self._origin}]"

    mi.register_sensor(SENSOR_NAME, lambda props: EquirectSensor(props))
    _registered.add(variant)
    return SENSOR_NAME


def register_band_sampler(mi: Any) -> str:
    """Register the band sampler for the current variant (idempotent); returns its plugin name.

    A ``multijitter`` sampler (property ``sample_count``) whose wavefront lane ``k`` draws the numbers of
    lane ``k + offset`` of a full-film render (attribute ``offset``: the first sample of the band in the
    full film's wavefront), so that a row band reproduces the full render's pixels exactly. It re-derives
    Mitsuba's ``PCG32Sampler`` seeding (TEA of seed and lane) and per-pixel permutation seed for the
    shifted lanes and writes them into an inner Mitsuba ``multijitter``, which draws the samples.

    With ``band = (row0, width)`` (a band film of that width whose first row is ``row0`` in the full film)
    the first 2-D sample after ``seed`` (Mitsuba's film position sample) has its ``y`` rounded as the full
    film rounds ``row + y`` (see the module notes); the lanes' rows follow Mitsuba's wavefront order
    (lane / samples per pixel / width). The band path is traced the same way for every band, the first
    included, and its values (offset, rows) are opaque: one kernel for all bands.
    """
    variant = mi.variant()
    if variant in _registered_sampler:
        return SAMPLER_NAME
    import drjit as dr

    class BandSampler(mi.Sampler):
        """``multijitter`` with the random streams of lanes shifted by ``offset`` (see above)."""

        def __init__(self, props: Any) -> None:
            super().__init__(props)
            count = int(props.get("sample_count", 4))
            self.inner = mi.load_dict({"type": "multijitter", "sample_count": count})
            self.offset = 0
            self.band: tuple[int, int] | None = None
            self.spw = 0  # samples per wavefront; 0: the sample count (what Mitsuba's JIT render uses)
            self._rows: Any = None  # the full-film row of each lane until the position sample is drawn
            mi.Sampler.set_sample_count(self, count)

        def set_sample_count(self, spp: int) -> None:
            self.inner.set_sample_count(spp)
            mi.Sampler.set_sample_count(self, self.inner.sample_count())

        def set_samples_per_wavefront(self, n: int) -> None:
            self.spw = int(n)
            self.inner.set_samples_per_wavefront(n)
            mi.Sampler.set_samples_per_wavefront(self, n)

        def seed(self, seed: Any, wavefront_size: int = 0xFFFFFFFF) -> None:
            # Mitsuba's render does not reach set_samples_per_wavefront of a Python sampler: set it here
            spw_ = self.spw or self.sample_count()
            self.inner.set_samples_per_wavefront(spw_)
            mi.Sampler.seed(self, seed, wavefront_size)
            self.inner.seed(seed, wavefront_size)
            self._rows = None
            if not self.offset and self.band is None:
                return
            seed = mi.UInt32(seed)
            dr.make_opaque(seed)  # a literal seed would compile a kernel per pass and per world
            lane = dr.arange(mi.UInt32, wavefront_size)
            if self.band is not None:
                row0, width = self.band
                self._rows = mi.Float(lane // dr.opaque(mi.UInt32, spw_) // width + dr.opaque(mi.UInt32, row0))
            idx = lane + dr.opaque(mi.UInt32, self.offset)
            v0, v1 = mi.sample_tea_32(dr.opaque(mi.UInt32, 0) + seed, idx)  # base seed 0 (the default)
            rng = mi.PCG32()
            rng.seed(mi.UInt64(v0), mi.UInt64(v1))
            spw = dr.opaque(mi.UInt32, spw_)
            perm = mi.sample_tea_32(dr.opaque(mi.UInt32, 0), spw * (idx // spw) + seed)[0]
            new = [rng.state, rng.inc, None, perm]  # multijitter's traversal order: rng, dimension, permutation
            pos = [0]

            def swap(index: int, *_: Any) -> int:
                k = pos[0]
                pos[0] += 1
                return index if new[k] is None else new[k].index

            self.inner._traverse_1_cb_rw(swap)
            if pos[0] != len(new):
                raise RuntimeError(f"band sampler: unexpected multijitter state ({pos[0]} variables)")

        def next_1d(self, active: Any = True) -> Any:
            return self.inner.next_1d(active)

        def next_2d(self, active: Any = True) -> Any:
            v = self.inner.next_2d(active)
            if self._rows is None:
                return v
            rows, self._rows = self._rows, None
            return mi.Point2f(v.x, (rows + v.y) - rows)  # plain IEEE float ops in Dr.Jit's LLVM IR

        def advance(self) -> None:
            mi.Sampler.advance(self)
            self.inner.advance()

        def schedule_state(self) -> None:
            self.inner.schedule_state()

        def to_string(self) -> str:
            return f"BandSampler[offset={self.offset}, band={self.band}]"

    mi.register_sampler(SAMPLER_NAME, lambda props: BandSampler(props))
    _registered_sampler.add(variant)
    return SAMPLER_NAME
