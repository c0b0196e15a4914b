from __future__ import annotations

import cv2
import numpy as np
import pytest

import renderers
from panoscan.errors import PanoScanError, UnknownNameError
from panoscan.geometry import Camera, dir_to_equirect, equirect_grid_dirs, equirect_to_dir, so3_exp
from renderers.remap import RemapConfig, RemapRenderer, build_pyramid, n_pyramid_levels, pad_level, upsample2
from renderers.synthetic import SyntheticConfig, synthetic_panorama

# Rotations (rotation vectors): identity, yaw 90, looking backward across the phi = +-pi seam, pitched
# up to 80 deg (the top pole in view), pitched down with roll, an arbitrary one.
ROTVECS = np.array([[0, 0, 0], [0, np.pi / 2, 0], [0, np.pi, 0], [-1.4, 0, 0], [1.3, 0.4, 0.3],
                    [0.3, -2.0, 0.5]])


def sphere_texture(H, seed=0, n=24, freq=(3.0, 9.0)):
    """A texture that is smooth on the sphere (also at the poles and the seam): random 3-D plane waves."""
    rng = np.random.default_rng(seed)
    d = equirect_grid_dirs(H, 2 * H)
    k = rng.normal(size=(n, 3))
    k *= (rng.uniform(*freq, size=n) / np.linalg.norm(k, axis=1))[:, None]
    ph = rng.uniform(0, 2 * np.pi, n)
    amp = rng.uniform(0.5, 1.0, n) / n
    f = 0.5 + np.cos(d @ k.T + ph) @ amp

    def exact(dirs):
        return 0.5 + np.cos(dirs @ k.T + ph) @ amp

    return f.astype(np.float32), exact


def marker_views(camera, rotations, H, sigma_deg):
    """Per rotation: a marker panorama with markers at chosen pixels of the view, and those pixels."""
    out = []
    w, h = camera.width, camera.height
    targets = np.array([[0.5 * w, 0.5 * h], [0.2 * w, 0.25 * h], [0.8 * w, 0.3 * h], [0.25 * w, 0.8 * h],
                        [0.85 * w, 0.82 * h]])
    for R in rotations:
        d = camera.unproject(targets) @ R.T
        u, v = dir_to_equirect(d, H, 2 * H)
        phi = np.degrees((u / (2 * H) - 0.5) * 2 * np.pi)
        theta = np.degrees((v / H - 0.5) * np.pi)
        cfg = SyntheticConfig(height=H, kind="markers", markers=tuple(zip(phi.tolist(), theta.tolist())),
                              marker_sigma_deg=sigma_deg, background=0.0)
        pano = synthetic_panorama(cfg, 0)
        px, valid = camera.project(d @ R)  # camera.project(R^T d)
        assert valid.all()
        out.append((pano, px))
    return out


def centroid(img, p, radius):
    x0, y0 = int(round(p[0])), int(round(p[1]))
    ys, xs = np.mgrid[max(0, y0 - radius):min(img.shape[0], y0 + radius + 1),
                      max(0, x0 - radius):min(img.shape[1], x0 + radius + 1)]
    wgt = img[ys, xs].astype(np.float64)
    return np.array([(wgt * xs).sum() / wgt.sum(), (wgt * ys).sum() / wgt.sum()])


@pytest.fixture(scope="module")
def rotations():
    return so3_exp(ROTVECS)


def test_registry_and_config():
    r = renderers.create("remap", lod_bias=0.5)
    assert isinstance(r, RemapRenderer) and r.config.lod_bias == 0.5
    assert RemapRenderer(RemapRenderer.Config(antialias=False)).config.antialias is False
    with pytest.raises(UnknownNameError, match="remap"):
        renderers.create("remapp")
    with pytest.raises(UnknownNameError):
        renderers.create("remap", no_such_field=1)


def test_matches_independent_cv2_reference(rotations):
    # Without antialiasing the renderer is bilinear sampling at (u - 0.5, v - 0.5): compare with cv2.remap
    # on maps built from geometry.dir_to_equirect (BORDER_WRAP; rotations keep away from the poles).
    pano, _ = sphere_texture(128)
    cam = Camera.preset("davis346").with_size(87, 65)
    R = rotations[[0, 1, 2, 5]]
    frames = RemapRenderer(antialias=False).render(pano, cam, R)
    b = cam.bearings()
    for f, Ri in zip(frames, R):
        u, v = dir_to_equirect(b @ Ri.T, 128, 256)
        assert v.min() > 1 and v.max() < 127
        ref = cv2.remap(pano, (u - 0.5).astype(np.float32), (v - 0.5).astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_WRAP)
        # cv2 quantises interpolation weights to 1/32
        np.testing.assert_allclose(f, ref, atol=0.02 * np.ptp(pano))
        assert np.abs(f - ref).mean() < 2e-3


