from __future__ import annotations

import hashlib

import cv2
import numpy as np
import OpenEXR
import pytest

from panoscan import registry
from panoscan.errors import PanoScanError, UnknownNameError
from renderers.color import rgb_to_luminance, srgb_decode
from renderers.sources import FolderSource, open_source, read_panorama


def _write_exr(path, arrays):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, arrays) as f:
        f.write(str(path))


@pytest.fixture
def linear_rgb(rng):
    return (rng.random((64, 128, 3)) * 4.0).astype(np.float32)


def test_png_8bit_decoded_with_srgb_eotf(tmp_path, rng):
    rgb8 = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), rgb8[..., ::-1])
    pano = read_panorama(path)
    expect = rgb_to_luminance(srgb_decode(rgb8 / 255.0))
    assert pano.luminance.shape == (64, 128) and pano.luminance.dtype == np.float32
    np.testing.assert_allclose(pano.luminance, expect, atol=1e-5)
    np.testing.assert_allclose(pano.rgb, srgb_decode(rgb8 / 255.0), atol=1e-6)
    assert pano.y_white == 1.0
    assert pano.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert pano.id == "a" and pano.meta["encoding"] == "srgb-8bit"


def test_png_16bit_honoured(tmp_path):
    # A smooth ramp that 8 bits cannot represent: 16-bit values must survive.
    ramp = np.linspace(0, 65535, 128).round().astype(np.uint16)
    img = np.repeat(ramp[None, :], 64, axis=0)
    path = tmp_path / "ramp16.png"
    cv2.imwrite(str(path), img)
    pano = read_panorama(path)
    assert pano.rgb is None
    np.testing.assert_allclose(pano.luminance[0], srgb_decode(ramp / 65535.0), atol=1e-6)
    assert len(np.unique(pano.luminance[0])) == 128
    assert pano.meta["encoding"] == "srgb-16bit"


def test_hdr_linear_and_white_percentile(tmp_path, linear_rgb):
    path = tmp_path / "h.hdr"
    assert cv2.imwrite(str(path), linear_rgb[..., ::-1].copy())
    pano = read_panorama(path)
    # RGBE keeps ~1 % precision
    np.testing.assert_allclose(pano.rgb, linear_rgb, rtol=0.02, atol=0.02)
    assert pano.y_white == pytest.approx(np.percentile(pano.luminance, 99.0))
    assert pano.meta["hdr"] is True


def test_exr_rgb_and_separate_channels(tmp_path, linear_rgb):
    p1 = tmp_path / "rgb.exr"
    _write_exr(p1, {"RGB": linear_rgb})
    pano = read_panorama(p1)
    np.testing.assert_allclose(pano.rgb, linear_rgb, atol=1e-6)
    np.testing.assert_allclose(pano.luminance, rgb_to_luminance(linear_rgb), atol=1e-5)
    p2 = tmp_path / "half.exr"
    _write_exr(p2, {c: linear_rgb[..., i].astype(np.float16) for i, c in enumerate("RGB")})
    pano2 = read_panorama(p2)
    np.testing.assert_allclose(pano2.rgb, linear_rgb, rtol=2e-3, atol=2e-3)
    p3 = tmp_path / "y.exr"
    _write_exr(p3, {"Y": np.ascontiguousarray(linear_rgb[..., 1])})
    pano3 = read_panorama(p3)
    assert pano3.rgb is None
    np.testing.assert_allclose(pano3.luminance, linear_rgb[..., 1])


def test_bad_files_one_line_errors(tmp_path, linear_rgb):
    wide = tmp_path / "wide.png"
    cv2.imwrite(str(wide), np.zeros((40, 120, 3), np.uint8))
    with pytest.raises(PanoScanError, match=r"wide\.png: not a 2:1.*120x40") as err:
        read_panorama(wide)
    assert "\n" not in str(err.value)
    nan = linear_rgb.copy()
    nan[3, 5, 1] = np.nan
    nan[4, 5, 1] = np.inf
    p = tmp_path / "nan.exr"
    _write_exr(p, {"RGB": nan})
    with pytest.raises(PanoScanError, match=r"nan\.exr: 2 pixel value\(s\) are NaN or Inf"):
        read_panorama(p)
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"not a jpeg")
    with pytest.raises(PanoScanError, match=r"junk\.jpg: cannot decode"):
        read_panorama(junk)
    junk_exr = tmp_path / "junk.exr"
    junk_exr.write_bytes(b"not an exr")
    with pytest.raises(PanoScanError, match=r"junk\.exr: cannot decode as OpenEXR"):
        read_panorama(junk_exr)


