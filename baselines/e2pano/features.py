"""From a mapped scene to the network's inputs, and the exact augmentations of an equirectangular map.

Pure numpy. The raw per-scene arrays (what the training cache stores and what inference computes) are the
:class:`~baselines.e2pano.mapping.SphericalMap` channels plus the coverage; :func:`network_inputs` derives
the normalised event image, the physics channel, the log count and stacks them. Augmentations act on the raw
arrays, so every derived input stays consistent:

- yaw: a rotation about the vertical axis is a circular shift in longitude; the geometry channel V is
  rotated with it;
- mirror: longitude flipped (V_x negated) with the polarities negated: a mirrored world swept in the same
  direction fires the opposite polarities (``p = sign(grad L . flow)``, and the mirror flips the gradient's
  longitude component), so this is again a physically valid scan.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from baselines.e2pano.mapping import event_image, physics_channel

__all__ = ["RAW_KEYS", "raw_arrays", "yaw_shift", "mirror", "network_inputs", "AUX_CHANNELS", "scene_raw"]

#: The raw arrays of a mapped scene (float32 H x W unless noted; V is 3 x H x W).
RAW_KEYS: tuple[str, ...] = ("polarity", "count", "motion", "V", "coverage")
#: The aux channels the full-resolution head receives, in order.
AUX_CHANNELS: tuple[str, ...] = ("physics", "coverage", "log_count")


def raw_arrays(smap: Any, coverage: np.ndarray) -> dict[str, np.ndarray]:
    """The raw arrays of a :class:`SphericalMap` and its coverage mask (float32 copies)."""
    return {"polarity": np.asarray(smap.polarity, np.float32).copy(),
            "count": np.asarray(smap.count, np.float32).copy(),
            "motion": np.asarray(smap.motion, np.float32).copy(),
            "V": np.asarray(smap.V, np.float32).copy(),
            "coverage": np.asarray(coverage, np.float32).copy()}


def yaw_shift(arrays: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """Rotate the scene by ``k`` columns (+longitude): every H x W array rolled, V rotated about the y axis.

    Other entries (e.g. a ground truth of the same H x W) are rolled too; new arrays, inputs untouched.
    """
    out: dict[str, np.ndarray] = {}
    for key, a in arrays.items():
        out[key] = np.roll(a, int(k), axis=-1)
    if "V" in out:
        W = out["V"].shape[-1]
        d = 2.0 * math.pi * int(k) / W
        c, s = math.cos(d), math.sin(d)
        vx, vy, vz = out["V"]
        out["V"] = np.stack([c * vx + s * vz, vy, -s * vx + c * vz]).astype(np.float32)
    return out


def mirror(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Mirror the longitude (``phi -> -phi``) with the polarities negated (see the module docstring).

    Column j (centre phi_j) maps to the column of -phi_j: ``W - 1 - j``; V_x is negated; ``polarity`` and
    ``motion`` are negated: with ``L'(phi) = L(-phi)``, ``dL'/dphi (phi) = -dL/dphi (-phi)``, and the
    polarity of the same sweep over the mirrored world is the sign of that.
    """
    out: dict[str, np.ndarray] = {}
    for key, a in arrays.items():
        out[key] = np.ascontiguousarray(a[..., ::-1])
    if "V" in out:
        v = out["V"].copy()
        v[0] = -v[0]
        out["V"] = v
    for key in ("polarity", "motion"):
        if key in out:
            out[key] = -out[key]
    return out


def network_inputs(raw: dict[str, np.ndarray], *, percentile: float = 99.0) -> dict[str, np.ndarray]:
    """``ev`` (1 x H x W), ``aux`` (3 x H x W: physics, coverage, log count) and ``V`` (3 x H x W), float32."""
    ev = event_image(raw["polarity"], percentile)
    phys = physics_channel(raw["motion"], raw["count"])
    count = np.asarray(raw["count"], np.float64)
    nz = count[count > 0]
    scale = math.log1p(float(np.percentile(nz, percentile))) if nz.size else 1.0
    logc = np.clip(np.log1p(count) / max(scale, 1e-6), 0.0, 1.0)
    aux = np.stack([phys, np.asarray(raw["coverage"], np.float32), logc.astype(np.float32)])
    return {"ev": ev[None].astype(np.float32), "aux": aux.astype(np.float32),
            "V": np.asarray(raw["V"], np.float32)}


def scene_raw(scene: Any, trajectory: tuple[np.ndarray, np.ndarray], cfg: Any, *,
              threads: int | None = None, timings: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """Map a scene's events with a trajectory: the raw arrays at the map resolution.

    Args:
        scene: a :class:`benchmark.Scene` or :class:`panoscan.format.Scene` (``camera``, ``iter_events``).
        trajectory: ``(t_us, q)`` camera-to-world (the front-end's or the ground truth's).
        cfg: a :class:`~baselines.e2pano.mapping.MappingConfig`.
        threads: parallel slices of the mapping kernel.
        timings: when given, ``map_events`` and ``coverage`` seconds are added to it.
    """
    import time

    from baselines.e2pano.mapping import finalize, map_stream
    from panoscan.geometry import coverage_mask

    H, W = cfg.shape
    t_us = np.asarray(trajectory[0])
    q = np.asarray(trajectory[1], dtype=np.float64)
    camera = scene.camera
    t0 = time.perf_counter()
    n = [0]

    def chunks() -> Any:
        for ev in scene.iter_events(cfg.chunk_events):
            n[0] += len(ev)
            yield ev

    sums = map_stream(chunks, camera, (t_us, q), cfg, threads=threads)
    n_events = int(n[0]) // (2 if cfg.density_control else 1)
    smap = finalize(sums, n_events)
    t1 = time.perf_counter()
    cov = coverage_mask(camera, q, H, W)
    t2 = time.perf_counter()
    if timings is not None:
        timings["map_events"] = timings.get("map_events", 0.0) + (t1 - t0)
        timings["coverage"] = timings.get("coverage", 0.0) + (t2 - t1)
    return raw_arrays(smap, cov)
