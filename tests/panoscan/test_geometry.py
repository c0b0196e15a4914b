from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation, Slerp

from panoscan.errors import PanoScanError
from panoscan.events import make_events
from panoscan.geometry import (
    Camera,
    angular_velocity,
    axis_angle_quat,
    coverage_mask,
    dir_to_equirect,
    equirect_grid_dirs,
    equirect_to_dir,
    event_map,
    events_to_directions,
    hat,
    interpolate_quats,
    matrix_to_quat,
    quat_angle,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_quat,
    slerp,
    so3_exp,
    so3_log,
    vee,
)
from panoscan.geometry import sphere as sphere_mod

H, W = 64, 128

# ------------------------------------------------------------------------------------------ strategies
finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 0.1)
rotvecs = arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0, allow_nan=False))
small_rotvecs = arrays(np.float64, (3,), elements=st.floats(-1e-7, 1e-7, allow_nan=False))


def _scipy_q(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])


# ------------------------------------------------------------------------------------------- rotations
@settings(max_examples=200, deadline=None)
@given(quats)
def test_quat_matrix_round_trip(q: np.ndarray) -> None:
    R = quat_to_matrix(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R, _scipy_q(q).as_matrix(), atol=1e-12)
    q2 = matrix_to_quat(R)
    assert q2[0] >= 0
    qn = quat_normalize(q)
    assert np.allclose(q2, qn, atol=1e-10) or np.allclose(q2, -qn, atol=1e-10)


@settings(max_examples=200, deadline=None)
@given(quats, quats)
def test_multiply_is_matrix_product(a: np.ndarray, b: np.ndarray) -> None:
    assert np.allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)
    ab = quat_multiply(quat_normalize(a), quat_conjugate(quat_normalize(a)))
    assert np.allclose(ab, [1, 0, 0, 0], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.one_of(rotvecs, small_rotvecs))
def test_exp_log_inverse(w: np.ndarray) -> None:
    if np.linalg.norm(w) >= math.pi - 1e-6:
        return
    q = rotvec_to_quat(w)
    assert np.allclose(quat_to_rotvec(q), w, atol=1e-12, rtol=1e-9)
    R = so3_exp(w)
    assert np.allclose(R, quat_to_matrix(q), atol=1e-12)
    assert np.allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    assert np.allclose(so3_log(R), w, atol=1e-9)
    assert np.allclose(vee(hat(w)), w)
    v = np.array([0.3, -0.2, 0.9])
    assert np.allclose(hat(w) @ v, np.cross(w, v))
    assert np.allclose(quat_rotate(q, v), R @ v, atol=1e-12)


def test_log_near_pi_and_identity() -> None:
    w = np.array([0.0, math.pi - 1e-9, 0.0])
    assert np.allclose(so3_log(so3_exp(w)), w, atol=1e-6)
    assert np.allclose(quat_to_rotvec(np.array([1.0, 0, 0, 0])), 0.0)
    assert np.allclose(quat_to_rotvec(np.array([-1.0, 0, 0, 0])), 0.0)
    tiny = np.array([1e-12, -2e-12, 3e-12])
    assert np.allclose(so3_log(so3_exp(tiny)), tiny, rtol=1e-6, atol=0)


@settings(max_examples=150, deadline=None)
@given(quats, quats, st.floats(0.0, 1.0))
def test_slerp_identities(a: np.ndarray, b: np.ndarray, s: float) -> None:
    a, b = quat_normalize(a), quat_normalize(b)
    total = float(quat_angle(a, b))
    assert np.allclose(quat_to_matrix(slerp(a, b, 0.0)), quat_to_matrix(a), atol=1e-10)
    assert np.allclose(quat_to_matrix(slerp(a, b, 1.0)), quat_to_matrix(b), atol=1e-10)
    m = slerp(a, b, s)
    assert np.linalg.norm(m) == pytest.approx(1.0)
    # constant rate along the shortest arc
    assert float(quat_angle(a, m)) == pytest.approx(s * total, abs=1e-7)
    assert float(quat_angle(m, b)) == pytest.approx((1 - s) * total, abs=1e-7)
    assert total <= math.pi + 1e-9


