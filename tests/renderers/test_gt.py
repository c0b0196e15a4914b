from __future__ import annotations

import numpy as np
import pytest

from panoscan.errors import PanoScanError
from renderers.color import _colour, luminance_weights, rgb_to_luminance, srgb_decode, srgb_encode
from renderers.gt import area_resize, gt_luma
from renderers.panorama import Panorama

colour = _colour()


def test_luminance_weights_rec709():
    w = luminance_weights()
    np.testing.assert_allclose(w, (0.2126, 0.7152, 0.0722), atol=1e-4)
    rgb = np.array([[0.2, 0.5, 0.9], [1.0, 1.0, 1.0]], np.float32)
    space = colour.RGB_COLOURSPACES["sRGB"]
    ref = colour.RGB_luminance(rgb, space.primaries, space.whitepoint)
    np.testing.assert_allclose(rgb_to_luminance(rgb), ref, atol=3e-5)


def test_srgb_transfer_roundtrip_and_known_values():
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(srgb_decode(srgb_encode(x)), x, atol=1e-6)
    assert srgb_decode(np.array(0.5)) == pytest.approx(0.21404, abs=1e-5)
    assert srgb_encode(np.array(0.0031308 / 2)) == pytest.approx(12.92 * 0.0031308 / 2, rel=1e-5)


def test_area_resize_integer_factor_is_block_mean(rng):
    img = rng.random((8, 16)).astype(np.float32)
    out = area_resize(img, 4, 8)
    np.testing.assert_allclose(out[1, 2], img[2:4, 4:6].mean(), rtol=1e-6)
    rgb = rng.random((9, 18, 3)).astype(np.float32)
    assert area_resize(rgb, 4, 8).shape == (4, 8, 3)
    np.testing.assert_allclose(area_resize(rgb, 4, 8).mean(axis=(0, 1)), rgb.mean(axis=(0, 1)), rtol=0.05)
    before = img.copy()
    area_resize(img, 8, 16)[0, 0] = 99
    np.testing.assert_array_equal(img, before)


def test_gt_luma_constant_and_clipping():
    const = np.full((64, 128), 0.25, np.float32)
    g = gt_luma(const, 32, 64)
    assert g.shape == (32, 64) and g.dtype == np.float32
    np.testing.assert_allclose(g, colour.cctf_encoding(0.25, "sRGB"), atol=1e-6)
    np.testing.assert_allclose(gt_luma(const, 32, 64, y_white=0.5), colour.cctf_encoding(0.5, "sRGB"), atol=1e-6)
    np.testing.assert_allclose(gt_luma(const * 10, 32, 64), 1.0)
    pano = Panorama(id="p", luminance=const * 4, sha256="0", y_white=2.0)
    np.testing.assert_allclose(gt_luma(pano, 32, 64), colour.cctf_encoding(0.5, "sRGB"), atol=1e-6)
    with pytest.raises(PanoScanError, match="y_white"):
        gt_luma(const, 32, 64, y_white=0.0)


def test_gt_luma_area_before_oetf():
    # Averaging must happen in linear light: a 0/1 checkerboard is 0.5 linear, not OETF(0)/OETF(1) mean.
    board = (np.indices((64, 128)).sum(axis=0) % 2).astype(np.float32)
    np.testing.assert_allclose(gt_luma(board, 32, 64), colour.cctf_encoding(0.5, "sRGB"), atol=1e-6)


def test_gt_coverage_matches_geometry():
    from panoscan.geometry import Camera, coverage_mask, so3_exp
    from renderers.gt import gt_coverage

    cam = Camera.pinhole(32, 24, 60.0)
    R = so3_exp(np.array([[0.0, y, 0.0] for y in np.linspace(0, 1.0, 20)]))
    mask = gt_coverage(cam, R, 32, 64)
    assert mask.dtype == np.uint8 and mask.shape == (32, 64)
    np.testing.assert_array_equal(mask, coverage_mask(cam, R, 32, 64))
    assert mask[16, 32] == 1 and mask[16, 0] == 0  # forward seen, backward not
