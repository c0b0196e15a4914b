"""The equirectangular mapping of docs/FORMAT.md, coverage masks and spherical event maps.

Longitude ``phi = atan2(d_x, d_z)`` in (-pi, pi], latitude ``theta = asin(d_y)`` (positive DOWN);
continuous pixel coordinates ``u = (phi / 2pi + 0.5) W``, ``v = (theta / pi + 0.5) H``; pixel (row i, col j)
covers ``[j, j+1) x [i, i+1)`` with its centre at ``(j + 0.5, i + 0.5)``. Forward (+z) is the panorama's
centre, +x (right) is at u = 3W/4, up (-y) is the top row, backward (-z) is the seam u = 0 = W.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.geometry.camera import Camera
from panoscan.geometry.rotations import interpolate_quats, matrix_to_quat, quat_angle, quat_to_matrix, slerp

__all__ = ["dir_to_equirect", "equirect_to_dir", "equirect_grid_dirs", "coverage_mask", "view_extent", "event_map",
           "events_to_directions", "select_rotations", "sphere_fraction"]

_CHUNK = 1 << 20


def _check_hw(H: int, W: int) -> None:
    if int(H) != H or int(W) != W or H < 1 or W < 1:
        raise PanoScanError(f"panorama size must be positive integers, got H={H}, W={W}")


def dir_to_equirect(d: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous equirectangular coordinates of directions.

    Args:
        d: [..., 3] directions (need not be unit).
        H: panorama rows.
        W: panorama columns.

    Returns:
        (u [...] in (0, W], v [...] in [0, H]).
    """
    d = np.asarray(d, dtype=np.float64)
    if d.shape[-1:] != (3,):
        raise PanoScanError(f"directions must have a last dimension of 3, got shape {d.shape}")
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    phi = np.arctan2(x, z)
    phi = np.where(phi <= -math.pi, math.pi, phi)
    n = np.sqrt(x * x + y * y + z * z)
    with np.errstate(invalid="ignore", divide="ignore"):
        theta = np.arcsin(np.clip(y / n, -1.0, 1.0))
    u = (phi / (2 * math.pi) + 0.5) * W
    v = (theta / math.pi + 0.5) * H
    return u, v


def equirect_to_dir(u: np.ndarray, v: np.ndarray, H: int, W: int) -> np.ndarray:
    """Unit directions ``[..., 3]`` of continuous equirectangular coordinates (broadcast)."""
    phi = (np.asarray(u, dtype=np.float64) / W - 0.5) * (2 * math.pi)
    theta = (np.asarray(v, dtype=np.float64) / H - 0.5) * math.pi
    phi, theta = np.broadcast_arrays(phi, theta)
    c = np.cos(theta)
    return np.stack([c * np.sin(phi), np.sin(theta), c * np.cos(phi)], axis=-1)


def sphere_fraction(mask: np.ndarray) -> float:
    """Fraction of the sphere's solid angle an equirectangular ``H x W`` mask covers (0..1).

    Each row is weighted by its band's exact area, ``sin(theta_bottom) - sin(theta_top)``: a pixel share
    (``mask.mean()``) overstates what a scan near the poles sees and understates the equator.

    Raises:
        PanoScanError: ``mask`` is not 2-D.
    """
    m = np.asarray(mask)
    if m.ndim != 2 or m.size == 0:
        raise PanoScanError(f"sphere_fraction needs a non-empty H x W mask, got shape {m.shape}")
    H, W = m.shape
    band = np.diff(np.sin((np.arange(H + 1) / H - 0.5) * math.pi)) / 2.0  # rows' shares, summing to 1
    return float(np.dot(band, np.count_nonzero(m, axis=1) / W))


@functools.lru_cache(maxsize=8)
def _grid_dirs(H: int, W: int) -> np.ndarray:
    v = np.arange(H, dtype=np.float64)[:, None] + 0.5
    u = np.arange(W, dtype=np.float64)[None, :] + 0.5
    d = equirect_to_dir(u, v, H, W)
    d.setflags(write=False)
    return d


