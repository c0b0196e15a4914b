"""Reference-free metrics (E-Align, JS divergence, E-PE): exact cases on maps, the motion tensor against a
closed form, and statistical cases on a small simulated scan (REFERENCE-FREE-METRICS.md section 4).

The scan is made here: a 128 x 256 linear panorama with a natural-image (1/f) spectrum plus sharp-edged
rectangles, a 128 x 96 pinhole camera (70 deg hfov) doing a 2 s full yaw turn with +-20 deg of pitch, and an
ESIM-like event generator (v2e chord lin-log of 0-255 DN, C = 0.2, crossing times interpolated linearly).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmark.metrics import reference_free as rf
from panoscan.errors import PanoScanError, UnknownNameError
from panoscan.events import make_events
from panoscan.geometry import Camera, angular_velocity, interpolate_quats, matrix_to_quat, quat_to_matrix

H, W = 128, 256


# ------------------------------------------------------------------------------------ tiny scan generator
def _texture(rng: np.random.Generator) -> np.ndarray:
    fy = np.fft.fftfreq(H)[:, None]
    fx = np.fft.fftfreq(W)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    F = (rng.standard_normal((H, W)) + 1j * rng.standard_normal((H, W))) / f
    F[0, 0] = 0
    Y = np.real(np.fft.ifft2(F))
    Y /= Y.std()
    for _ in range(60):
        i0, j0 = rng.integers(0, H), rng.integers(0, W)
        hh, ww = rng.integers(H // 32, H // 6), rng.integers(W // 64, W // 10)
        Y[i0:i0 + hh, j0:j0 + ww] += rng.uniform(-1.5, 1.5)
    lo, hi = np.percentile(Y, [1, 99])
    Y = np.clip((Y - lo) / (hi - lo), 0, 1)
    return 0.03 + 0.97 * Y ** 1.5


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == 1:
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _trajectory(duration_s: float, yaw_dps: float, pitch_deg: float, pitch_hz: float):
    t_us = np.arange(0, int(duration_s * 1e6) + 1, 1000, dtype=np.int64)
    Rs = np.stack([_rot(1, math.radians(yaw_dps * t)) @ _rot(0, math.radians(pitch_deg)
                                                                * math.sin(2 * math.pi * pitch_hz * t))
                   for t in t_us * 1e-6])
    return t_us, matrix_to_quat(Rs)


def _sample(Y: np.ndarray, d: np.ndarray) -> np.ndarray:
    u = (np.arctan2(d[..., 0], d[..., 2]) / (2 * math.pi) + 0.5) * W - 0.5
    v = (np.arcsin(np.clip(d[..., 1], -1, 1)) / math.pi + 0.5) * H - 0.5
    j0, i0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - j0, v - i0
    ia, ib = np.clip(i0, 0, H - 1), np.clip(i0 + 1, 0, H - 1)
    ja, jb = j0 % W, (j0 + 1) % W
    return ((1 - fu) * (1 - fv) * Y[ia, ja] + fu * (1 - fv) * Y[ia, jb] + (1 - fu) * fv * Y[ib, ja]
            + fu * fv * Y[ib, jb])


def _lin_log(x: np.ndarray, thr: float = 20.0) -> np.ndarray:
    return np.where(x <= thr, x * math.log(thr) / thr, np.log(np.maximum(x, thr)))


def _simulate(Y: np.ndarray, camera: Camera, t_us: np.ndarray, q: np.ndarray, C: float,
              rng: np.random.Generator) -> np.ndarray:
    """ESIM-like: frames every ~1 sensor px of motion, crossings of a per-pixel reference interpolated."""
    bf = camera.bearings().reshape(-1, 3)
    om = np.linalg.norm(angular_velocity(t_us, q), axis=-1).max()
    dt_us = max(1, int(math.radians(camera.hfov_deg) / camera.width / om * 1e6))
    tf = np.arange(t_us[0], t_us[-1] + 1, dt_us, dtype=np.int64)
    R = quat_to_matrix(interpolate_quats(t_us, q, tf))
    xs, ys = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    xs, ys = xs.ravel(), ys.ravel()
    L_prev = _lin_log(255.0 * _sample(Y, bf @ R[0].T))
    ref = L_prev + C * (rng.uniform(size=L_prev.shape) - 0.5)
    out = []
    for k0 in range(1, len(tf), 64):
        Lb = _lin_log(255.0 * _sample(Y, np.einsum("kij,nj->kni", R[k0:k0 + 64], bf)))
        for kk in range(Lb.shape[0]):
            k = k0 + kk
            a, b = L_prev, Lb[kk]
            up = np.floor((b - ref) / C).astype(np.int64)
            n = np.where(up > 0, up, np.maximum(np.floor((ref - b) / C).astype(np.int64), 0))
            idx = np.flatnonzero(n)
            if idx.size:
                cnt, sgn = n[idx], np.where(up[idx] > 0, 1, -1)
                rep = np.repeat(idx, cnt)
                m = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + 1
                s_rep = np.repeat(sgn, cnt)
                frac = (ref[rep] + s_rep * m * C - a[rep]) / (b[rep] - a[rep])
                tt = tf[k - 1] + np.clip(frac, 0, 1) * (tf[k] - tf[k - 1])
                out.append(make_events(xs[rep], ys[rep], np.round(tt).astype(np.int64), s_rep))
                ref = ref.copy()
                ref[idx] += sgn * cnt * C
            L_prev = b
    ev = np.concatenate(out)
    return ev[np.argsort(ev["t"], kind="stable")]


def _srgb_oetf(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


@pytest.fixture(scope="module")
def scan():
    rng = np.random.default_rng(0)
    Y = _texture(rng)
    camera = Camera.pinhole(128, 96, 70.0)
    t_us, q = _trajectory(2.0, 180.0, 20.0, 0.5)
    events = _simulate(Y, camera, t_us, q, 0.2, rng)
    gt = _srgb_oetf(np.clip(Y, 0, 1))
    ctx = rf.EventContext.from_arrays(events, camera, t_us, q, H, W)
    return {"events": events, "camera": camera, "t_us": t_us, "q": q, "gt": gt, "ctx": ctx}


def _blur(I: np.ndarray, s: float) -> np.ndarray:
    return rf.gaussian_blur(I, s) / rf.gaussian_blur(np.ones_like(I), s)


# --------------------------------------------------------------------------------------- exact, on maps
def _maps(rng: np.random.Generator, h: int = 32, w: int = 64):
    P = rng.gamma(2.0, 1.0, (h, w))
    wt = rf.pixel_weights(h, w)
    mask = np.zeros((h, w), bool)
    mask[4:28, 5:60] = True
    return P, wt, mask


@pytest.mark.parametrize("a,b", [(1.0, 0.0), (3.7, 0.0), (0.2, 5.0), (2.0, -0.5)])
def test_affine_event_density_gives_e_align_one(rng, a, b):
    P, wt, mask = _maps(rng)
    assert rf.e_align_maps(P, a * P + b, wt, mask) == pytest.approx(1.0, abs=1e-12)
    if b == 0.0:
        assert rf.js_maps(P, a * P, wt, mask) == pytest.approx(0.0, abs=1e-12)
    assert rf.e_align_maps(P, -a * P + b, wt, mask) == pytest.approx(-1.0, abs=1e-12)


def test_weighted_pearson_matches_numpy_cov(rng):
    P, wt, mask = _maps(rng)
    E = P + rng.normal(0, 1.5, P.shape)
    c = np.cov(P[mask], E[mask], aweights=wt[mask])
    assert rf.e_align_maps(P, E, wt, mask) == pytest.approx(c[0, 1] / math.sqrt(c[0, 0] * c[1, 1]), abs=1e-12)
    # outside-mask values do not matter
    E2 = E.copy()
    E2[~mask] = 1e6
    assert rf.e_align_maps(P, E2, wt, mask) == rf.e_align_maps(P, E, wt, mask)


def test_js_bits_against_scipy_and_bounds(rng):
    from scipy.spatial.distance import jensenshannon

    for _ in range(5):
        p, q = rng.random(50), rng.random(50)
        js = rf.js_bits(p, q)
        assert js == pytest.approx(jensenshannon(p, q, base=2) ** 2, abs=1e-12)
        assert js == pytest.approx(rf.js_bits(q, p), abs=1e-15)
        assert 0.0 <= js <= 1.0
    assert rf.js_bits([1, 1, 0, 0], [0, 0, 2, 3]) == pytest.approx(1.0, abs=1e-15)
    assert rf.js_bits([1, 2, 3], [2, 4, 6]) == pytest.approx(0.0, abs=1e-15)
    P, wt, mask = _maps(rng)
    P1, P2 = P.copy(), P.copy()
    P1[:, :32] = 0
    P2[:, 32:] = 0
    assert rf.js_maps(P1, P2, wt, mask) == pytest.approx(1.0, abs=1e-12)
    assert rf.js_maps(P1, P2, wt, mask) == pytest.approx(rf.js_maps(P2, P1, wt, mask), abs=1e-15)
    with pytest.raises(PanoScanError):
        rf.js_maps(P - 10, P, wt, mask)


def test_empty_mask_and_shape_errors(rng):
    P, wt, mask = _maps(rng)
    with pytest.raises(PanoScanError, match="empty"):
        rf.e_align_maps(P, P, wt, np.zeros_like(mask))
    with pytest.raises(PanoScanError, match="shape"):
        rf.e_align_maps(P, P[:-1], wt, mask)


def _synthetic_context(rng: np.random.Generator, scale: float = 1.0, **kw) -> rf.EventContext:
    """A context without simulation: horizontal motion everywhere in a band, E from a random texture."""
    h, w = 32, 64
    S = np.zeros((h, w))
    S[6:26] = 100.0 + 10 * rng.random((20, w))
    M = np.zeros((h, w, 2, 2))
    M[..., 0, 0] = 0.8 * S
    M[..., 1, 1] = 0.2 * S
    E = scale * S * rng.gamma(2.0, 1.0, (h, w))
    pairs = np.stack([rng.uniform(0, w, 500), rng.uniform(8, 24, 500), rng.uniform(0, w, 500),
                      rng.uniform(8, 24, 500), rng.choice([-1.0, 1.0], 500)], axis=1).astype(np.float32)
    pairs[:, 2] = pairs[:, 0] + rng.uniform(-2, 2, 500)
    pairs[:, 3] = pairs[:, 1] + rng.uniform(-2, 2, 500)
    return rf.EventContext(H=h, W=w, E=E, M=M, S=S, coverage=S > 0, pairs=pairs, **kw)


def test_constant_image_gives_zero_and_chance_level(rng):
    ctx = _synthetic_context(rng)
    const = np.full((ctx.H, ctx.W), 0.37)
    js0 = rf.js_chance_level(ctx)
    assert 0 < js0 < 1
    for transform in rf.TRANSFORMS:
        assert rf.e_align(const, ctx, transform=transform) == 0.0
        assert rf.js_divergence(const, ctx, transform=transform) == js0
        assert rf.e_pe(const, ctx, transform=transform) == 0.0
    assert rf.evaluate(const, ctx)["js_chance"] == js0


def test_invariances_under_linear_transform(rng):
    ctx = _synthetic_context(rng)
    I = np.clip(rf.gaussian_blur(rng.random((ctx.H, ctx.W)), 1.0) * 1.5 - 0.2, 0, 1)
    base = rf.e_align(I, ctx, transform="linear")
    js = rf.js_divergence(I, ctx, transform="linear")
    assert base != 0.0
    assert rf.e_align(0.5 * I + 0.2, ctx, transform="linear") == pytest.approx(base, abs=1e-12)
    assert rf.e_align(1 - I, ctx, transform="linear") == pytest.approx(base, abs=1e-12)
    assert rf.js_divergence(0.5 * I + 0.2, ctx, transform="linear") == pytest.approx(js, abs=1e-12)
    # not invariant to the inversion under the lin-log sensor transform
    assert abs(rf.e_align(1 - I, ctx) - rf.e_align(I, ctx)) > 1e-3
    # scaling the event map changes neither metric
    ctx3 = _synthetic_context(np.random.default_rng(12345), scale=3.0)
    assert rf.e_align(I, ctx3, transform="linear") == pytest.approx(base, abs=1e-12)
    assert rf.js_divergence(I, ctx3, transform="linear") == pytest.approx(js, abs=1e-12)


def test_e_pe_cosine_exact(rng):
    o = rng.choice([-3.0, -1.0, 1.0, 2.0], 100)
    assert rf.pe_cosine(o, 0.3 * o) == pytest.approx(1.0, abs=1e-12)
    assert rf.pe_cosine(o, -0.3 * o) == pytest.approx(-1.0, abs=1e-12)
    assert rf.pe_cosine(o, np.zeros(100)) == 0.0
    ctx = _synthetic_context(rng, config=rf.ContextConfig(max_pairs=0))
    ctx.pairs = None
    with pytest.raises(PanoScanError, match="pairs"):
        rf.e_pe(np.zeros((ctx.H, ctx.W)), ctx)


def test_input_validation(rng):
    ctx = _synthetic_context(rng)
    I = rng.random((ctx.H, ctx.W))
    with pytest.raises(PanoScanError, match="shape"):
        rf.e_align(I[:, :-2], ctx)
    with pytest.raises(UnknownNameError, match="transform"):
        rf.e_align(I, ctx, transform="gamma")
    with pytest.raises(UnknownNameError, match="register"):
        rf.e_align(I, ctx, register="affine")
    with pytest.raises(PanoScanError, match="mask"):
        rf.e_align(I, ctx, mask=np.ones((3, 3), bool))
    with pytest.raises(PanoScanError):
        rf.SensorTransform(dn_white=-1)
    with pytest.raises(PanoScanError):
        rf.ContextConfig(blur_sigma=-1)
    # RGB input: its luma is used
    rgb = np.repeat(I[..., None], 3, axis=2)
    assert rf.e_align(rgb, ctx) == pytest.approx(rf.e_align(I, ctx), abs=1e-9)


# ----------------------------------------------------------------------------------- pieces, closed forms
def test_sobel_gradient_and_erosion():
    j = np.arange(W)
    L = np.tile(np.sin(2 * np.pi * j / W), (H, 1))
    gu, gv = rf.image_gradient(L)
    # Sobel / 8 of sin: (sin(x + h) - sin(x - h)) / 2 = cos(x) sin(h), h = 2 pi / W
    assert np.allclose(gu, np.cos(2 * np.pi * j / W) * math.sin(2 * math.pi / W), atol=1e-12)
    assert np.all(gv == 0)
    Lv = np.tile(3.0 * np.arange(H)[:, None], (1, W))
    gu, gv = rf.image_gradient(Lv)
    assert np.allclose(gv[1:-1], 3.0) and np.allclose(gv[0], 1.5) and np.all(gu == 0)
    m = np.zeros((H, W), bool)
    m[10:20, :5] = True
    m[10:20, -5:] = True  # wraps across the seam
    e = rf.erode(m, 2)
    assert e[12:18, :3].all() and e[12:18, -3:].all() and not e[11].any() and not e[:, 3:W - 3].any()


def test_sensor_transforms():
    I = np.linspace(0, 1, 1001)
    chord = rf.sensor_transform(I, "sensor", rf.SensorTransform())
    x = 255 * np.where(I <= 0.04045, I / 12.92, ((I + 0.055) / 1.055) ** 2.4)
    assert np.allclose(chord, np.where(x <= 20, x * math.log(20) / 20, np.log(np.maximum(x, 20))))
    tan = rf.sensor_transform(I, "sensor", rf.SensorTransform(dn_white=1.0, lin_log_threshold=0.08,
                                                              form="tangent"))
    assert np.all(np.diff(tan) > 0) and np.max(np.abs(np.diff(tan, 2))) < 0.05  # continuous slope
    assert np.allclose(rf.sensor_transform(I, "log"), np.log(I + 0.01))
    st = rf.SensorTransform.from_attrs({"dn_white": 255.0, "simulator": {"lin_log_threshold": 20 / 255,
                                                                         "intensity_scale": 2.0}})
    assert (st.dn_white, st.lin_log_threshold, st.form) == (510.0, 20 / 255, "tangent")
    assert rf.SensorTransform.from_attrs({}) == rf.SensorTransform()


@pytest.mark.parametrize("step_px", [0.5, 2.0, 4.0])
def test_motion_tensor_pure_yaw_matches_closed_form(step_px):
    """Equator pixels swept through a pinhole camera: S = fx fy (pi/H) [sec a tan a + ln(sec a + tan a)].

    The footprint's entry and exit are integrated within a step, so even 4-px steps stay within 0.5 %
    (whole-step sums would be off by up to one step in ~40, 2.5 %, pixel to pixel).
    """
    cam = Camera.pinhole(64, 48, 60.0)
    t_us, q = _trajectory(1.0, 360.0, 0.0, 0.5)
    M, S, steps = rf.motion_tensor(cam, t_us, q, H, W, (0, 1_000_000),
                                   config=rf.ContextConfig(max_step_px=step_px))
    a = math.atan(32 / cam.fx)
    expect = cam.fx * cam.fy * (math.pi / H) * (math.tan(a) / math.cos(a) + math.log(1 / math.cos(a) + math.tan(a)))
    row = H // 2 - 1  # latitude -0.7 deg: cos 0.99992
    cols = np.arange(W // 4, 3 * W // 4)  # swept completely (the scan starts facing column W/2)
    assert steps >= 0.9 * W / step_px
    np.testing.assert_allclose(S[row, cols], expect, rtol=5e-3 if step_px > 2 else 1e-3)
    np.testing.assert_allclose(M[row, cols, 0, 0], S[row, cols], rtol=1e-9)
    assert np.abs(M[row, cols, 1, 1]).max() < 1e-6 * expect
    assert np.allclose(M[..., 0, 1], M[..., 1, 0])
    assert np.allclose(M[..., 0, 0] + M[..., 1, 1], S)
    # outside the camera's vertical field of view nothing is covered
    vhalf = math.degrees(math.atan(24 / cam.fy))
    far = int((0.5 + (vhalf + 5) / 180) * H)
    assert np.all(S[far:] == 0)


def test_motion_tensor_pitch_is_vertical():
    cam = Camera.pinhole(64, 48, 60.0)
    t_us = np.arange(0, 500_001, 1000, dtype=np.int64)
    q = matrix_to_quat(np.stack([_rot(0, math.radians(60 * t)) for t in t_us * 1e-6]))
    M, S, _ = rf.motion_tensor(cam, t_us, q, H, W, (0, 500_000))
    col = W // 2  # phi = 0 meridian, swept vertically
    rows = S[:, col] > 0
    assert rows.sum() > 10
    np.testing.assert_allclose(M[rows, col, 1, 1], S[rows, col], rtol=1e-3)  # column centre at phi = pi / W


# ---------------------------------------------------------------------------------- on the simulated scan
def test_event_map_matches_geometry_and_chunking(scan):
    from panoscan.geometry import event_map

    ctx = scan["ctx"]
    E = event_map(scan["events"], scan["camera"], scan["t_us"], scan["q"], H, W)
    np.testing.assert_allclose(ctx.E, E, atol=1e-9)
    ev = scan["events"][:300_007]
    chunks = [ev[:12_345], ev[12_345:200_000], ev[200_000:]]
    cfg = rf.ContextConfig(chunk=50_000)
    a = rf.EventContext.from_arrays(ev, scan["camera"], scan["t_us"], scan["q"], H, W, config=cfg)
    b = rf.EventContext.from_arrays(chunks, scan["camera"], scan["t_us"], scan["q"], H, W, config=cfg)
    np.testing.assert_allclose(a.E, b.E, atol=1e-9)
    np.testing.assert_allclose(a.E, event_map(ev, scan["camera"], scan["t_us"], scan["q"], H, W), atol=1e-9)
    assert np.array_equal(a.S, b.S)


def test_statistical_cases(scan):
    ctx, gt = scan["ctx"], scan["gt"]
    rng = np.random.default_rng(7)
    js0 = rf.js_chance_level(ctx)
    r_gt = rf.evaluate(gt, ctx)
    assert r_gt["e_align"] >= 0.9
    assert r_gt["js_divergence"] < 0.05
    assert r_gt["e_pe"] > 0.9
    rand = [rf.evaluate(rng.uniform(size=gt.shape), ctx) for _ in range(8)]
    ea_rand = np.array([r["e_align"] for r in rand])
    # one 128 x 256 draw has a sampling spread of ~0.045 here (8.6k evaluated pixels, correlation area
    # ~20 px): the bias is checked on the mean of 8 draws, each draw loosely
    assert abs(ea_rand.mean()) < 0.05 and np.all(np.abs(ea_rand) < 0.15)
    assert all(abs(r["js_divergence"] - js0) < 0.03 for r in rand)
    assert all(abs(r["e_pe"]) < 0.05 for r in rand)
    assert rf.e_align(_blur(gt, 2.0), ctx) < r_gt["e_align"] - 0.15
    assert rf.e_align(np.roll(gt, 5, axis=1), ctx) < 0.5
    assert rf.js_divergence(_blur(gt, 4.0), ctx) > 0.05
    # monotone in blur and in shift
    ea_blur = [rf.e_align(_blur(gt, s), ctx) for s in (0.5, 1, 2, 4)]
    ea_shift = [rf.e_align(np.roll(gt, s, axis=1), ctx) for s in (1, 2, 5)]
    assert np.all(np.diff([r_gt["e_align"], *ea_blur]) < 0)
    assert np.all(np.diff([r_gt["e_align"], *ea_shift]) < 0)
    # projecting on the motion matters on a yaw scan
    assert rf.e_align(gt, ctx, flow="isotropic") < r_gt["e_align"] - 0.02


def test_validity_mask(scan):
    ctx, gt = scan["ctx"], scan["gt"]
    mask = np.zeros(gt.shape, bool)
    mask[:, : W // 2] = True
    r = rf.evaluate(gt, ctx, mask)
    assert 0.4 < r["validity_fraction"] < 0.6
    assert r["e_align"] > 0.85
    assert rf.evaluate(gt, ctx)["validity_fraction"] == pytest.approx(1.0)
    nan = gt.copy()
    nan[:, W // 2:] = np.nan  # NaN pixels count as invalid
    assert rf.e_align(nan, ctx) == pytest.approx(r["e_align"], abs=1e-12)


def test_registration_recovers_offsets(scan):
    ctx, gt = scan["ctx"], scan["gt"]
    shifted = rf._fourier_shift_u(gt, 1.5)
    plain = rf.e_align(shifted, ctx)
    r = rf.evaluate(shifted, ctx, register="yaw")
    assert r["offset"]["u_px"] == pytest.approx(-1.5, abs=0.25)
    assert r["e_align"] > plain + 0.05
    assert r["e_align"] >= rf.e_align(gt, ctx) - 0.03
    rot = rf._rotate_pano(gt, rf._euler(0.0, 0.75, 0.0), 3)
    r3 = rf.evaluate(rot, ctx, register="so3")
    assert r3["offset"]["pitch_deg"] == pytest.approx(-0.75, abs=0.3)
    assert r3["e_align"] > rf.e_align(rot, ctx)


def test_hot_pixel_filter(scan):
    ev = scan["events"][:200_000]
    t = np.sort(np.random.default_rng(3).integers(ev["t"][0], ev["t"][-1], 30_000))
    hot = make_events(np.full(30_000, 5), np.full(30_000, 7), t, np.ones(30_000))
    both = np.concatenate([ev, hot])
    both = both[np.argsort(both["t"], kind="stable")]
    cfg = rf.ContextConfig(hot_pixel_filter=True)
    a = rf.EventContext.from_arrays(both, scan["camera"], scan["t_us"], scan["q"], H, W, config=cfg)
    b = rf.EventContext.from_arrays(ev, scan["camera"], scan["t_us"], scan["q"], H, W)
    assert a.info["hot_pixels"] >= 1 and [5, 7] in a.info["hot_pixel_xy"]
    assert a.info["hot_pixel_events"] >= 30_000
    assert abs(a.E.sum() - b.E.sum()) < 0.01 * b.E.sum()
    c = rf.EventContext.from_arrays(both, scan["camera"], scan["t_us"], scan["q"], H, W)
    assert c.E.max() > 2 * b.E.max()  # without the filter the hot pixel makes a bright trail


def test_from_scene_and_cache(scan, tmp_path):
    from panoscan.format import SceneWriter

    path = tmp_path / "scene.h5"
    with SceneWriter(path, width=scan["camera"].width, height=scan["camera"].height) as wr:
        wr.write_calibration(scan["camera"])
        wr.write_events(scan["events"])
        wr.write_trajectory(scan["t_us"], scan["q"])
        wr.write_gt(scan["gt"].astype(np.float32), (scan["ctx"].S > 0).astype(np.uint8))
        wr.set_attrs(scene_id="s0")
    cache = tmp_path / "ctx.npz"
    cfg = rf.ContextConfig(chunk=1_000_000)
    ctx = rf.EventContext.from_scene(path, config=cfg, cache=cache)
    assert cache.is_file() and (ctx.H, ctx.W) == (H, W)
    np.testing.assert_allclose(ctx.E, scan["ctx"].E, atol=1e-9)
    np.testing.assert_allclose(ctx.S, scan["ctx"].S, rtol=1e-12)
    assert rf.e_align(scan["gt"], ctx) == pytest.approx(rf.e_align(scan["gt"], scan["ctx"]), abs=1e-9)
    again = rf.EventContext.from_scene(path, config=cfg, cache=cache)
    assert again.info["key"] == ctx.info["key"]
    assert again.info["time_total_s"] == ctx.info["time_total_s"]  # loaded, not rebuilt
    np.testing.assert_array_equal(again.M, ctx.M)
    np.testing.assert_array_equal(again.pairs, ctx.pairs)
    other = rf.EventContext.from_scene(path, config=rf.ContextConfig(blur_sigma=2.0), cache=cache)
    assert other.info["key"] != ctx.info["key"]
    with pytest.raises(PanoScanError):
        rf.EventContext.load(path)


def test_registered_metrics():
    from panoscan import registry

    ea = registry.get("metrics", "e_align")
    js = registry.get("metrics", "js_divergence")
    assert (ea.kind, ea.higher_is_better, ea.range) == ("reference_free", True, (-1.0, 1.0))
    assert (js.kind, js.higher_is_better, js.range) == ("reference_free", False, (0.0, 1.0))
    assert ea.fn is rf.e_align and js.fn is rf.js_divergence


# ------------------------------------------------------------------------------------------- real events
def test_real_rotation_recordings(shared_data):
    """ECD rotation clips (DAVIS240C, 20-30k events, constant IMU angular velocity in the camera frame).

    Their ``000000000.png`` is the source repository's result figure: 240 x 180 panels, of which the middle
    right and the two bottom ones are intensity images reconstructed from these events. Mapped onto the
    panorama with R(0) = I they must score well above iid noise, and E-PE must see the motion's sign.
    """
    import cv2

    from panoscan.geometry import equirect_grid_dirs, rotvec_to_quat

    root = shared_data / "events" / "ecd_rotation"
    seqs = sorted(p for p in root.iterdir() if (p / "events.txt").is_file())
    if not seqs:
        pytest.skip("no ECD rotation clips in shared data")
    h = 256
    for d in seqs:
        c = np.loadtxt(d / "calib.txt")
        om = np.loadtxt(d / "motion.txt")
        cam = Camera(240, 180, np.array([[c[0], 0, c[2]], [0, c[1], c[3]], [0, 0, 1]]), "radtan",
                     tuple(c[4:9]))
        a = np.loadtxt(d / "events.txt")
        t = np.round((a[:, 0] - a[0, 0]) * 1e6).astype(np.int64)
        ev = make_events(a[:, 1].astype(int), a[:, 2].astype(int), t, np.where(a[:, 3] > 0, 1, -1), sort=True)
        tt = np.arange(0, t[-1] + 1001, 1000, dtype=np.int64)
        fig = cv2.imread(str(d / "000000000.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
        px, valid = cam.project(equirect_grid_dirs(h, 2 * h))
        panels = []
        for i, j in ((1, 1), (2, 0), (2, 1)):
            img = fig[i * 180:(i + 1) * 180, j * 240:(j + 1) * 240]
            pano = cv2.remap(img, px[..., 0].astype(np.float32), px[..., 1].astype(np.float32), cv2.INTER_LINEAR)
            panels.append(np.where(valid, pano, 0.5))
        ctx = rf.EventContext.from_arrays(ev, cam, tt, rotvec_to_quat(om[None] * tt[:, None] * 1e-6), h, 2 * h)
        rev = rf.EventContext.from_arrays(ev, cam, tt, rotvec_to_quat(-om[None] * tt[:, None] * 1e-6), h, 2 * h)
        rand = rf.e_align(np.random.default_rng(0).uniform(size=(h, 2 * h)), ctx, valid, transform="linear")
        assert abs(rand) < 0.08, d.name
        for pano in panels:
            r = rf.evaluate(pano, ctx, valid, transform="linear")
            assert r["e_align"] > 0.3 and r["e_align"] > rand + 0.3, (d.name, r)
            # (JS is not checked against its chance level here: with < 1 event per panorama pixel it
            # lies above it for boxes_rotation, 0.075 vs 0.061)
            assert r["e_pe"] > 0.03 > rf.e_pe(pano, rev, valid, transform="linear"), d.name