def test_analytic_texture_everywhere_including_seam_and_poles(rotations):
    pano, exact = sphere_texture(256)
    cam = Camera.preset("davis346").with_size(116, 87)
    frames = RemapRenderer().render(pano, cam, rotations)
    b = cam.bearings()
    for f, Ri in zip(frames, rotations):
        np.testing.assert_allclose(f, exact(b @ Ri.T), atol=2e-3)
    # looking straight at the pole: the sphere continues across it
    up = so3_exp(np.array([[-np.pi / 2, 0.0, 0.0], [np.pi / 2, 0.3, 0.0]]))
    for f, Ri in zip(RemapRenderer().render(pano, cam, up), up):
        np.testing.assert_allclose(f, exact(b @ Ri.T), atol=2e-3)


def test_seam_and_pole_symmetries_exact(rotations, rng):
    pano = rng.random((64, 128)).astype(np.float32)
    cam = Camera.preset("davis240").with_size(48, 36)
    r = RemapRenderer()
    # yaw by pi == panorama rolled by W/2: the seam is invisible
    Ry = so3_exp(np.array([0.0, np.pi, 0.0]))
    a = r.render(pano, cam, Ry[None] @ rotations)
    b = r.render(np.roll(pano, -64, axis=1), cam, rotations)
    np.testing.assert_allclose(a, b, atol=1e-5)
    # roll by pi == panorama flipped up-down and left-right (poles swap)
    Rz = so3_exp(np.array([0.0, 0.0, np.pi]))
    a = r.render(pano, cam, Rz[None] @ rotations)
    b = r.render(np.ascontiguousarray(pano[::-1, ::-1]), cam, rotations)
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_seam_continuity():
    # A view centred on the seam of a smooth texture has no jump between the columns either side of it.
    pano, exact = sphere_texture(256, seed=3)
    cam = Camera.pinhole(64, 48, 60.0)
    R = so3_exp(np.array([[0.0, np.pi, 0.0]]))
    f = RemapRenderer(antialias=False).render(pano, cam, R)[0]
    jumps = np.abs(np.diff(f, axis=1))
    assert jumps[:, 30:33].max() < 2 * jumps[:, 10:20].max() + 1e-6
    np.testing.assert_allclose(f, exact(cam.bearings() @ R[0].T), atol=3e-3)


def test_antialiasing_of_dense_panorama():
    # A 1-px checkerboard seen by a small sensor averages to grey with antialiasing, aliases without.
    board = (np.indices((512, 1024)).sum(axis=0) % 2).astype(np.float32)
    cam = Camera.pinhole(64, 48, 60.0)
    R = so3_exp(np.array([[0.0, 0.0, 0.0], [0.2, 1.0, 0.0]]))
    smooth = RemapRenderer().render(board, cam, R)
    raw = RemapRenderer(antialias=False).render(board, cam, R)
    assert abs(smooth.mean() - 0.5) < 0.02 and smooth.std() < 0.05
    assert raw.std() > 0.15


def test_markers_at_predicted_pixels(rotations):
    cam = Camera.preset("davis346")
    views = marker_views(cam, rotations, 512, sigma_deg=0.5)
    r = RemapRenderer()
    errs = []
    for (pano, px), Ri in zip(views, rotations):
        frame = r.render(pano, cam, Ri[None])[0]
        for p in px:
            errs.append(np.linalg.norm(centroid(frame, p, 8) - p))
    assert max(errs) < 0.5, errs
    assert np.mean(errs) < 0.15


def test_deterministic_no_mutation_and_batching(rotations, rng):
    pano = rng.random((64, 128)).astype(np.float32)
    before = pano.copy()
    cam = Camera.preset("dvs128").with_size(32, 32)
    r = RemapRenderer()
    a = r.render(pano, cam, rotations)
    b = RemapRenderer().render(pano.copy(), cam, rotations)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.concatenate([r.render(pano, cam, rotations[i:i + 1])
                                                  for i in range(len(rotations))]), a)
    np.testing.assert_array_equal(pano, before)
    assert a.dtype == np.float32 and a.shape == (len(rotations), 32, 32)
    assert r.render(pano, cam, rotations[:0]).shape == (0, 32, 32)
    # in-place edit of a cached panorama is noticed (fingerprint)
    pano[:] = 0.25
    np.testing.assert_allclose(r.render(pano, cam, rotations[:1]), 0.25, atol=1e-6)