def equirect_grid_dirs(H: int, W: int) -> np.ndarray:
    """Unit directions ``(H, W, 3)`` of the pixel centres ``(j + 0.5, i + 0.5)`` (cached, read-only)."""
    _check_hw(H, W)
    return _grid_dirs(int(H), int(W))


# ------------------------------------------------------------------------------------------ coverage
def select_rotations(rotations: np.ndarray, max_step_rad: float) -> np.ndarray:
    """Resample a rotation sequence uniformly in arc length so consecutive ones differ by <= max_step_rad.

    Dense sequences (a 1 kHz trajectory) are thinned, sparse ones are filled in by slerp; the first and
    last rotations are kept.

    Args:
        rotations: [T, 3, 3] camera-to-world matrices or [T, 4] quaternions, in scan order.
        max_step_rad: the largest rotation angle between consecutive outputs.

    Returns:
        [M, 4] unit quaternions.
    """
    r = np.asarray(rotations, dtype=np.float64)
    if r.ndim == 3 and r.shape[1:] == (3, 3):
        q = matrix_to_quat(r)
    elif r.ndim == 2 and r.shape[1] == 4:
        q = r / np.linalg.norm(r, axis=-1, keepdims=True)
    else:
        raise PanoScanError(f"rotations must be [T, 3, 3] matrices or [T, 4] quaternions, got shape {r.shape}")
    if len(q) < 2:
        return q.copy()
    step = quat_angle(q[:-1], q[1:])
    s = np.concatenate([[0.0], np.cumsum(step)])
    total = s[-1]
    n = max(int(math.ceil(total / max_step_rad)), 1) + 1
    target = np.linspace(0.0, total, n)
    i = np.clip(np.searchsorted(s, target, side="right") - 1, 0, len(q) - 2)
    seg = s[i + 1] - s[i]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(seg > 0, (target - s[i]) / np.where(seg > 0, seg, 1.0), 0.0)
    return slerp(q[i], q[i + 1], np.clip(frac, 0.0, 1.0))


def _border_bearings(camera: Camera, n: int = 64) -> np.ndarray:
    """Unit bearings of points along the sensor's outer edge (4n + 1 points, corners included)."""
    w, h = camera.width, camera.height
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    xs = -0.5 + t * w
    ys = -0.5 + t * h
    pts = np.concatenate([
        np.stack([xs, np.full(n, -0.5)], -1), np.stack([xs + w / n, np.full(n, h - 0.5)], -1),
        np.stack([np.full(n, -0.5), ys + h / n], -1), np.stack([np.full(n, w - 0.5), ys], -1),
        [[w - 0.5, h - 0.5]],
    ])
    return camera.unproject(pts)


def view_extent(camera: Camera, rotations: np.ndarray, *, max_step_rad: float = 1e-3) -> tuple[float, float]:
    """The band of panorama heights some sensor pixel sees along a scan: ``(v0, v1)`` in [0, 1] (0 = top).

    The image's extreme latitudes lie on its outer edge unless it holds a pole (then 0 or 1), so the edge
    (:func:`_border_bearings`, 257 points) is mapped at poses ``max_step_rad`` apart in arc length. Between
    those samples the true extent can be larger by about the sampling steps (~1e-3 of the height with the
    defaults): callers add a margin.

    Args:
        camera: the camera.
        rotations: [T, 3, 3] camera-to-world matrices (or [T, 4] quaternions) in scan order.
        max_step_rad: largest rotation between the poses tested.
    """
    Rs = quat_to_matrix(select_rotations(rotations, float(max_step_rad)))
    d = np.einsum("tij,nj->tni", Rs, _border_bearings(camera))
    _, v = dir_to_equirect(d, 1, 2)
    v0, v1 = float(v.min()), float(v.max())
    poles = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    for k in range(2):
        _, seen = camera.project(np.einsum("j,tjk->tk", poles[k], Rs))  # world -> camera: d @ R
        if seen.any():
            v0, v1 = (0.0, v1) if k == 0 else (v0, 1.0)
    return max(v0, 0.0), min(v1, 1.0)


