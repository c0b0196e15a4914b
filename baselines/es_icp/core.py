"""The pure pieces of ES-ICP, numpy in and numpy out (numba for the per-event loops).

Bearings, event frames, motion compensation, the prediction, point-to-line ICP on the unit sphere and regional density control. numpy in, numpy out; numba for the per-event loops.

Conventions: bearings and map points are unit vectors; ``R`` is camera-to-world (3 x 3); angular
velocities ``omega`` are body-frame (camera axes), rad/s: ``R(t) = R(t_ref) exp(hat(omega) (t - t_ref))``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from baselines.es_icp.kdtree import KDTree, knn
from panoscan.errors import PanoScanError

__all__ = ["event_bearings", "frame_bounds", "compensate", "predict", "body_rate", "icp_align",
           "density_capacity", "cell_index", "density_filter", "select_cap", "ICP_OK", "ICP_FEW_INLIERS"]

#: ICP status codes returned by :func:`icp_align`.
ICP_OK = 0
ICP_FEW_INLIERS = 1


# ----------------------------------------------------------------------------------------- bearings
def event_bearings(x: np.ndarray, y: np.ndarray, camera: object) -> np.ndarray:
    """Undistorted unit bearings ``[n, 3]`` (camera frame) of events at integer pixels ``(x, y)``.

    Looks them up in the camera's per-pixel bearing table (:meth:`panoscan.geometry.Camera.bearings`,
    computed once per camera by inverting the lens model), as EROAM's precomputed undistortion map does.

    Raises:
        PanoScanError: a coordinate outside the sensor.
    """
    table = _flat_table(camera)
    xi = np.asarray(x, dtype=np.int64)
    yi = np.asarray(y, dtype=np.int64)
    w, h = int(camera.width), int(camera.height)  # type: ignore[attr-defined]
    if xi.size and (xi.min() < 0 or yi.min() < 0 or xi.max() >= w or yi.max() >= h):
        raise PanoScanError(f"event coordinates span x [{xi.min()}, {xi.max()}], y [{yi.min()}, {yi.max()}]: "
                            f"outside the {w} x {h} sensor")
    return table[yi * w + xi]


def _flat_table(camera: object) -> np.ndarray:
    return np.ascontiguousarray(camera.bearings().reshape(-1, 3))  # type: ignore[attr-defined]


# ------------------------------------------------------------------------------------------- frames
def frame_bounds(n_events: int, frame_events: int, min_frame_events: int) -> np.ndarray:
    """Start indices ``[F + 1]`` of consecutive event frames of ``frame_events``.

    The last frame is dropped shorter than ``min_frame_events``).
    """
    if frame_events < 1:
        raise PanoScanError(f"frame_events must be >= 1, got {frame_events}")
    starts = np.arange(0, n_events, frame_events, dtype=np.int64)
    ends = np.append(starts[1:], n_events)
    keep = (ends - starts) >= min(min_frame_events, frame_events)
    return np.append(starts[keep], ends[keep][-1:]) if keep.any() else np.zeros(1, np.int64)


# -------------------------------------------------------------------------------- rotations (numba)
@numba.njit(cache=True, nogil=True, inline="always")
def _exp_into(wx: float, wy: float, wz: float, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Rodrigues' formula into ``out`` (3 x 3)."""
    a2 = wx * wx + wy * wy + wz * wz
    if a2 < 1e-16:
        s, c = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
    else:
        a = math.sqrt(a2)
        s, c = math.sin(a) / a, (1.0 - math.cos(a)) / a2
    out[0, 0] = 1.0 - c * (wy * wy + wz * wz)
    out[1, 1] = 1.0 - c * (wx * wx + wz * wz)
    out[2, 2] = 1.0 - c * (wx * wx + wy * wy)
    out[0, 1] = c * wx * wy - s * wz
    out[1, 0] = c * wx * wy + s * wz
    out[0, 2] = c * wx * wz + s * wy
    out[2, 0] = c * wx * wz - s * wy
    out[1, 2] = c * wy * wz - s * wx
    out[2, 1] = c * wy * wz + s * wx