def test_slerp_matches_scipy_and_takes_the_short_way() -> None:
    rng = np.random.default_rng(0)
    q = quat_normalize(rng.normal(size=(20, 4)))
    t_us = np.arange(20) * 1000
    tq = rng.uniform(0, 19000, 100)
    ours = interpolate_quats(t_us, q, tq)
    ref = Slerp(t_us.astype(float), _scipy_q(q))(tq).as_matrix()
    assert np.allclose(quat_to_matrix(ours), ref, atol=1e-10)
    # -q1 is the same rotation: slerp must not go the long way round
    a = np.array([1.0, 0, 0, 0])
    b = axis_angle_quat(np.array([0, 0, 1.0]), 0.2)
    assert float(quat_angle(a, slerp(a, -b, 0.5))) == pytest.approx(0.1)


def test_interpolate_quats_clamps_and_hits_samples() -> None:
    q = np.stack([axis_angle_quat(np.array([0, 1.0, 0]), a) for a in (0.0, 0.1, 0.3)])
    t = np.array([0, 1000, 2000])
    out = interpolate_quats(t, q, np.array([-500, 0, 1000, 1500, 2000, 9999]))
    assert np.allclose(out[[0, 1, 2, 4, 5]], q[[0, 0, 1, 2, 2]], atol=1e-12)
    assert float(quat_angle(out[3])) == pytest.approx(0.2)
    assert interpolate_quats(t, q, np.zeros((2, 3))).shape == (2, 3, 4)
    with pytest.raises(PanoScanError, match="increasing"):
        interpolate_quats(np.array([0, 0, 1]), q, np.array([0]))


def test_angular_velocity_constant_rate() -> None:
    omega_w = np.array([0.2, -0.5, 0.1])
    q0 = axis_angle_quat(np.array([1.0, 1.0, 0.0]), 0.7)
    t = np.arange(0, 200_000, 1000)
    q = quat_multiply(rotvec_to_quat(omega_w * (t[:, None] * 1e-6)), q0)  # R(t) = exp(w t) R0
    assert np.allclose(angular_velocity(t, q, "world"), omega_w, atol=1e-9)
    body = angular_velocity(t, q, "body")
    R = quat_to_matrix(q)
    assert np.allclose(body, np.einsum("nji,j->ni", R, omega_w), atol=1e-9)
    with pytest.raises(PanoScanError, match="frame"):
        angular_velocity(t, q, "camera")


def test_rotations_do_not_mutate_inputs() -> None:
    q = np.array([[2.0, 0, 0, 0], [0, 1.0, 0, 0]])
    keep = q.copy()
    quat_to_matrix(q), quat_normalize(q), quat_to_rotvec(q), slerp(q[0], q[1], 0.3)
    assert np.array_equal(q, keep)