def test_off_by_one_accepted_and_made_exact(tmp_path):
    p = tmp_path / "odd.png"
    cv2.imwrite(str(p), np.full((64, 129, 3), 128, np.uint8))
    pano = read_panorama(p)
    assert pano.shape == (64, 128)
    np.testing.assert_allclose(pano.luminance, srgb_decode(np.array(128 / 255.0)), atol=1e-5)


def test_large_image_area_reduced(tmp_path):
    # A 1-px checkerboard must become flat grey when halved (area average), not aliased.
    img = ((np.indices((64, 128)).sum(axis=0) % 2) * 255).astype(np.uint8)
    p = tmp_path / "checker.png"
    cv2.imwrite(str(p), img)
    pano = read_panorama(p, max_width=64)
    assert pano.shape == (32, 64)
    np.testing.assert_allclose(pano.luminance, 0.5, atol=1e-5)
    assert pano.meta["original_size"] == [64, 128]


def test_folder_source_skip_bad_and_errors(tmp_path, linear_rgb):
    cv2.imwrite(str(tmp_path / "b_good.png"), np.zeros((64, 128, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a_bad.png"), np.zeros((64, 192, 3), np.uint8))
    _write_exr(tmp_path / "c_good.exr", {"RGB": linear_rgb})
    (tmp_path / "notes.txt").write_text("ignored")
    strict = FolderSource(tmp_path)
    assert len(strict) == 3
    with pytest.raises(PanoScanError, match="a_bad.png"):
        strict.panorama(0, 0)
    src = FolderSource(str(tmp_path), skip_bad=True)
    assert len(src) == 2
    assert [p for p, _ in src.skipped] == [str(tmp_path / "a_bad.png")]
    assert src.panorama(0, 7).id == "b_good"
    assert src.panorama(1, 0).id == "c_good"
    assert src.panorama(2, 0).id == "b_good"  # index wraps
    assert src.config.skip_bad is True
    with pytest.raises(PanoScanError, match="does not exist"):
        FolderSource(tmp_path / "nope")
    with pytest.raises(PanoScanError, match="max_width"):
        FolderSource(tmp_path, max_width=0)


def test_open_source_and_registry(tmp_path):
    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((64, 128, 3), np.uint8))
    src = open_source(f"folder:{tmp_path}", max_width=64)
    assert isinstance(src, FolderSource) and src.config.max_width == 64
    assert src.panorama(0, 0).shape == (32, 64)
    assert registry.get("scenes", "folder") is FolderSource
    with pytest.raises(UnknownNameError, match="folder"):
        open_source("foldr:/x")
    with pytest.raises(PanoScanError):
        open_source("folder")


def test_shared_panoramas_all_load(shared_data):
    folder = shared_data / "panoramas"
    src = FolderSource(folder, max_width=1024)
    assert len(src) >= 18
    kinds = set()
    for i in range(len(src)):
        pano = src.panorama(i, 0)
        h, w = pano.shape
        assert w == 2 * h and w <= 1024
        assert np.isfinite(pano.luminance).all() and pano.luminance.min() >= 0
        assert pano.rgb is not None and pano.rgb.shape == (h, w, 3)
        if pano.meta["hdr"]:
            assert pano.y_white > 0 and (pano.luminance > pano.y_white).mean() == pytest.approx(0.01, abs=0.01)
        else:
            assert pano.y_white == 1.0 and pano.luminance.max() <= 1.0
        kinds.add(pano.meta["format"])
    assert {"hdr", "png", "jpg"} <= kinds