def coverage_mask(camera: Camera, rotations: np.ndarray, H: int, W: int, *, max_step_px: float = 0.5
                  ) -> np.ndarray:
    """Which panorama pixel centres some camera pose sees (inside the distorted image).

    The rotations are resampled in arc length so consecutive poses turn by at most ``max_step_px``
    panorama pixels (``pi / H`` rad each); each pose tests only the not-yet-covered pixel centres inside
    the bounding box of its footprint. The boundary is therefore exact up to ``max_step_px``.

    Args:
        camera: the camera.
        rotations: [T, 3, 3] camera-to-world matrices (or [T, 4] quaternions) in scan order.
        H: panorama rows.
        W: panorama columns.
        max_step_px: largest rotation between tested poses, in panorama pixels.

    Returns:
        uint8 (H, W): 1 where seen.
    """
    _check_hw(H, W)
    q = select_rotations(rotations, max_step_px * math.pi / H)
    Rs = quat_to_matrix(q)
    dirs = equirect_grid_dirs(H, W)
    mask = np.zeros((H, W), dtype=bool)
    border = _border_bearings(camera)
    poles = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    margin = 2.0
    for R in Rs:
        bw = border @ R.T
        u, v = dir_to_equirect(bw, H, W)
        _, seen_pole = camera.project(poles @ R)  # world -> camera is R^T d = d @ R
        if seen_pole[0] or seen_pole[1]:
            cols = np.arange(W)
            v0 = 0.0 if seen_pole[0] else v.min()
            v1 = float(H) if seen_pole[1] else v.max()
        else:
            uc, _ = dir_to_equirect(R[:, 2], H, W)
            du = (u - uc + W / 2) % W - W / 2
            if du.max() - du.min() > 0.45 * W:  # very wide footprint: test every column
                du = np.array([-W / 2, W / 2])
            j0 = int(math.floor(uc + du.min() - 0.5 - margin))
            j1 = int(math.ceil(uc + du.max() - 0.5 + margin))
            cols = np.arange(j0, j1 + 1) % W if j1 - j0 + 1 < W else np.arange(W)
            v0, v1 = v.min(), v.max()
        i0 = max(int(math.floor(v0 - 0.5 - margin)), 0)
        i1 = min(int(math.ceil(v1 - 0.5 + margin)), H - 1)
        if i1 < i0:
            continue
        sub = mask[i0:i1 + 1][:, cols]
        ii, jj = np.nonzero(~sub)
        if ii.size == 0:
            continue
        gi, gj = ii + i0, cols[jj]
        _, ok = camera.project(dirs[gi, gj] @ R)
        mask[gi[ok], gj[ok]] = True
    return mask.astype(np.uint8)


# ---------------------------------------------------------------------------------------- event maps
def _batch_rotations(t: np.ndarray, traj_t_us: np.ndarray, traj_q: np.ndarray, batch: int
                     ) -> np.ndarray:
    """One rotation matrix per batch of ``batch`` consecutive events, at the batch's mid time."""
    n = t.shape[0]
    starts = np.arange(0, n, batch)
    ends = np.minimum(starts + batch, n) - 1
    mid = 0.5 * (t[starts].astype(np.float64) + t[ends].astype(np.float64))
    return quat_to_matrix(interpolate_quats(traj_t_us, traj_q, mid))


def _check_events_and_traj(events: np.ndarray, camera: Camera, batch: int) -> None:
    names = getattr(events.dtype, "names", None) or ()
    if not {"x", "y", "t"} <= set(names):
        raise PanoScanError(f"events need fields x, y, t (and p), got {names}")
    if int(batch) != batch or batch < 1:
        raise PanoScanError(f"batch must be a positive integer, got {batch}")
    if len(events) and (int(events["x"].max()) >= camera.width or int(events["y"].max()) >= camera.height):
        raise PanoScanError(f"event coordinates outside the {camera.width} x {camera.height} sensor")


