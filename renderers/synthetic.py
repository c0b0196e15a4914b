"""Analytic panoramas: seeded smooth textures and bright markers at known directions.

Cheap (numpy only, no Mitsuba) and exactly known, so tests and the ``tiny`` generation preset use it, and
geometry checks can place a marker at a known (phi, theta) and look for its events on the sensor.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

from panoscan.config import to_dict
from panoscan.errors import PanoScanError
from renderers.panorama import Panorama

__all__ = ["SyntheticConfig", "SyntheticSource", "synthetic_panorama"]

_KINDS = ("texture", "markers")


@dataclass(frozen=True)
class SyntheticConfig:
    """What the synthetic source draws.

    Attributes:
        height: panorama height H (W = 2H).
        kind: ``texture`` (multi-octave smooth noise with edges, contrast of real scenes) or ``markers``
            (a dim uniform background with Gaussian spots at ``markers``).
        markers: (phi_deg, theta_deg) of each marker (docs/FORMAT.md mapping; theta positive down).
        marker_sigma_deg: angular radius (Gaussian sigma) of a marker.
        background: linear luminance of the markers background.
        contrast: ratio between the brightest and darkest texture luminance (dynamic range).
        count: number of distinct panoramas ``len(source)`` reports.
    """

    height: int = 256
    kind: str = "texture"
    markers: tuple[tuple[float, float], ...] = ((0.0, 0.0), (90.0, -10.0), (-120.0, 15.0), (179.0, 5.0))
    marker_sigma_deg: float = 0.6
    background: float = 0.05
    contrast: float = 50.0
    count: int = 1_000_000

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise PanoScanError(f"synthetic kind {self.kind!r} is not one of {list(_KINDS)}")
        if int(self.height) < 8:
            raise PanoScanError(f"synthetic height must be >= 8, got {self.height}")
        if self.marker_sigma_deg <= 0 or self.contrast < 1 or self.background < 0:
            raise PanoScanError("synthetic marker_sigma_deg must be > 0, contrast >= 1, background >= 0")


def _pixel_angles(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    phi = ((np.arange(W) + 0.5) / W - 0.5) * 2 * np.pi
    theta = ((np.arange(H) + 0.5) / H - 0.5) * np.pi
    return np.broadcast_to(phi[None, :], (H, W)), np.broadcast_to(theta[:, None], (H, W))


def _periodic_noise(rng: np.random.Generator, H: int, W: int, cells: int) -> np.ndarray:
    """Smooth value noise, periodic in longitude, on a (cells/2) x cells lattice upsampled bicubically-ish."""
    gh, gw = max(2, cells // 2), max(2, cells)
    grid = rng.random((gh + 3, gw))
    yy = (np.arange(H) + 0.5) / H * gh + 1.0
    xx = (np.arange(W) + 0.5) / W * gw
    y0, x0 = np.floor(yy).astype(int), np.floor(xx).astype(int)
    fy, fx = yy - y0, xx - x0
    sy, sx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    x1 = (x0 + 1) % gw
    x0 %= gw
    a = grid[y0][:, x0] * (1 - sx) + grid[y0][:, x1] * sx
    b = grid[y0 + 1][:, x0] * (1 - sx) + grid[y0 + 1][:, x1] * sx
    return a * (1 - sy[:, None]) + b * sy[:, None]


def synthetic_panorama(config: SyntheticConfig, seed: int) -> np.ndarray:
    """The H x 2H float32 linear luminance of one synthetic panorama (pure function of config and seed)."""
    H = int(config.height)
    W = 2 * H
    if config.kind == "markers":
        phi, theta = _pixel_angles(H, W)
        d = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta), np.cos(theta) * np.cos(phi)], axis=-1)
        out = np.full((H, W), config.background, np.float64)
        s2 = np.deg2rad(config.marker_sigma_deg) ** 2
        for p_deg, t_deg in config.markers:
            p, t = np.deg2rad(p_deg), np.deg2rad(t_deg)
            m = np.array([np.cos(t) * np.sin(p), np.sin(t), np.cos(t) * np.cos(p)])
            ang2 = np.arccos(np.clip(d @ m, -1, 1)) ** 2
            out += np.exp(-0.5 * ang2 / s2)
        return out.astype(np.float32)
    rng = np.random.default_rng(seed)
    acc = np.zeros((H, W))
    amp, total = 1.0, 0.0
    for cells in (6, 12, 24, 48, 96):
        if cells > W // 2:
            break
        acc += amp * _periodic_noise(rng, H, W, cells)
        total += amp
        amp *= 0.6
    acc /= total
    # Sharp edges: threshold a second noise field into blobs, as real scenes have object boundaries.
    blobs = _periodic_noise(rng, H, W, 16) > 0.55
    acc = 0.7 * acc + 0.3 * blobs
    acc = (acc - acc.min()) / max(acc.max() - acc.min(), 1e-9)
    return (np.exp(np.log(config.contrast) * (acc - 1.0))).astype(np.float32)


class SyntheticSource:
    """Analytic panoramas (seeded noise textures, or markers at known directions); numpy only."""

    name = "synthetic"
    requires: tuple[str, ...] = ()
    accepts_visible = False  # cheap: always rendered whole
    Config = SyntheticConfig

    def __init__(self, config: SyntheticConfig | None = None, **overrides: object) -> None:
        base = config or SyntheticConfig()
        if overrides:
            from panoscan.config import apply_overrides

            base = apply_overrides(base, dict(overrides))
        self.config = base

    def __len__(self) -> int:
        return int(self.config.count)

    def panorama(self, index: int, seed: int) -> Panorama:
        """Panorama ``index`` for a scene seed (markers ignore both: they are fixed by the config)."""
        params = {"config": to_dict(self.config), "seed": int(seed) if self.config.kind == "texture" else 0}
        digest = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()
        lum = synthetic_panorama(self.config, params["seed"])
        return Panorama(id=f"synthetic-{self.config.kind}-{digest[:8]}", luminance=lum, sha256=digest,
                        y_white=1.0, meta={"kind": "synthetic", **params})
