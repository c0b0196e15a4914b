"""Triangle-mesh building blocks (pure numpy) and the world container the families fill.

Families build in a convenient ground frame G: X right, Y UP, Z backward (ground at Y = 0, metres).
:meth:`World.to_camera_frame` maps G to the PanoScan world frame (x right, y DOWN, z forward, camera at
the origin): ``p = Rx(180) Ry(yaw) (p_G - camera_G)``, a proper rotation (no mirroring). UVs are given in
texture tiles: a material's texture repeats every ``tile`` metres (or per bay for facades).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["MeshBuilder", "Material", "World", "yaw_matrix"]


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about +Y (G frame) by ``yaw`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class MeshBuilder:
    """Accumulates triangles with per-vertex UVs for one material."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._uv: list[np.ndarray] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, verts: np.ndarray, faces: np.ndarray, uvs: np.ndarray) -> None:
        """Append raw vertices ``[n, 3]``, triangles ``[m, 3]`` (local indices) and UVs ``[n, 2]``."""
        verts = np.asarray(verts, np.float64).reshape(-1, 3)
        self._v.append(verts)
        self._uv.append(np.asarray(uvs, np.float64).reshape(-1, 2))
        self._f.append(np.asarray(faces, np.int64).reshape(-1, 3) + self._n)
        self._n += len(verts)

    def quad(self, p0: Any, eu: Any, ev: Any, uv0: tuple[float, float] = (0.0, 0.0),
             uv1: tuple[float, float] | None = None, tile: float | tuple[float, float] = 1.0) -> None:
        """A parallelogram ``p0 + a eu + b ev``; UVs from uv0 to uv1 (default: edge lengths / tile)."""
        p0, eu, ev = (np.asarray(x, np.float64) for x in (p0, eu, ev))
        if uv1 is None:
            tu, tv = (tile, tile) if np.isscalar(tile) else tile  # type: ignore[misc]
            uv1 = (uv0[0] + np.linalg.norm(eu) / tu, uv0[1] + np.linalg.norm(ev) / tv)
        verts = np.stack([p0, p0 + eu, p0 + eu + ev, p0 + ev])
        uvs = np.array([[uv0[0], uv0[1]], [uv1[0], uv0[1]], [uv1[0], uv1[1]], [uv0[0], uv1[1]]])
        self.add(verts, np.array([[0, 1, 2], [0, 2, 3]]), uvs)

    def box(self, center: Any, size: Any, *, yaw: float = 0.0, tile: float = 1.0, bottom: bool = False,
            skip: tuple[str, ...] = ()) -> None:
        """An axis box (rotated ``yaw`` about Y) with its BOTTOM centre at ``center``; faces px nx py ny pz nz."""
        c = np.asarray(center, np.float64)
        sx, sy, sz = (float(s) for s in size)
        R = yaw_matrix(yaw)
        ex, ey, ez = R[:, 0] * sx, R[:, 1] * sy, R[:, 2] * sz
        o = c - ex / 2 - ez / 2
        faces = {
            "nz": (o, ex, ey), "pz": (o + ez + ex, -ex, ey),
            "nx": (o + ez, -ez, ey), "px": (o + ex, ez, ey),
            "py": (o + ey, ex, ez), "ny": (o + ez, ex, -ez),
        }
        for name, (p0, eu, ev) in faces.items():
            if name in skip or (name == "ny" and not bottom):
                continue
            self.quad(p0, eu, ev, tile=tile)

    def cylinder(self, base: Any, height: float, radius: float | tuple[float, float], *, segments: int = 12,
                 tile: float = 1.0, cap: bool = True) -> None:
        """A vertical (+Y) cylinder or truncated cone (radius (bottom, top)) from ``base`` upward."""
        b = np.asarray(base, np.float64)
        r0, r1 = (radius, radius) if np.isscalar(radius) else radius  # type: ignore[misc]
        a = np.linspace(0.0, 2 * np.pi, segments + 1)
        ring = np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], axis=1)
        lo = b + ring * r0
        hi = b + ring * r1 + np.array([0.0, height, 0.0])
        verts = np.concatenate([lo, hi])
        circ = 2 * np.pi * max(r0, r1)
        uvs = np.concatenate([np.stack([a / (2 * np.pi) * circ / tile, np.zeros_like(a)], 1),
                              np.stack([a / (2 * np.pi) * circ / tile, np.full_like(a, height / tile)], 1)])
        n = segments + 1
        i = np.arange(segments)
        faces = np.concatenate([np.stack([i, i + 1, n + i + 1], 1), np.stack([i, n + i + 1, n + i], 1)])
        self.add(verts, faces, uvs)
        if cap and r1 > 0:
            top = b + np.array([0.0, height, 0.0])
            cv = np.concatenate([top[None], hi[:-1]])
            cf = np.stack([np.zeros(segments, int), np.arange(1, segments + 1),
                           np.roll(np.arange(1, segments + 1), -1)], 1)
            self.add(cv, cf, (cv[:, [0, 2]] - top[[0, 2]]) / tile)

    def disk(self, center: Any, radius: float, *, segments: int = 24, tile: float = 1.0) -> None:
        """A horizontal disk (normal +Y) centred at ``center``."""
        c = np.asarray(center, np.float64)
        a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        ring = c + radius * np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], 1)
        verts = np.concatenate([c[None], ring])
        faces = np.stack([np.zeros(segments, int), np.roll(np.arange(1, segments + 1), -1),
                          np.arange(1, segments + 1)], 1)
        self.add(verts, faces, verts[:, [0, 2]] / tile)

    def blob(self, center: Any, radii: Any, rng: np.random.Generator, *, subdiv: int = 2, bumps: float = 0.15,
             tile: float = 1.0) -> None:
        """An ellipsoid (icosphere) with seeded low-frequency bumps: foliage, hedges' tops, bushes."""
        verts, faces = _icosphere(subdiv)
        k = rng.normal(size=(6, 3))
        ph = rng.uniform(0, 2 * np.pi, 6)
        disp = 1.0 + bumps * np.sum(np.sin(verts @ k.T * 2.5 + ph), axis=1) / 3.0
        v = verts * disp[:, None] * np.asarray(radii, np.float64) + np.asarray(center, np.float64)
        uv = np.stack([np.arctan2(verts[:, 0], verts[:, 2]) / np.pi, verts[:, 1]], 1) * np.max(radii) / tile
        self.add(v, faces, uv)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices float64 [n, 3], faces uint32 [m, 3], uvs float64 [n, 2])."""
        if not self._n:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint32), np.zeros((0, 2))
        return (np.concatenate(self._v), np.concatenate(self._f).astype(np.uint32), np.concatenate(self._uv))


_ICO: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _icosphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    if subdiv in _ICO:
        return _ICO[subdiv]
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    verts = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    faces = f
    for _ in range(subdiv):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = np.array(new)
    _ICO[subdiv] = (np.array(verts), faces)
    return _ICO[subdiv]


@dataclass
class Material:
    """A surface description in a small vocabulary that :mod:`renderers.procedural.render` translates.

    kinds: ``diffuse`` (albedo ``rgb`` or ``texture``), ``glossy`` (diffuse base + smooth dielectric coat,
    car paint, glazed tiles, water), ``metal`` (rough conductor, ``alpha``), ``facade`` (``texture`` with
    a ``mask`` of panes: coated where the mask is 1), ``emitter`` (one-sided area light, ``radiance``).
    """

    kind: str
    rgb: tuple[float, float, float] | None = None
    texture: np.ndarray | None = None
    mask: np.ndarray | None = None
    alpha: float = 0.2
    radiance: tuple[float, float, float] | None = None


@dataclass
class World:
    """Everything one procedural panorama needs: materials with their meshes, the sky, the camera."""

    family: str
    camera: tuple[float, float, float]
    yaw: float = 0.0
    sky: dict[str, float] | None = None
    materials: dict[str, Material] = field(default_factory=dict)
    meshes: dict[str, MeshBuilder] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)

    def material(self, name: str, mat: Material) -> MeshBuilder:
        """Register (once) a material and return the mesh builder that collects its triangles."""
        if name not in self.materials:
            self.materials[name] = mat
            self.meshes[name] = MeshBuilder()
        return self.meshes[name]

    def rotation(self) -> np.ndarray:
        """G frame -> PanoScan world frame rotation ``Rx(180) Ry(yaw)``."""
        return np.diag([1.0, -1.0, -1.0]) @ yaw_matrix(self.yaw)

    def to_camera_frame(self, p: np.ndarray) -> np.ndarray:
        """Points ``[..., 3]`` of the G frame in the PanoScan world frame (camera at the origin)."""
        return (np.asarray(p, np.float64) - np.asarray(self.camera)) @ self.rotation().T

    def sun_direction(self) -> np.ndarray | None:
        """Unit direction towards the sun in the PanoScan world frame (None indoors without sky)."""
        if not self.sky:
            return None
        el, az = np.deg2rad(self.sky["sun_elevation_deg"]), np.deg2rad(self.sky["sun_azimuth_deg"])
        d_g = np.array([np.cos(el) * np.sin(az), np.sin(el), -np.cos(el) * np.cos(az)])
        return self.rotation() @ d_g
