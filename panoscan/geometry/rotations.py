"""Rotations: unit quaternions (w, x, y, z, Hamilton) and 3 x 3 matrices, vectorised over leading dims.

Conventions (docs/FORMAT.md): float64, a quaternion q and its matrix R map camera to world
(``d_world = R d_cam``); composition is ``quat_multiply(a, b) <-> R_a @ R_b``. Inputs are never mutated.
Exponential / logarithm maps use rotation vectors (axis * angle, radians); the small-angle branches use
Taylor series so every function stays accurate to ~1e-15 near the identity.
"""

from __future__ import annotations

import numpy as np

from panoscan.errors import PanoScanError

__all__ = [
    "quat_to_matrix", "matrix_to_quat", "quat_multiply", "quat_conjugate", "quat_normalize", "quat_identity",
    "quat_angle", "rotvec_to_quat", "quat_to_rotvec", "so3_exp", "so3_log", "hat", "vee", "slerp",
    "interpolate_quats", "angular_velocity", "quat_rotate", "axis_angle_quat",
]

_SMALL = 1e-6


def _as_quat(q: np.ndarray, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise PanoScanError(f"{name} must have a last dimension of 4 (w, x, y, z), got shape {q.shape}")
    return q


def _as_vec3(w: np.ndarray, name: str = "w") -> np.ndarray:
    w = np.asarray(w, dtype=np.float64)
    if w.shape[-1:] != (3,):
        raise PanoScanError(f"{name} must have a last dimension of 3, got shape {w.shape}")
    return w


def _as_mat3(R: np.ndarray, name: str = "R") -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise PanoScanError(f"{name} must have trailing dimensions 3 x 3, got shape {R.shape}")
    return R


def quat_identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions of the given leading shape."""
    q = np.zeros((*shape, 4))
    q[..., 0] = 1.0
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (a new array).

    Raises:
        PanoScanError: a quaternion has zero or non-finite norm.
    """
    q = _as_quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n == 0):
        raise PanoScanError("cannot normalise a quaternion with zero or non-finite norm")
    return q / n


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = _as_quat(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (broadcasting): the rotation ``R_a @ R_b``."""
    a = _as_quat(a, "a")
    b = _as_quat(b, "b")
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of quaternions (normalised first)."""
    q = quat_normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (yy + zz)
    R[..., 0, 1] = 2 * (xy - wz)
    R[..., 0, 2] = 2 * (xz + wy)
    R[..., 1, 0] = 2 * (xy + wz)
    R[..., 1, 1] = 1 - 2 * (xx + zz)
    R[..., 1, 2] = 2 * (yz - wx)
    R[..., 2, 0] = 2 * (xz - wy)
    R[..., 2, 1] = 2 * (yz + wx)
    R[..., 2, 2] = 1 - 2 * (xx + yy)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices (Shepperd's method, branch per element)."""
    R = _as_mat3(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((*R.shape[:-2], 4))
    # Each branch computes all four components from the largest diagonal term (stable).
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = np.sqrt(np.maximum(1.0 + tr, 0.0)) * 2
        b0 = np.stack([0.25 * s0, (R[..., 2, 1] - R[..., 1, 2]) / s0, (R[..., 0, 2] - R[..., 2, 0]) / s0,
                       (R[..., 1, 0] - R[..., 0, 1]) / s0], axis=-1)
        s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0)) * 2
        b1 = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s1, 0.25 * s1, (R[..., 0, 1] + R[..., 1, 0]) / s1,
                       (R[..., 0, 2] + R[..., 2, 0]) / s1], axis=-1)
        s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 0.0)) * 2
        b2 = np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s2, (R[..., 0, 1] + R[..., 1, 0]) / s2, 0.25 * s2,
                       (R[..., 1, 2] + R[..., 2, 1]) / s2], axis=-1)
        s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 0.0)) * 2
        b3 = np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s3, (R[..., 0, 2] + R[..., 2, 0]) / s3,
                       (R[..., 1, 2] + R[..., 2, 1]) / s3, 0.25 * s3], axis=-1)
    kk = k[..., None]
    q = np.where(kk == 0, b0, np.where(kk == 1, b1, np.where(kk == 2, b2, b3)))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices ``[w]_x`` with ``hat(w) @ v == cross(w, v)``."""
    w = _as_vec3(w)
    M = np.zeros((*w.shape[:-1], 3, 3))
    M[..., 0, 1] = -w[..., 2]
    M[..., 0, 2] = w[..., 1]
    M[..., 1, 0] = w[..., 2]
    M[..., 1, 2] = -w[..., 0]
    M[..., 2, 0] = -w[..., 1]
    M[..., 2, 1] = w[..., 0]
    return M


def vee(M: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (uses the antisymmetric part of ``M``)."""
    M = _as_mat3(M, "M")
    return 0.5 * np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                           M[..., 1, 0] - M[..., 0, 1]], axis=-1)


