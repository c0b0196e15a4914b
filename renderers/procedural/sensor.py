"""A spherical (equirectangular) Mitsuba sensor that follows DESIGN.md's mapping exactly.

Mitsuba has no spherical sensor, so one is registered from Python (``mi.register_sensor``). The film
position sample ``s = ((j + dx) / W, (i + dy) / H)`` of pixel (row i, col j) is the continuous panorama
coordinate ``(u, v) = (s_x W, s_y H)``; with a box reconstruction filter the pixel averages the directions
of ``[j, j+1) x [i, i+1)``. The ray direction, in OUR world frame (OpenCV camera frame at the identity
rotation: x right, y down, z forward), is

    phi = (u / W - 0.5) 2 pi,   theta = (v / H - 0.5) pi,
    d = (cos(theta) sin(phi), sin(theta), cos(theta) cos(phi)),

the inverse of ``phi = atan2(d_x, d_z)``, ``theta = asin(d_y)`` (positive down). Scene geometry is built in
that frame (the ground is at +y) with the camera at the origin.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SENSOR_NAME", "register_spherical_sensor", "equirect_direction", "direction_to_pixel"]

#: The Mitsuba plugin name of the sensor.
SENSOR_NAME = "panoscan_equirect"

_registered: set[str] = set()


def equirect_direction(u: np.ndarray, v: np.ndarray, height: int, width: int) -> np.ndarray:
    """Unit directions (``[..., 3]`` float64) of continuous panorama coordinates (numpy twin of the sensor)."""
    phi = (np.asarray(u, dtype=np.float64) / width - 0.5) * 2.0 * np.pi
    theta = (np.asarray(v, dtype=np.float64) / height - 0.5) * np.pi
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta), np.cos(theta) * np.cos(phi)], axis=-1)


def direction_to_pixel(d: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (u, v) of directions ``[..., 3]`` (DESIGN.md: u = (phi/2pi + 0.5) W, v = (theta/pi + 0.5) H)."""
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

        def _ray(self, time: Any, sample2: Any) -> Any:
            phi = (sample2.x - 0.5) * dr.two_pi
            theta = (sample2.y - 0.5) * dr.pi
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