@numba.njit(cache=True, nogil=True)
def _compensate(b: np.ndarray, dt: np.ndarray, omega: np.ndarray) -> np.ndarray:  # pragma: no cover
    out = np.empty_like(b)
    E = np.empty((3, 3))
    for i in range(b.shape[0]):
        _exp_into(omega[0] * dt[i], omega[1] * dt[i], omega[2] * dt[i], E)
        for r in range(3):
            out[i, r] = E[r, 0] * b[i, 0] + E[r, 1] * b[i, 1] + E[r, 2] * b[i, 2]
    return out


def compensate(bearings: np.ndarray, dt_s: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Motion-compensated bearings: each rotated to the frame's reference time, ``exp(hat(omega) dt) b``.

    An event seen at ``t = t_ref + dt`` by a camera turning at the body rate ``omega`` has the world
    direction ``R(t_ref) exp(hat(omega) dt) b``, so the returned bearings all share the pose ``R(t_ref)``.

    Args:
        bearings: ``[n, 3]`` unit bearings.
        dt_s: ``[n]`` event time minus the reference time, seconds.
        omega: ``[3]`` body-frame angular velocity, rad/s.
    """
    b = np.ascontiguousarray(bearings, dtype=np.float64)
    return _compensate(b, np.ascontiguousarray(dt_s, dtype=np.float64), np.asarray(omega, dtype=np.float64))


def body_rate(R_prev: np.ndarray, R_last: np.ndarray, dt_s: float) -> np.ndarray:
    """Body-frame angular velocity (rad/s) that turns ``R_prev`` into ``R_last`` in ``dt_s`` seconds."""
    from panoscan.geometry import so3_log

    if dt_s <= 0:
        return np.zeros(3)
    return so3_log(np.asarray(R_prev).T @ np.asarray(R_last)) / dt_s


def predict(R_last: np.ndarray, omega: np.ndarray, dt_s: float) -> np.ndarray:
    """Constant-velocity guess: ``R_last exp(hat(omega) dt)``."""
    from panoscan.geometry import so3_exp

    return np.asarray(R_last) @ so3_exp(np.asarray(omega, dtype=np.float64) * float(dt_s))


# --------------------------------------------------------------------------------------- ICP (numba)
@numba.njit(cache=True, nogil=True, inline="always")
def _principal_axis(C: np.ndarray, v: np.ndarray) -> None:  # pragma: no cover - compiled
    """Unit eigenvector of the largest eigenvalue of a symmetric PSD 3 x 3 ``C`` into ``v``.

    Power iteration from its largest column; the line direction the SVD of the centred neighbours gives.
    """
    best = 0
    bn = -1.0
    for c in range(3):
        nn = C[0, c] * C[0, c] + C[1, c] * C[1, c] + C[2, c] * C[2, c]
        if nn > bn:
            bn = nn
            best = c
    v[0], v[1], v[2] = C[0, best], C[1, best], C[2, best]
    for _ in range(24):
        a = C[0, 0] * v[0] + C[0, 1] * v[1] + C[0, 2] * v[2]
        b = C[1, 0] * v[0] + C[1, 1] * v[1] + C[1, 2] * v[2]
        c = C[2, 0] * v[0] + C[2, 1] * v[1] + C[2, 2] * v[2]
        nrm = math.sqrt(a * a + b * b + c * c)
        if nrm <= 1e-300:
            break
        v[0], v[1], v[2] = a / nrm, b / nrm, c / nrm
    nrm = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if nrm > 0:
        v[0] /= nrm
        v[1] /= nrm
        v[2] /= nrm


@numba.njit(cache=True, nogil=True)
def _icp(b: np.ndarray, R0: np.ndarray, k: int, max_iter: int, eps: float, min_inliers: int, line_tol2: float,
         res_tol2: float, reassoc: float, nb_r2: float, pts: np.ndarray, node_lo: np.ndarray, node_hi: np.ndarray,
         node_dim: np.ndarray, node_split: np.ndarray, node_left: np.ndarray, node_right: np.ndarray
         ):  # pragma: no cover - compiled
    m = b.shape[0]
    R = R0.copy()
    E = np.empty((3, 3))
    Rn = np.empty((3, 3))
    p0 = np.empty((m, 3))
    dl = np.empty((m, 3))
    ok = np.zeros(m, np.bool_)
    bd = np.empty(k)
    bi = np.empty(k, np.int64)
    sn = np.empty(256, np.int64)
    sd = np.empty(256)
    C = np.empty((3, 3))
    v = np.empty(3)
    moved = np.inf  # rotation since the last association (rad): associate at the first iteration
    n_inl = 0
    iters = 0
    n_assoc = 0
    status = 0
    for it in range(max_iter):
        iters = it + 1
        if moved > reassoc:
            n_assoc += 1
            moved = 0.0
            for i in range(m):
                ax = R[0, 0] * b[i, 0] + R[0, 1] * b[i, 1] + R[0, 2] * b[i, 2]
                ay = R[1, 0] * b[i, 0] + R[1, 1] * b[i, 1] + R[1, 2] * b[i, 2]
                az = R[2, 0] * b[i, 0] + R[2, 1] * b[i, 1] + R[2, 2] * b[i, 2]
                found = knn(ax, ay, az, k, pts, node_lo, node_hi, node_dim, node_split, node_left, node_right,
                            bd, bi, sn, sd, nb_r2)
                if found < k or k < 2:
                    ok[i] = False
                    continue
                cx = cy = cz = 0.0
                for j in range(k):
                    cx += pts[bi[j], 0]
                    cy += pts[bi[j], 1]
                    cz += pts[bi[j], 2]
                cx /= k
                cy /= k
                cz /= k
                for r in range(3):
                    for c in range(3):
                        C[r, c] = 0.0
                for j in range(k):
                    ux = pts[bi[j], 0] - cx
                    uy = pts[bi[j], 1] - cy
                    uz = pts[bi[j], 2] - cz
                    C[0, 0] += ux * ux
                    C[0, 1] += ux * uy
                    C[0, 2] += ux * uz
                    C[1, 1] += uy * uy
                    C[1, 2] += uy * uz
                    C[2, 2] += uz * uz
                C[1, 0] = C[0, 1]
                C[2, 0] = C[0, 2]
                C[2, 1] = C[1, 2]
                _principal_axis(C, v)
                good = True
                for j in range(k):  # every neighbour within the tolerance of the line
                    ux = pts[bi[j], 0] - cx
                    uy = pts[bi[j], 1] - cy
                    uz = pts[bi[j], 2] - cz
                    ex = v[1] * uz - v[2] * uy
                    ey = v[2] * ux - v[0] * uz
                    ez = v[0] * uy - v[1] * ux
                    if ex * ex + ey * ey + ez * ez > line_tol2:
                        good = False
                        break
                ok[i] = good
                p0[i, 0], p0[i, 1], p0[i, 2] = cx, cy, cz
                dl[i, 0], dl[i, 1], dl[i, 2] = v[0], v[1], v[2]
        # Gauss-Newton on the world-frame (left) perturbation: R <- exp(hat(delta)) R.
        # Residual e = d x (a - p0) with a = R b; de/ddelta = -hat(d) hat(a).
        H00 = H01 = H02 = H11 = H12 = H22 = 0.0
        g0 = g1 = g2 = 0.0
        n_inl = 0
        for i in range(m):
            if not ok[i]:
                continue
            ax = R[0, 0] * b[i, 0] + R[0, 1] * b[i, 1] + R[0, 2] * b[i, 2]
            ay = R[1, 0] * b[i, 0] + R[1, 1] * b[i, 1] + R[1, 2] * b[i, 2]
            az = R[2, 0] * b[i, 0] + R[2, 1] * b[i, 1] + R[2, 2] * b[i, 2]
            dx, dy, dz = dl[i, 0], dl[i, 1], dl[i, 2]
            wx, wy, wz = ax - p0[i, 0], ay - p0[i, 1], az - p0[i, 2]
            ex = dy * wz - dz * wy
            ey = dz * wx - dx * wz
            ez = dx * wy - dy * wx
            if ex * ex + ey * ey + ez * ez > res_tol2:
                continue
            n_inl += 1
            # M = hat(d) hat(a) = a d^T - (d . a) I ; J = -M
            da = dx * ax + dy * ay + dz * az
            M00 = ax * dx - da
            M01 = ax * dy
            M02 = ax * dz
            M10 = ay * dx
            M11 = ay * dy - da
            M12 = ay * dz
            M20 = az * dx
            M21 = az * dy
            M22 = az * dz - da
            H00 += M00 * M00 + M10 * M10 + M20 * M20
            H01 += M00 * M01 + M10 * M11 + M20 * M21
            H02 += M00 * M02 + M10 * M12 + M20 * M22
            H11 += M01 * M01 + M11 * M11 + M21 * M21
            H12 += M01 * M02 + M11 * M12 + M21 * M22
            H22 += M02 * M02 + M12 * M12 + M22 * M22
            # g = -J^T e = M^T e
            g0 += M00 * ex + M10 * ey + M20 * ez
            g1 += M01 * ex + M11 * ey + M21 * ez
            g2 += M02 * ex + M12 * ey + M22 * ez
        if n_inl < min_inliers:
            status = 1
            for r in range(3):
                for c in range(3):
                    R[r, c] = R0[r, c]
            break
        # solve H delta = g (symmetric 3 x 3, by the adjugate)
        c00 = H11 * H22 - H12 * H12
        c01 = H02 * H12 - H01 * H22
        c02 = H01 * H12 - H02 * H11
        det = H00 * c00 + H01 * c01 + H02 * c02
        if not abs(det) > 1e-300:
            status = 1
            for r in range(3):
                for c in range(3):
                    R[r, c] = R0[r, c]
            break
        c11 = H00 * H22 - H02 * H02
        c12 = H01 * H02 - H00 * H12
        c22 = H00 * H11 - H01 * H01
        s0 = (c00 * g0 + c01 * g1 + c02 * g2) / det
        s1 = (c01 * g0 + c11 * g1 + c12 * g2) / det
        s2 = (c02 * g0 + c12 * g1 + c22 * g2) / det
        _exp_into(s0, s1, s2, E)
        for r in range(3):
            for c in range(3):
                Rn[r, c] = E[r, 0] * R[0, c] + E[r, 1] * R[1, c] + E[r, 2] * R[2, c]
        for r in range(3):
            for c in range(3):
                R[r, c] = Rn[r, c]
        step = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        moved += step
        if step < eps:
            break
    return R, n_inl, iters, n_assoc, status


def icp_align(bearings: np.ndarray, R0: np.ndarray, tree: KDTree, *, k: int = 5, max_iter: int = 8,
              eps: float = 5e-6, min_inliers: int = 10, line_tol_rad: float = 0.02,
              residual_tol_rad: float = 0.02, reassociate_rad: float = 0.0, neighbour_radius_rad: float = np.inf
              ) -> tuple[np.ndarray, int, int, int, int]:
    """Point-to-line ICP of unit bearings against a spherical map (EROAM's ES-ICP).

    Each bearing ``b`` is put in the world by the current ``R``; its ``k`` nearest map points give a line
    (centroid ``p0`` and principal direction ``d`` of the centred neighbours, i.e. their first right singular
    vector); the line is kept when every neighbour lies within ``line_tol_rad`` of it. Gauss-Newton on
    ``sum |d x (R b - p0)|^2`` over the inliers (residual within ``residual_tol_rad``) updates
    ``R <- exp(hat(delta)) R`` until ``|delta| < eps`` or ``max_iter`` steps. Neighbours are searched again
    when ``R`` has turned by more than ``reassociate_rad`` since the last search (0: at every iteration, as
    EROAM does). Neighbours farther than ``neighbour_radius_rad`` (chord) are not searched for: a point with
    fewer than ``k`` within it has no line.

    Returns:
        ``(R [3, 3], inliers, iterations, associations, status)``; status :data:`ICP_FEW_INLIERS` (fewer than
        ``min_inliers`` inliers, or a singular system) returns ``R0`` unchanged.
    """
    b = np.ascontiguousarray(bearings, dtype=np.float64).reshape(-1, 3)
    R, n_inl, iters, n_assoc, status = _icp(
        b, np.ascontiguousarray(R0, dtype=np.float64), int(k), int(max_iter), float(eps), int(min_inliers),
        float(line_tol_rad) ** 2, float(residual_tol_rad) ** 2, float(reassociate_rad),
        float(neighbour_radius_rad) ** 2, *tree)
    return R, int(n_inl), int(iters), int(n_assoc), int(status)


# ------------------------------------------------------------------------------ regional density control
def density_capacity(cell_deg: float, capacity: int, min_capacity: int = 1) -> np.ndarray:
    """Per latitude row of ``cell_deg`` cells: ``max(min_capacity, floor(capacity cos(lat_centre)))``."""
    n_lat = int(math.ceil(180.0 / cell_deg))
    lat_c = np.radians(-90.0 + (np.arange(n_lat) + 0.5) * cell_deg)
    return np.maximum(min_capacity, np.floor(capacity * np.cos(lat_c))).astype(np.int64)


def cell_index(points: np.ndarray, cell_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(latitude row, longitude column) of unit ``points`` on the docs/FORMAT.md sphere.

    Longitude ``atan2(x, z)``, latitude ``asin(y)`` (positive down), cells of ``cell_deg`` from (-90, -180).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n_lat = int(math.ceil(180.0 / cell_deg))
    n_lon = int(math.ceil(360.0 / cell_deg))
    lat = np.degrees(np.arcsin(np.clip(p[:, 1], -1.0, 1.0)))
    lon = np.degrees(np.arctan2(p[:, 0], p[:, 2]))
    i = np.clip(((lat + 90.0) / cell_deg).astype(np.int64), 0, n_lat - 1)
    j = np.clip(((lon + 180.0) / cell_deg).astype(np.int64), 0, n_lon - 1)
    return i, j


@numba.njit(cache=True, nogil=True)
def _density(ci: np.ndarray, cj: np.ndarray, counts: np.ndarray, cap: np.ndarray) -> np.ndarray:  # pragma: no cover
    keep = np.zeros(ci.shape[0], np.bool_)
    for n in range(ci.shape[0]):
        i, j = ci[n], cj[n]
        if counts[i, j] < cap[i]:
            counts[i, j] += 1
            keep[n] = True
    return keep


def density_filter(points: np.ndarray, counts: np.ndarray, capacity: np.ndarray, cell_deg: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Regional density control: the points a map may still take, first come first kept.

    Args:
        points: ``[n, 3]`` unit candidate points (world frame).
        counts: ``[n_lat, n_lon]`` points already in each cell (not changed).
        capacity: ``[n_lat]`` the cell capacity of each latitude row (:func:`density_capacity`).
        cell_deg: the cell size.

    Returns:
        ``(keep [n] bool, new counts)``.
    """
    ci, cj = cell_index(points, cell_deg)
    new_counts = np.array(counts, dtype=np.int64, copy=True)
    keep = _density(ci, cj, new_counts, np.asarray(capacity, dtype=np.int64))
    return keep, new_counts


@numba.njit(cache=True, nogil=True)
def _select_cap(pts: np.ndarray, n: int, ax: float, ay: float, az: float, cos_r: float) -> np.ndarray:  # pragma: no cover
    sel = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        if pts[i, 0] * ax + pts[i, 1] * ay + pts[i, 2] * az >= cos_r:
            sel[m] = i
            m += 1
    return sel[:m]


def select_cap(points: np.ndarray, axis: np.ndarray, radius_rad: float) -> np.ndarray:
    """Indices of the unit ``points`` within ``radius_rad`` of the unit ``axis`` (a spherical cap)."""
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    a = np.asarray(axis, dtype=np.float64)
    return _select_cap(p, p.shape[0], float(a[0]), float(a[1]), float(a[2]), math.cos(min(radius_rad, math.pi)))