# --------------------------------------------------------------------------------------------- sphere
def test_pinned_directions() -> None:
    d = np.array([[0, 0, 1.0], [1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, -1.0], [-0.0, 0, -1.0]])
    u, v = dir_to_equirect(d, H, W)
    assert (u[0], v[0]) == (W / 2, H / 2)  # forward: centre
    assert (u[1], v[1]) == (3 * W / 4, H / 2)  # right
    assert (u[2], v[2]) == (W / 4, H / 2)  # left
    assert v[3] == H  # +y is down: bottom
    assert v[4] == 0  # up: top
    assert u[5] == W and u[6] == W  # backward: the seam, phi = +pi (never -pi)
    # latitude grows downward, longitude to the right
    u2, v2 = dir_to_equirect(np.array([0.0, 0.3, 1.0]), H, W)
    assert v2 > H / 2 and u2 == W / 2
    # the centre column's pixel centre is just right of phi = 0
    grid = equirect_grid_dirs(H, W)
    assert grid[H // 2, W // 2, 0] > 0 and grid[H // 2, W // 2 - 1, 0] < 0
    assert grid[0, 0, 1] < -0.99 and grid[-1, 0, 1] > 0.99


def test_pixel_direction_pixel_round_trip() -> None:
    rng = np.random.default_rng(3)
    u = np.concatenate([rng.uniform(1e-6, W, 5000), np.arange(W) + 0.5, [W, 1e-9, W - 1e-9]])
    v = np.concatenate([rng.uniform(1e-3, H - 1e-3, 5000), np.full(W, 0.5), [H / 2] * 3])
    d = equirect_to_dir(u, v, H, W)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    u2, v2 = dir_to_equirect(d, H, W)
    assert np.abs(u2 - u).max() < 1e-6 and np.abs(v2 - v).max() < 1e-6
    grid = equirect_grid_dirs(H, W)
    gu, gv = dir_to_equirect(grid, H, W)
    assert np.abs(gu - (np.arange(W) + 0.5)[None]).max() < 1e-9
    assert np.abs(gv - (np.arange(H) + 0.5)[:, None]).max() < 1e-9
    assert not grid.flags.writeable


def _brute_coverage(cam: Camera, Rs: np.ndarray, h: int, w: int) -> np.ndarray:
    dirs = equirect_grid_dirs(h, w).reshape(-1, 3)
    seen = np.zeros(len(dirs), bool)
    for R in Rs:
        seen |= cam.project(dirs @ R)[1]
    return seen.reshape(h, w)


def test_coverage_single_pose_is_exact() -> None:
    for cam, R in ((Camera.pinhole(64, 48, 90.0), np.eye(3)),
                   (Camera.preset("davis240"), so3_exp(np.array([0.3, 2.9, 0.1]))),  # across the seam
                   (Camera.preset("dvs128"), so3_exp(np.array([-1.45, 0.0, 0.0])))):  # looking at the top pole
        m = coverage_mask(cam, R[None], H, W)
        assert m.dtype == np.uint8
        assert np.array_equal(m.astype(bool), _brute_coverage(cam, R[None], H, W))
        assert m.sum() > 50


def test_coverage_of_a_trajectory_matches_brute_force() -> None:
    cam = Camera.preset("dvxplorer")
    t = np.linspace(0, 1, 2000)
    w = np.stack([0.2 * np.sin(3 * t), 2.5 * t, 0.1 * t], -1)
    Rs = so3_exp(w)
    m = coverage_mask(cam, Rs, H, W).astype(bool)
    ref = _brute_coverage(cam, Rs, H, W)
    assert (m != ref).sum() <= 0.005 * ref.sum()
    assert (m & ~ref).sum() == 0  # never claims an unseen pixel when the samples are dense
    with pytest.raises(PanoScanError):
        coverage_mask(cam, np.zeros((3, 2)), H, W)


def test_view_extent_bounds_the_covered_rows_tightly() -> None:
    from panoscan.geometry import view_extent

    cam = Camera.preset("dvxplorer")
    t = np.linspace(0, 1, 2000)
    for w in (np.stack([0.2 * np.sin(3 * t), 2.5 * t, 0.1 * t], -1), np.stack([-0.4 + 0 * t, 6.0 * t, 0 * t], -1)):
        Rs = so3_exp(w)
        v0, v1 = view_extent(cam, Rs)
        rows = np.flatnonzero(_brute_coverage(cam, Rs[::10], 256, 512).any(axis=1))
        assert v0 <= (rows[0] + 0.5) / 256 and (rows[-1] + 0.5) / 256 <= v1  # every covered row centre inside
        assert rows[0] / 256 - v0 < 0.006 and v1 - (rows[-1] + 1) / 256 < 0.006  # and not much more
    up = so3_exp(np.array([math.pi / 2, 0.0, 0.0]))[None]  # the optical axis +z turned to -y: the top pole
    down = so3_exp(np.array([-math.pi / 2, 0.0, 0.0]))[None]
    assert view_extent(cam, up)[0] == 0.0 and view_extent(cam, up)[1] < 0.3
    assert view_extent(cam, down)[1] == 1.0 and view_extent(cam, down)[0] > 0.7


def test_coverage_full_scan_covers_all_longitudes() -> None:
    cam = Camera.preset("dvxplorer")
    t = np.arange(36_001) * 1e-3
    q = quat_multiply(axis_angle_quat(np.array([0, 1.0, 0]), np.radians(10.0) * t),
                      axis_angle_quat(np.array([1.0, 0, 0]), np.radians(5.0)))
    m = coverage_mask(cam, quat_to_matrix(q), 512, 1024)
    assert m[:, :].any(axis=0).all()  # all longitudes (its speed is measured in tests/perf)


def _reference_dirs(ev: np.ndarray, cam: Camera, t_us: np.ndarray, q: np.ndarray, batch: int) -> np.ndarray:
    n = len(ev)
    k = np.arange(n)
    first = (k // batch) * batch
    last = np.minimum(first + batch, n) - 1
    mid = 0.5 * (ev["t"][first] + ev["t"][last])
    Rm = Slerp(t_us.astype(float), _scipy_q(q))(np.clip(mid, t_us[0], t_us[-1])).as_matrix()
    xn = (ev["x"] - cam.cx) / cam.fx, (ev["y"] - cam.cy) / cam.fy
    b = np.stack([*xn, np.ones(n)], -1)
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    return np.einsum("nij,nj->ni", Rm, b)


def _reference_map(d: np.ndarray, wgt: np.ndarray, h: int, w: int) -> np.ndarray:
    phi = np.arctan2(d[:, 0], d[:, 2])
    theta = np.arcsin(d[:, 1] / np.linalg.norm(d, axis=-1))
    x = (phi / (2 * np.pi) + 0.5) * w - 0.5
    y = (theta / np.pi + 0.5) * h - 0.5
    out = np.zeros((h, w))
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for di, dj, ww in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        i = y0 + di
        ok = (i >= 0) & (i < h)
        np.add.at(out, (i[ok], (x0[ok] + dj) % w), (ww * wgt)[ok])
    return out


@pytest.fixture
def scan_events() -> tuple[np.ndarray, Camera, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    cam = Camera.pinhole(64, 48, 70.0)
    t_us = np.arange(0, 1_000_001, 1000)
    ang = np.radians(120.0) * t_us * 1e-6
    q = quat_multiply(axis_angle_quat(np.array([0, 1.0, 0]), ang), axis_angle_quat(np.array([1.0, 0, 0]), 0.6))
    n = 20_037
    ev = make_events(rng.integers(0, 64, n), rng.integers(0, 48, n), np.sort(rng.integers(0, 1_000_000, n)),
                     rng.choice([-1, 1], n))
    return ev, cam, t_us, q


def test_events_to_directions_matches_reference(scan_events, monkeypatch) -> None:
    ev, cam, t_us, q = scan_events
    ref = _reference_dirs(ev, cam, t_us, q, 100)
    d = events_to_directions(ev, cam, t_us, q, batch=100)
    assert np.abs(d - ref).max() < 1e-9
    monkeypatch.setattr(sphere_mod, "_CHUNK", 3_000)  # several chunks: batches must not restart per chunk
    d37 = events_to_directions(ev, cam, t_us, q, batch=37)
    assert np.abs(d37 - _reference_dirs(ev, cam, t_us, q, 37)).max() < 1e-9
    # the batch matters: one rotation per event differs
    assert np.abs(events_to_directions(ev, cam, t_us, q, batch=1) - ref).max() > 1e-4


@pytest.mark.parametrize("signed", [False, True])
def test_event_map_matches_reference(scan_events, monkeypatch, signed: bool) -> None:
    ev, cam, t_us, q = scan_events
    monkeypatch.setattr(sphere_mod, "_CHUNK", 5_000)
    wgt = ev["p"].astype(float) if signed else np.ones(len(ev))
    ref = _reference_map(_reference_dirs(ev, cam, t_us, q, 100), wgt, H, W)
    E = event_map(ev, cam, t_us, q, H, W, signed=signed)
    assert E.shape == (H, W) and E.dtype == np.float64
    assert np.abs(E - ref).max() < 1e-9
    assert np.abs(E).sum() > 1000


def test_event_map_votes_at_pixel_centres_and_wraps() -> None:
    cam = Camera.pinhole(65, 49, 60.0)  # pixel (32, 24) looks exactly along +z
    ev = make_events([32, 32], [24, 24], [0, 10], [1, -1])
    t_us = np.array([0, 100])
    # rotate +z onto the centre of pano pixel (row 20, col 3)
    target = equirect_to_dir(3.5, 20.5, H, W)
    yaw = math.atan2(target[0], target[2])
    pitch = -math.asin(target[1])
    qq = quat_multiply(axis_angle_quat(np.array([0, 1.0, 0]), yaw), axis_angle_quat(np.array([1.0, 0, 0]), pitch))
    q = np.stack([qq, qq])
    E = event_map(ev, cam, t_us, q, H, W)
    assert E[20, 3] == pytest.approx(2.0) and E.sum() == pytest.approx(2.0)
    assert np.abs(event_map(ev, cam, t_us, q, H, W, signed=True)).max() < 1e-12
    En = event_map(ev, cam, t_us, q, H, W, bilinear=False)
    assert En[20, 3] == 2.0 and En.sum() == 2.0
    # identity: +z is the corner between four pixels at the centre
    q0 = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    E0 = event_map(ev[:1], cam, t_us, q0, H, W)
    assert np.allclose(E0[H // 2 - 1:H // 2 + 1, W // 2 - 1:W // 2 + 1], 0.25)
    # backward: splits across the seam (columns W-1 and 0)
    qb = np.stack([axis_angle_quat(np.array([0, 1.0, 0]), math.pi)] * 2)
    Eb = event_map(ev[:1], cam, t_us, qb, H, W)
    assert Eb[H // 2, 0] == pytest.approx(0.25) and Eb[H // 2, W - 1] == pytest.approx(0.25)


def test_event_map_validates_input(scan_events) -> None:
    ev, cam, t_us, q = scan_events
    with pytest.raises(PanoScanError, match="outside"):
        event_map(ev, Camera.pinhole(16, 16, 60.0), t_us, q, H, W)
    with pytest.raises(PanoScanError, match="batch"):
        event_map(ev, cam, t_us, q, H, W, batch=0)
    assert event_map(ev[:0], cam, t_us, q, H, W).sum() == 0


def test_sphere_fraction_is_the_solid_angle_share() -> None:
    from panoscan.geometry import sphere_fraction

    H, W = 64, 128
    lat = ((np.arange(H) + 0.5) / H - 0.5) * 180.0  # row centres, degrees
    assert sphere_fraction(np.ones((H, W), bool)) == pytest.approx(1.0, abs=1e-15)
    assert sphere_fraction(np.zeros((H, W), bool)) == 0.0
    assert sphere_fraction(np.repeat((lat < 0)[:, None], W, 1)) == pytest.approx(0.5, abs=1e-15)  # a hemisphere
    # the band within 30 degrees of the equator covers sin 30 = 1/2 of the sphere (at H = 12 a row spans
    # 15 degrees, so rows 4..7 are that band exactly)
    m = np.zeros((12, 24), bool)
    m[4:8] = True
    assert sphere_fraction(m) == pytest.approx(0.5, abs=1e-12)
    # an independent estimate: uniform directions on the sphere falling into a random mask
    rng = np.random.default_rng(3)
    mask = rng.random((H, W)) < (np.abs(lat) / 90.0)[:, None]  # denser towards the poles: 1 - 2 / pi of the sphere
    d = rng.normal(size=(400_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    u, v = dir_to_equirect(d, H, W)
    hits = mask[np.clip(v.astype(int), 0, H - 1), np.clip(u.astype(int), 0, W - 1)]
    assert sphere_fraction(mask) == pytest.approx(hits.mean(), abs=3e-3)
    assert sphere_fraction(mask) == pytest.approx(1.0 - 2.0 / math.pi, abs=0.01)
    assert abs(sphere_fraction(mask) - mask.mean()) > 0.1  # the pixel share (~1/2) is not it
    with pytest.raises(PanoScanError, match="H x W"):
        sphere_fraction(np.ones(5, bool))