def test_render_fills_a_given_array(rotations, rng):
    """``out`` receives the very frames a fresh array would, is returned, and is checked."""
    pano = rng.random((64, 128)).astype(np.float32)
    cam = Camera.preset("dvs128").with_size(32, 24)
    r = RemapRenderer()
    expect = r.render(pano, cam, rotations)
    buf = np.full((len(rotations) + 2, 24, 32), np.nan, np.float32)
    got = r.render(pano, cam, rotations, out=buf[:len(rotations)])
    assert np.shares_memory(got, buf) and np.array_equal(got, expect)
    assert np.isnan(buf[len(rotations):]).all()  # nothing written beyond
    for bad in (np.zeros((len(rotations), 24, 32)), np.zeros((len(rotations), 32, 24), np.float32),
                buf[:len(rotations), :, ::2], [[0.0]]):
        with pytest.raises(PanoScanError, match="out must be"):
            r.render(pano, cam, rotations, out=bad)
    # the NaN scan runs once per panorama, with its pyramid: a new array with a NaN is still refused
    bad_pano = pano.copy()
    bad_pano[3, 5] = np.inf
    with pytest.raises(PanoScanError, match="NaN or Inf"):
        r.render(bad_pano, cam, rotations)


@pytest.mark.parametrize("lod_spread", [0.0, 0.5])
def test_plain_row_loop_equals_the_general_one(rng, lod_spread):
    # pitches from the equator to past 60 deg: some rows take the two-sample (per-pixel blends) or the
    # one-sample (one level) loop, some need longitude reductions, some have both kinds of pixels; the fast
    # loops must not change a single value
    pano = rng.random((256, 512)).astype(np.float32)
    cam = Camera.preset("davis346").with_size(96, 72)
    R = so3_exp(np.stack([np.linspace(0.0, -1.2, 9), np.linspace(0.0, 2.0, 9), np.zeros(9)], 1))
    fast = RemapRenderer(lod_spread=lod_spread)
    assert (fast.one_level(cam, 256) is None) == (lod_spread == 0.0)  # both loops are exercised
    general = RemapRenderer(lod_spread=lod_spread)
    general._plain_rows = False
    np.testing.assert_array_equal(fast.render(pano, cam, R), general.render(pano, cam, R))


def test_odd_level_heights_keep_the_per_pixel_blend(rng):
    # a 125-row panorama: the level to pre-filter is odd, so it cannot be blended with an upsampled level
    cam = Camera.pinhole(32, 24, 60.0)
    R = so3_exp(np.array([[0.1, 0.5, 0.0], [-0.3, 2.0, 0.1]]))
    for H, one in ((125, False), (126, True)):
        pano = rng.random((H, 2 * H)).astype(np.float32)
        r = RemapRenderer()
        star = r.one_level(cam, H)
        assert (star is not None) == one and (star is None or 0.0 < star % 1.0), (H, star)
        frames = r.render(pano, cam, R)
        assert frames.shape == (2, 24, 32) and np.isfinite(frames).all()
        if not one:
            np.testing.assert_array_equal(frames, RemapRenderer(lod_spread=0.0).render(pano, cam, R))


def test_upsample2_is_bilinear_at_the_finer_texel_centres(rng):
    level = rng.random((16, 32)).astype(np.float32)
    up = upsample2(level)
    assert up.shape == (32, 64) and up.dtype == np.float32
    # cv2's bilinear resize samples at the same half-pixel centres; the seam wraps: compare on a wrapped copy
    wrapped = np.concatenate([level[:, -2:], level, level[:, :2]], axis=1)
    ref = cv2.resize(wrapped, (2 * wrapped.shape[1], 32), interpolation=cv2.INTER_LINEAR)[:, 4:-4]
    np.testing.assert_allclose(up[1:-1], ref[1:-1], atol=1e-6)
    # the row beyond the pole is the first row half a turn away
    np.testing.assert_allclose(up[0, 0], 0.75 * (0.75 * level[0, 0] + 0.25 * level[0, -1])
                               + 0.25 * (0.75 * level[0, 16] + 0.25 * level[0, 15]), rtol=1e-6)