def _chunk_dirs(ev: np.ndarray, bearings: np.ndarray, traj_t_us: np.ndarray, traj_q: np.ndarray, batch: int,
                sensor_w: int) -> np.ndarray:
    """World directions (unit) of one chunk whose first event starts a batch."""
    from panoscan.geometry._kernels import rotate_bearings

    R = _batch_rotations(ev["t"], traj_t_us, traj_q, batch)
    out = np.empty((len(ev), 3))
    rotate_bearings(bearings, sensor_w, np.ascontiguousarray(ev["x"]), np.ascontiguousarray(ev["y"]), R,
                    batch, out)
    return out


def _flat_bearings(camera: Camera) -> np.ndarray:
    return np.ascontiguousarray(camera.bearings().reshape(-1, 3))


def events_to_directions(events: np.ndarray, camera: Camera, traj_t_us: np.ndarray, traj_q: np.ndarray,
                         batch: int = 100) -> np.ndarray:
    """World directions ``(N, 3)`` of events: ``R(t_batch) * bearing(x, y)``.

    Events are grouped in consecutive batches of ``batch`` (counted from the first event); each batch uses
    one rotation, slerped at the batch's mid time ``(t_first + t_last) / 2``.
    """
    _check_events_and_traj(events, camera, batch)
    n = len(events)
    out = np.empty((n, 3))
    bear = _flat_bearings(camera)
    step = max(_CHUNK // batch, 1) * batch
    for s in range(0, n, step):
        out[s:s + step] = _chunk_dirs(events[s:s + step], bear, traj_t_us, traj_q, batch, camera.width)
    return out


def event_map(events: np.ndarray, camera: Camera, traj_t_us: np.ndarray, traj_q: np.ndarray, H: int, W: int,
              *, signed: bool = False, bilinear: bool = True, batch: int = 100) -> np.ndarray:
    """Accumulate events on the equirectangular panorama.

    Each event votes at ``(u - 0.5, v - 0.5)`` in pixel-index space (so an event whose direction is a pixel
    centre lands entirely on that pixel), bilinearly or at the nearest pixel; columns wrap around, rows
    outside the panorama are dropped. Processed in chunks of about one million events.

    Args:
        events: event array (fields x, y, t, p), sorted by t.
        camera: the sensor's camera model.
        traj_t_us: [N] trajectory times.
        traj_q: [N, 4] camera-to-world quaternions.
        H: panorama rows.
        W: panorama columns.
        signed: vote with the polarity instead of 1.
        bilinear: bilinear voting (else nearest pixel).
        batch: events per rotation.

    Returns:
        float64 (H, W) event map.
    """
    _check_hw(H, W)
    _check_events_and_traj(events, camera, batch)
    if signed and "p" not in events.dtype.names:
        raise PanoScanError(f"signed event maps need a polarity field p, got fields {events.dtype.names}")
    from panoscan.geometry._kernels import splat

    acc = np.zeros(H * W)
    bear = _flat_bearings(camera)
    step = max(_CHUNK // batch, 1) * batch
    none = np.zeros(1)
    for s in range(0, len(events), step):
        ev = events[s:s + step]
        d = _chunk_dirs(ev, bear, traj_t_us, traj_q, batch, camera.width)
        # Unit directions: theta = asin(d_y) directly (vectorised libm beats scalar code here).
        u = np.arctan2(d[:, 0], d[:, 2])
        u[u <= -math.pi] = math.pi
        u *= W / (2 * math.pi)
        u += 0.5 * W - 0.5
        v = np.arcsin(np.clip(d[:, 1], -1.0, 1.0))
        v *= H / math.pi
        v += 0.5 * H - 0.5
        wgt = np.ascontiguousarray(ev["p"], dtype=np.float64) if signed else none
        splat(acc, u, v, wgt, signed, bilinear, H, W)
    return acc.reshape(H, W)
