"""rotation_rmse: known offsets and noise, the alignment convention, and an independent reference (scipy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmark.metrics.trajectory import rotation_errors, rotation_rmse
from panoscan.errors import PanoScanError, UnknownNameError


def _scan(n: int = 2001, duration_us: int = 2_000_000) -> tuple[np.ndarray, Rotation]:
    """A yaw sweep with pitch and roll wobble (rotations that do not commute)."""
    t = np.linspace(0, duration_us, n).astype(np.int64)
    s = t * 1e-6
    R = Rotation.from_euler("YXZ", np.stack([90 * s, 15 * np.sin(2 * np.pi * 0.5 * s),
                                             5 * np.sin(2 * np.pi * 1.3 * s)], axis=1), degrees=True)
    return t, R


def _q(R: Rotation) -> np.ndarray:
    return R.as_quat(scalar_first=True)


def test_identical_is_zero():
    t, R = _scan()
    assert rotation_rmse(t, _q(R), t, _q(R)) == pytest.approx(0.0, abs=1e-6)
    assert rotation_rmse(t, -_q(R), t, _q(R)) == pytest.approx(0.0, abs=1e-6)  # q and -q agree


@pytest.mark.parametrize("angle", [0.5, 7.0, 60.0, 170.0])
def test_constant_world_offset(angle):
    t, R = _scan()
    R0 = Rotation.from_rotvec(np.radians(angle) * np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52]))
    est = R0 * R  # R_est = R0 R_ref
    assert rotation_rmse(t, _q(est), t, _q(R)) == pytest.approx(angle, abs=1e-6)
    assert rotation_rmse(t, _q(est), t, _q(R), align="global") == pytest.approx(0.0, abs=1e-6)
    out = rotation_errors(t, _q(est), t, _q(R))
    assert out["offset_deg"] == pytest.approx(angle, abs=1e-6)
    assert np.allclose(out["R0"], R0.as_matrix(), atol=1e-8)


def test_camera_frame_offset_is_not_removed():
    """The alignment is a world-frame (left) rotation: a camera-frame (right) offset stays an error."""
    t, R = _scan()
    est = R * Rotation.from_euler("x", 5, degrees=True)
    assert rotation_rmse(t, _q(est), t, _q(R)) == pytest.approx(5.0, abs=1e-6)
    assert rotation_rmse(t, _q(est), t, _q(R), align="global") > 0.5


def test_noise_of_known_size():
    rng = np.random.default_rng(1)
    t, R = _scan()
    sigma = 0.8
    axes = rng.normal(size=(len(t), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    noise = Rotation.from_rotvec(np.radians(sigma) * axes)
    est = noise * R
    assert rotation_rmse(t, _q(est), t, _q(R)) == pytest.approx(sigma, abs=1e-6)
    g = rotation_rmse(t, _q(est), t, _q(R), align="global")
    assert g <= sigma + 1e-9 and g > 0.98 * sigma
    # with an offset on top, the global alignment gets back to about the noise level
    R0 = Rotation.from_euler("y", 30, degrees=True)
    est2 = R0 * est
    assert rotation_rmse(t, _q(est2), t, _q(R), align="global") == pytest.approx(g, abs=1e-3)
    assert rotation_rmse(t, _q(est2), t, _q(R)) > 29


def test_against_scipy_geodesic_angles():
    rng = np.random.default_rng(2)
    t, R = _scan(301)
    est = Rotation.from_rotvec(rng.normal(0, 0.2, (len(t), 3))) * R
    ang = (R.inv() * est).magnitude()
    assert rotation_rmse(t, _q(est), t, _q(R)) == pytest.approx(math.degrees(np.sqrt(np.mean(ang ** 2))), abs=1e-9)
    # global: compare with a brute-force minimisation over R0
    from scipy.optimize import minimize

    def cost(w):
        r = ((Rotation.from_rotvec(w) * R).inv() * est).magnitude()
        return np.mean(r ** 2)

    best = minimize(cost, np.zeros(3), method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14})
    assert rotation_rmse(t, _q(est), t, _q(R), align="global") == pytest.approx(
        math.degrees(math.sqrt(best.fun)), abs=1e-4)
    assert rotation_rmse(t, _q(est), t, _q(R), align="global") <= math.degrees(math.sqrt(best.fun)) + 1e-9


def test_estimate_times_are_interpolated_in_the_reference():
    """A constant-rate yaw: the reference slerped at other times is exact; outside times are dropped."""
    t_ref = np.arange(0, 1_000_001, 1000, dtype=np.int64)
    R_ref = Rotation.from_euler("y", 90 * t_ref[:, None] * 1e-6, degrees=True)
    t_est = np.arange(-200_000, 1_300_000, 3_333, dtype=np.int64) + 17
    R_est = Rotation.from_euler("y", 90 * t_est[:, None] * 1e-6, degrees=True)
    out = rotation_errors(t_est, _q(R_est), t_ref, _q(R_ref))
    assert out["rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    inside = (t_est >= 0) & (t_est <= 1_000_000)
    assert out["n"] == int(inside.sum())
    # an error that only exists outside the reference's range does not count
    bad = R_est.as_quat(scalar_first=True).copy()
    bad[~inside] = [0.0, 1.0, 0.0, 0.0]
    assert rotation_rmse(t_est, bad, t_ref, _q(R_ref)) == pytest.approx(0.0, abs=1e-6)


def test_errors():
    t, R = _scan(11)
    with pytest.raises(UnknownNameError):
        rotation_rmse(t, _q(R), t, _q(R), align="first")
    with pytest.raises(PanoScanError, match="overlap"):
        rotation_rmse(t + 10_000_000, _q(R), t, _q(R))
    with pytest.raises(PanoScanError, match="increasing"):
        rotation_rmse(t[::-1], _q(R), t, _q(R))
    with pytest.raises(PanoScanError, match="shape"):
        rotation_rmse(t, _q(R)[:, :3], t, _q(R))
    q = _q(R)
    q[3] = np.nan
    with pytest.raises(PanoScanError, match="non-finite"):
        rotation_rmse(t, q, t, _q(R))


def test_registered_metric():
    from panoscan import registry

    m = registry.get("metrics", "rotation_rmse")
    assert (m.kind, m.higher_is_better, m.range, m.unit) == ("trajectory", False, (0.0, 180.0), "deg")
    g = registry.get("metrics", "rotation_rmse_global")
    t, R = _scan(101)
    est = Rotation.from_euler("z", 3, degrees=True) * R
    assert m(t, _q(est), t, _q(R)) == pytest.approx(3.0, abs=1e-6)
    assert g(t, _q(est), t, _q(R)) == pytest.approx(0.0, abs=1e-6)