def test_one_prefiltered_level_when_the_pitch_spread_is_small():
    pano = synthetic_panorama(SyntheticConfig(height=512), 0)
    R = so3_exp(np.stack([np.linspace(0.0, -0.6, 5), np.linspace(0.0, 2.5, 5), np.zeros(5)], 1))
    narrow, wide = Camera.pinhole(64, 48, 60.0), Camera.pinhole(64, 48, 120.0)
    n = n_pyramid_levels(512, RemapConfig().max_levels)
    one = RemapRenderer()
    (_, ell, l0, frac, _), star = one._table(narrow, 512, n)
    assert star is not None and 1.0 < star < 2.0 and not l0.any() and not frac.any()
    assert one.one_level(narrow, 512) == star
    # the level every pixel samples: (1 - f) L_l + f up(L_l+1), padded like any level
    lv, f = int(star), star - int(star)
    levels = build_pyramid(pano, lv + 2)
    flat = one._pyramid(pano, pano, star)[0]
    expect = pad_level((1.0 - f) * levels[lv] + f * upsample2(levels[lv + 1]))
    np.testing.assert_allclose(flat[:expect.size].reshape(expect.shape), expect, rtol=1e-6, atol=1e-7)
    assert one.one_level(wide, 512) is None  # 2 octaves of pitch across a 120 deg pinhole
    per_pixel = RemapRenderer(lod_spread=0.0)
    assert per_pixel.one_level(narrow, 512) is None
    a, b = one.render(pano, narrow, R), per_pixel.render(pano, narrow, R)
    psnr = 10 * np.log10(b.max() ** 2 / np.mean((a - b) ** 2))
    assert 40.0 < psnr < 90.0, psnr  # close to the per-pixel blend, but not the same thing
    general = RemapRenderer()
    general._plain_rows = False
    np.testing.assert_array_equal(general.render(pano, narrow, R), a)  # the one-sample loop changes nothing
    # the wide camera takes the per-pixel path in both: equal up to the float32 rounding of a row that one
    # takes through the vectorised two-sample loop and the other through the general one (seen once in a
    # full suite run: 21 pixels of one row, 1.9e-7 apart); the one-level path differs by ~1e-5 and more
    np.testing.assert_allclose(one.render(pano, wide, R), per_pixel.render(pano, wide, R), rtol=0, atol=1e-6)
    with pytest.raises(PanoScanError, match="lod_spread must be >= 0"):
        RemapRenderer(lod_spread=-1.0)


def test_bad_inputs(rotations):
    cam = Camera.pinhole(16, 12, 60.0)
    r = RemapRenderer()
    with pytest.raises(PanoScanError, match="W = 2H"):
        r.render(np.zeros((10, 30), np.float32), cam, rotations)
    bad = np.zeros((8, 16), np.float32)
    bad[2, 3] = np.nan
    with pytest.raises(PanoScanError, match="NaN"):
        r.render(bad, cam, rotations)
    with pytest.raises(PanoScanError, match=r"\[T, 3, 3\]"):
        r.render(np.zeros((8, 16), np.float32), cam, np.zeros((2, 3)))
    with pytest.raises(PanoScanError, match="orthonormal"):
        r.render(np.zeros((8, 16), np.float32), cam, 2 * np.eye(3)[None])


def test_equirect_helpers_roundtrip():
    # sanity of the geometry contract the renderer relies on (pixel-centre convention)
    d = equirect_to_dir(np.array([64.0]), np.array([32.0]), 64, 128)
    np.testing.assert_allclose(d, [[0.0, 0.0, 1.0]], atol=1e-12)


def test_float32_angles_stay_within_the_stated_precision(rng):
    """The kernel's float32 directions are within 2.5e-4 px (at 4096 columns) of float64 maths, everywhere.

    Measured on the sphere: a longitude error counts times cos(latitude) (the columns' true spacing, as
    the rip-map samples them), so the poles are included.
    """
    from renderers.remap import _coords_row

    b = rng.normal(size=(3, 4096))
    b[:, :8] = [[0, 0, 1, -1, 0, 0, 1e-9, 0], [1, -1, 0, 0, 0, 0, 1, 0.7], [0, 0, 0, 0, 1, -1, 0, -0.7]]  # poles, axes
    b /= np.linalg.norm(b, axis=0)
    b32 = np.ascontiguousarray(b, dtype=np.float32)
    worst_phi = worst_theta = 0.0
    for R in so3_exp(rng.normal(size=(6, 3))):
        R32 = R.astype(np.float32)
        phi, theta, cos = (np.empty(b.shape[1], np.float32) for _ in range(3))
        _coords_row(b32[0], b32[1], b32[2], 0, b.shape[1], *R32.ravel(), phi, theta, cos)
        d = R32.astype(np.float64) @ b32.astype(np.float64)  # the float32 inputs, exactly
        c = np.hypot(d[0], d[2])
        ref_phi = np.arctan2(d[0], d[2])
        dphi = np.abs(np.angle(np.exp(1j * (phi - ref_phi))))  # across the seam
        worst_phi = max(worst_phi, float((c * dphi).max()))
        worst_theta = max(worst_theta, float(np.abs(theta - np.arctan2(d[1], c)).max()))
        np.testing.assert_allclose(cos, c, atol=3e-7)
    px = 4096 / (2 * np.pi)
    assert worst_phi * px < 2.5e-4 and worst_theta * px < 2.5e-4, (worst_phi * px, worst_theta * px)
