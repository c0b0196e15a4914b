"""CMax-SLAM + SMT: the maths (gradients, spline, Poisson, EKF) and the front-end on a tiny generated scan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from baselines.cmax_slam import backend, frontend, kernels, smt, spline
from baselines.cmax_slam.method import (
    CMaxSLAMConfig,
    CMaxSLAMSMTConfig,
    frontend_margin,
    packet_size,
    still_span_s,
    support_mask,
)
from panoscan.errors import PanoScanError
from panoscan.geometry import quat_angle, quat_multiply, quat_normalize, rotvec_to_quat

K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])


def _bearings(rng: np.random.Generator, n: int, w: int = 64, h: int = 48) -> np.ndarray:
    px = np.stack([rng.uniform(6, w - 6, n), rng.uniform(6, h - 6, n)], axis=1)
    b = np.concatenate([(px - K[:2, 2]) / K[0, 0], np.ones((n, 1))], axis=1)
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def test_iwe_variance_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    b = _bearings(rng, 3000)
    dt = np.repeat(np.linspace(-0.02, 0.02, 30), 100)
    taps = kernels.gaussian_kernel(1.0)
    for w in (np.array([0.1, -0.5, 0.05]), np.array([-0.3, 0.2, 0.4])):
        v, g = frontend.iwe_variance(w, b, dt, K, (48, 64), taps)
        eps = 1e-6
        fd = np.array([(frontend.iwe_variance(w + eps * e, b, dt, K, (48, 64), taps)[0]
                        - frontend.iwe_variance(w - eps * e, b, dt, K, (48, 64), taps)[0]) / (2 * eps)
                       for e in np.eye(3)])
        assert v > 0
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_panoramic_variance_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    H, W = 64, 128
    d = rng.normal(size=(2000, 3)) * [1, 0.3, 1] + [0, 0, 2.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    batch_of = np.repeat(np.arange(20), 100)
    crop = backend.crop_for(d, H, W, 12)
    taps = kernels.gaussian_kernel(1.0)
    IG = kernels.blur(rng.random((H, W)), taps, True)
    bg = 0.3 * backend._crop_of(IG, crop)
    s1 = 0.3 * IG.sum() - bg.sum()
    s2 = 0.09 * np.sum(IG * IG) - np.sum(bg * bg)
    phi = rng.normal(scale=2e-3, size=(20, 3))
    v, g = backend.panoramic_variance(phi, d, batch_of, (H, W), crop, taps, 1.0, bg, s1, s2)
    eps = 1e-7
    for bi, ax in [(0, 0), (3, 1), (7, 2), (19, 1)]:
        e = np.zeros_like(phi)
        e[bi, ax] = eps
        fd = (backend.panoramic_variance(phi + e, d, batch_of, (H, W), crop, taps, 1.0, bg, s1, s2)[0]
              - backend.panoramic_variance(phi - e, d, batch_of, (H, W), crop, taps, 1.0, bg, s1, s2)[0]) / (2 * eps)
        assert g[bi, ax] == pytest.approx(fd, rel=1e-3, abs=1e-3 * np.abs(g).max())
    # the crop's variance equals the full panorama's (constants outside it)
    full = kernels.blur(kernels.pano_vote_full(d, H, W), taps, True) + 0.3 * IG
    assert backend.panoramic_variance(np.zeros_like(phi), d, batch_of, (H, W), crop, taps, 1.0, bg, s1, s2)[0] \
        == pytest.approx(float(full.var()), rel=1e-9)


def test_blur_is_self_adjoint():
    rng = np.random.default_rng(2)
    taps = kernels.gaussian_kernel(1.0)
    a, b = rng.random((20, 30)), rng.random((20, 30))
    for wrap in (False, True):
        assert np.sum(kernels.blur(a, taps, wrap) * b) == pytest.approx(np.sum(a * kernels.blur(b, taps, wrap)))


def test_poisson_inverts_a_periodic_gradient_field():
    rng = np.random.default_rng(3)
    H, W = 40, 80
    v = np.arange(H)[:, None] / H
    u = np.arange(W)[None, :] / W
    L = np.sin(2 * np.pi * u) * np.cos(3 * v) + 0.5 * np.cos(4 * np.pi * u + 1) * v ** 2 + 0.1 * rng.random((H, W))
    gu, gv = smt.forward_differences(L)
    out = smt.poisson_periodic(gu, gv)
    np.testing.assert_allclose(out, L - L.mean(), atol=1e-9)
    with pytest.raises(PanoScanError, match="shape"):
        smt.poisson_periodic(gu, gv[:-1])


def _edge_events(rng: np.random.Generator, C: float, speed: float, H: int, W: int):
    """Sensor pixels sweeping a 1-D log-intensity edge L(u) = 0.8 tanh((u - W/2) / 3) at ``speed`` px/s."""
    def L(u):
        return 0.8 * np.tanh((u - W / 2) / 3.0)
    rows = []
    for k in range(400):  # sensor pixels, each starting at another column
        u0 = rng.uniform(W / 2 - 30, W / 2 - 20)
        vrow = rng.uniform(0.2 * H, 0.8 * H)
        ts = np.linspace(0, 40 / speed, 4000)
        uu = u0 + speed * ts
        Lp = L(uu)
        ref = Lp[0]
        for t, ui, li in zip(ts, uu, Lp):
            while abs(li - ref) >= C:
                s = np.sign(li - ref)
                ref += s * C
                rows.append((k, t + 1e-3 * k, s, ui, vrow))
    ev = np.array(rows)
    order = np.argsort(ev[:, 1], kind="stable")
    return ev[order], L


def test_ekf_converges_on_a_synthetic_edge():
    rng = np.random.default_rng(4)
    H, W, C, speed = 16, 64, 0.05, 40.0
    ev, L = _edge_events(rng, C, speed, H, W)
    n = len(ev)
    g, P, hits, used = kernels.ekf_gradient_map(
        ev[:, 0].astype(np.int64), ev[:, 1], ev[:, 2], ev[:, 3].astype(np.float32), ev[:, 4].astype(np.float32),
        np.full(n, speed, np.float32), np.zeros(n, np.float32), 400, H, W, C, 1.0, 0.3, 0.1, 1e-5, 1.0)
    assert used[0] > 0.9 * (n - 400)
    cols = np.arange(W // 2 - 4, W // 2 + 4)
    true = 0.8 / 3.0 / np.cosh((cols + 0.5 - W / 2) / 3.0) ** 2
    rows = slice(4, 12)
    est = g[rows][:, cols, 0].mean(axis=0)
    np.testing.assert_allclose(est, true, rtol=0.25, atol=0.02)
    assert (P[rows][:, cols, 0] < 0.05).all()  # the observed direction converged
    assert (P[rows][:, cols, 2] == 1.0).all()  # the unobserved one kept its prior
    assert np.abs(g[rows][:, cols, 1]).max() == 0.0


def test_linear_spline_interpolates_and_the_correction_is_first_order():
    rng = np.random.default_rng(5)
    for degree in spline.DEGREES:
        n = 8
        ctrl = quat_normalize(rotvec_to_quat(np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)))
        t = np.linspace(0.0, 0.05 * (n - degree) - 1e-6, 57)
        if degree == 1:
            np.testing.assert_allclose(spline.evaluate(ctrl, np.arange(n - 1) * 0.05, 0.0, 0.05, 1), ctrl[:-1],
                                       atol=1e-12)
        delta = rng.normal(scale=1e-4, size=(n, 3))
        moved = quat_normalize(quat_multiply(rotvec_to_quat(delta), ctrl))
        j, w = spline.correction_weights(t, 0.0, 0.05, n, degree)
        phi = np.einsum("nk,nkc->nc", w, delta[j[:, None] + np.arange(degree + 1)])
        pred = quat_multiply(rotvec_to_quat(phi), spline.evaluate(ctrl, t, 0.0, 0.05, degree))
        err = quat_angle(pred, spline.evaluate(moved, t, 0.0, 0.05, degree))
        assert err.max() < 2e-5  # second order in delta (1e-4) times the motion between knots
    with pytest.raises(PanoScanError, match="degree"):
        spline.evaluate(ctrl, t, 0.0, 0.05, 2)


def test_integrate_omega_starts_at_identity_and_integrates():
    t = np.arange(1, 101) * 10_000
    w = np.tile([0.0, 0.5, 0.0], (100, 1))
    tq, q = backend.integrate_omega(t, w, 0)
    assert tq[0] == 0 and np.allclose(q[0], [1, 0, 0, 0])
    assert quat_angle(q[-1], rotvec_to_quat(np.array([0.0, 0.5, 0.0]))) < 1e-9


def _tiny_scan(rng: np.random.Generator, omega: np.ndarray, n_feat: int = 300, rate: float = 200_000.0,
               duration: float = 0.6, round_px: bool = False):
    """Events of a 64 x 48 pinhole rotating at a constant ``omega`` (body frame) past point features.

    Event coordinates are exact (sub-pixel) unless ``round_px``: on pixel centres, with under a pixel of
    motion per packet, bilinear voting favours warps that keep events on the grid (a CMax bias of ~15 %
    on this scan; 0.8 % median on a davis240 quick scene with 1 event per pixel per packet).
    """
    from panoscan.geometry import quat_conjugate, quat_rotate

    d = rng.normal(size=(n_feat, 3)) * [0.6, 0.4, 0.0] + [0.0, 0.0, 1.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = int(rate * duration)
    t = np.sort(rng.uniform(0, duration, n))
    f = rng.integers(0, n_feat, n)
    q = rotvec_to_quat(omega[None, :] * t[:, None])  # camera-to-world R(t) = exp(omega t)
    c = quat_rotate(quat_conjugate(q), d[f])
    x = K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2]
    y = K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]
    ok = (c[:, 2] > 0) & (x > -0.5) & (x < 63.5) & (y > -0.5) & (y < 47.5)
    px = np.stack([x[ok], y[ok]], axis=1)
    if round_px:
        px = np.rint(px)
    b = np.concatenate([(px - K[:2, 2]) / K[0, 0], np.ones((len(px), 1))], axis=1)
    return (t[ok] * 1e6).astype(np.int64), b / np.linalg.norm(b, axis=1, keepdims=True)


def test_front_end_recovers_omega_on_a_tiny_generated_scan():
    rng = np.random.default_rng(6)
    omega = np.array([0.05, 0.45, -0.08])
    t_us, b = _tiny_scan(rng, omega)
    fe = frontend.run_frontend(t_us, b, K, (48, 64), n_events=6000, dt_s=0.01)
    inner = slice(5, -5)  # packets with a full set of events on both sides
    rel = np.linalg.norm(fe.omega[inner] - omega, axis=1) / np.linalg.norm(omega)
    assert not fe.still[inner].any()
    assert np.median(rel) < 0.05 and np.percentile(rel, 90) < 0.1
    # a packet that spans more than 10 dt (camera still, few events) gets omega = 0
    slow = frontend.run_frontend(t_us[::800], b[::800], K, (48, 64), n_events=60, dt_s=0.01)
    assert slow.still.all() and not slow.omega.any()


def test_configs_validate():
    with pytest.raises(PanoScanError, match="spline_degree"):
        CMaxSLAMConfig(spline_degree=2)
    with pytest.raises(PanoScanError, match="stride"):
        CMaxSLAMConfig(stride_s=0.5, window_s=0.2)
    with pytest.raises(PanoScanError, match="display"):
        CMaxSLAMSMTConfig(display="nope")
    with pytest.raises(PanoScanError, match="contrast"):
        CMaxSLAMSMTConfig(contrast=0)
    assert packet_size(240, 180, 0.25) == 10800 and packet_size(10, 10, 0.25) == 200
    assert math.isclose(CMaxSLAMSMTConfig().contrast, 0.2)


def test_still_rule_is_relative_to_the_event_rate():
    # dense scan (quick preset: 1.3 M ev/s, 21.6 k-event packets span 17 ms): 10 x 17 ms
    assert math.isclose(still_span_s(21_600, 13_000_000, 10.0, 0.01, 10.0), 10 * 21_600 / 1.3e6)
    # a packet spanning less than dt at the mean rate keeps the original's 10 dt
    assert math.isclose(still_span_s(5_000, 13_000_000, 10.0, 0.01, 10.0), 0.1)
    # the 64 x 48 test scene (8.3 k ev/s): 1536-event packets span 0.18 s; the original's 0.1 s called all still
    assert still_span_s(1536, 8348, 0.95, 0.01, 10.0) > 1.5
    assert frontend_margin(64, 48, -1) == 6 and frontend_margin(240, 180, -1) == 23 and frontend_margin(240, 180, 0) == 0
    with pytest.raises(PanoScanError, match="frontend_margin"):
        CMaxSLAMConfig(frontend_margin=-2)


def test_support_mask_grows_converged_pixels_inside_the_coverage():
    from panoscan.geometry import Camera

    cam = Camera.pinhole(64, 48, 60.0)
    conv = np.zeros((64, 128), bool)
    conv[32, 64] = True  # straight ahead (phi = 0, theta = 0)
    conv[32, 0] = True  # behind the camera: outside its coverage
    q = np.array([[1.0, 0.0, 0.0, 0.0]])
    m = support_mask(conv, cam, q, 2)
    assert m[32, 64] and m[30, 64] and m[32, 66] and not m[29, 64]
    assert not m[32, 0] and not m[32, 127]  # dilated across the seam, then cut by the coverage


def test_event_budget_refuses_before_work(tmp_path):
    from benchmark.api import Scene
    from benchmark.testing import make_tiny_dataset
    from panoscan import registry

    root = make_tiny_dataset(tmp_path, n_scenes=1, seed=7)
    cls = registry.get("methods", "cmax-slam-smt")
    with Scene(root / "scenes" / "tiny0000.h5", pano_shape=(64, 128)) as sc:
        with pytest.raises(PanoScanError, match="max_events"):
            cls({"max_events": 100}).reconstruct(sc)
        with pytest.raises(PanoScanError, match="time budget"):
            cls({"time_budget_s": 1e-9}).reconstruct(sc)