def rotvec_to_quat(w: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vectors (axis * angle, rad) to unit quaternions."""
    w = _as_vec3(w)
    a = np.linalg.norm(w, axis=-1, keepdims=True)
    half = 0.5 * a
    small = a < _SMALL
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(small, 0.5 - a * a / 48.0, np.sin(half) / np.where(small, 1.0, a))
    return np.concatenate([np.cos(half), k * w], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Logarithm map: unit quaternions to rotation vectors with angle in [0, pi] (q and -q agree)."""
    q = quat_normalize(q)
    q = np.where(q[..., :1] < 0, -q, q)
    w = q[..., :1]
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < _SMALL
    with np.errstate(invalid="ignore", divide="ignore"):
        # angle / s ~ 2 / w * (1 - s^2 / (3 w^2)) for small s (w ~ 1).
        k = np.where(small, 2.0 / w * (1.0 - s * s / (3.0 * w * w)), angle / np.where(small, 1.0, s))
    return k * v


def axis_angle_quat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions of rotations by ``angle`` (rad, broadcast) about unit ``axis`` ``[..., 3]``."""
    axis = _as_vec3(axis, "axis")
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half) * np.ones_like(axis[..., :1]), np.sin(half) * axis], axis=-1)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vectors to matrices."""
    w = _as_vec3(w)
    a = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = a < _SMALL
    safe = np.where(small, 1.0, a)
    A = np.where(small, 1.0 - a * a / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - a * a / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    return np.eye(3) + A * K + B * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Logarithm of rotation matrices as rotation vectors (robust up to angle pi, via the quaternion)."""
    return quat_to_rotvec(matrix_to_quat(R))


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v [..., 3]`` by quaternions (broadcast): ``R(q) @ v``."""
    q = quat_normalize(q)
    v = _as_vec3(v, "v")
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + q[..., :1] * t + np.cross(u, t)


def quat_angle(a: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) of ``a`` or, given ``b``, of the relative rotation ``a^-1 b``."""
    rel = quat_normalize(a if b is None else quat_multiply(quat_conjugate(a), b))
    # 2 atan2(|v|, |w|) stays accurate for tiny angles, where 2 acos(|w|) does not.
    return 2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0]))


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation along the shortest path (s = 0 gives q0, s = 1 gives q1 or -q1)."""
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    s = np.asarray(s, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    # Angle from atan2 of the difference and sum norms: accurate for tiny and large angles alike.
    omega = 2.0 * np.arctan2(np.linalg.norm(q1 - q0, axis=-1, keepdims=True),
                             np.linalg.norm(q1 + q0, axis=-1, keepdims=True))
    so = np.sin(omega)
    small = omega < 1e-8
    with np.errstate(invalid="ignore", divide="ignore"):
        w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * omega) / np.where(small, 1.0, so))
        w1 = np.where(small, s, np.sin(s * omega) / np.where(small, 1.0, so))
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _check_traj(t_us: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_us)
    q = _as_quat(q)
    if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0]:
        raise PanoScanError(f"trajectory needs t [N] and q [N, 4], got shapes {t.shape} and {q.shape}")
    if t.shape[0] == 0:
        raise PanoScanError("trajectory is empty")
    if t.shape[0] > 1 and np.any(np.diff(t) <= 0):
        raise PanoScanError("trajectory times must be strictly increasing")
    return t, q


def interpolate_quats(t_us: np.ndarray, q: np.ndarray, t_query_us: np.ndarray) -> np.ndarray:
    """Slerp a sampled trajectory at query times (int or float microseconds), clamped at both ends.

    Args:
        t_us: [N] strictly increasing sample times.
        q: [N, 4] unit quaternions at those times.
        t_query_us: [...] query times.

    Returns:
        [..., 4] unit quaternions.
    """
    t, q = _check_traj(t_us, q)
    tq = np.asarray(t_query_us)
    shape = tq.shape
    tq = tq.reshape(-1).astype(np.float64)
    tf = t.astype(np.float64)
    if t.shape[0] == 1:
        return np.broadcast_to(quat_normalize(q[0]), (*shape, 4)).copy()
    i = np.clip(np.searchsorted(tf, tq, side="right") - 1, 0, len(tf) - 2)
    s = np.clip((tq - tf[i]) / (tf[i + 1] - tf[i]), 0.0, 1.0)
    return slerp(q[i], q[i + 1], s).reshape(*shape, 4)


def angular_velocity(t_us: np.ndarray, q: np.ndarray, frame: str = "world") -> np.ndarray:
    """Angular velocity (rad/s) of a sampled trajectory by central finite differences on SO(3).

    World frame: ``R(t+h) R(t-h)^T = exp(2h omega_w)``; body frame: ``R(t-h)^T R(t+h) = exp(2h omega_b)``.
    The first and last samples use one-sided differences.

    Args:
        t_us: [N] strictly increasing times (N >= 2).
        q: [N, 4] camera-to-world quaternions.
        frame: ``"world"`` or ``"body"``.

    Returns:
        [N, 3] angular velocities.
    """
    t, q = _check_traj(t_us, q)
    if frame not in ("world", "body"):
        raise PanoScanError(f"unknown frame {frame!r} (known: body, world)")
    if t.shape[0] < 2:
        raise PanoScanError("angular velocity needs at least 2 trajectory samples")
    q = quat_normalize(q)
    ts = t.astype(np.float64) * 1e-6
    lo = np.concatenate([[0], np.arange(len(ts) - 2), [len(ts) - 2]])
    hi = np.concatenate([[1], np.arange(2, len(ts)), [len(ts) - 1]])
    if frame == "world":
        rel = quat_multiply(q[hi], quat_conjugate(q[lo]))
    else:
        rel = quat_multiply(quat_conjugate(q[lo]), q[hi])
    return quat_to_rotvec(rel) / (ts[hi] - ts[lo])[:, None]
