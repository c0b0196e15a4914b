from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

import renderers
from panoscan.errors import MissingDependencyError, PanoScanError
from panoscan.geometry import Camera, so3_exp
from renderers.mitsuba_render import MitsubaRenderer, mitsuba_envmap_layout
from renderers.remap import RemapRenderer

pytestmark = pytest.mark.mitsuba
pytest.importorskip("mitsuba")

_spec = importlib.util.spec_from_file_location("_remap_tests", Path(__file__).with_name("test_remap.py"))
_rt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_rt)


def psnr(a, b, peak):
    return 10 * np.log10(peak ** 2 / np.mean((np.asarray(a, np.float64) - b) ** 2))


@pytest.fixture(scope="module")
def rotations():
    return so3_exp(_rt.ROTVECS)


def test_registry_and_requires():
    r = renderers.create("mitsuba", spp=2)
    assert isinstance(r, MitsubaRenderer) and r.config.spp == 2 and r.requires == ("mitsuba",)
    with pytest.raises(PanoScanError, match="spp"):
        MitsubaRenderer(spp=0)


def test_missing_mitsuba_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mitsuba", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'panoscan\[mitsuba\]'"):
        MitsubaRenderer().render(np.ones((8, 16), np.float32), Camera.pinhole(8, 6, 60.0), np.eye(3)[None])


def test_envmap_layout_rows():
    pano = np.arange(4 * 8, dtype=np.float32).reshape(4, 8)
    lay = mitsuba_envmap_layout(pano)
    assert lay.shape == (9, 8)
    np.testing.assert_array_equal(lay[1::2], pano)
    np.testing.assert_allclose(lay[2], 0.5 * (pano[0] + pano[1]))
    np.testing.assert_allclose(lay[0], 0.5 * (pano[0] + np.roll(pano[0], 4)))  # the pole


@pytest.mark.parametrize("texture", ["sphere", "blurred-noise"])
def test_agrees_with_remap(rotations, texture):
    # "sphere": plane waves of 10-40 cycles per radian, smooth everywhere; "blurred-noise": pixel noise
    # blurred by 3 px, whose streaks at the poles are the hardest case for both renderers.
    if texture == "sphere":
        pano, _ = _rt.sphere_texture(256, seed=1, n=48, freq=(10.0, 40.0))
    else:
        from scipy.ndimage import gaussian_filter

        noise = np.random.default_rng(0).random((256, 512))
        pano = gaussian_filter(noise, 3.0, mode=["nearest", "wrap"]).astype(np.float32)
    r_ref = MitsubaRenderer(spp=32)
    r_fast = RemapRenderer()
    for cam in (Camera.pinhole(64, 48, 70.0), Camera.preset("davis346").with_size(64, 48)):
        a = r_fast.render(pano, cam, rotations)
        b = r_ref.render(pano, cam, rotations)
        assert b.shape == a.shape and b.dtype == np.float32
        scores = [psnr(x, y, np.ptp(pano)) for x, y in zip(a, b)]
        assert min(scores) >= 35.0, scores


def test_markers_at_predicted_pixels(rotations):
    cam = Camera.preset("davis346").with_size(64, 48)
    R = rotations[[0, 2, 3, 5]]
    views = _rt.marker_views(cam, R, 256, sigma_deg=1.8)
    r = MitsubaRenderer(spp=64)
    errs = []
    for (pano, px), Ri in zip(views, R):
        frame = r.render(pano, cam, Ri[None])[0]
        for p in px:
            errs.append(np.linalg.norm(_rt.centroid(frame, p, 5) - p))
    assert max(errs) < 0.5, errs


def test_deterministic(rotations):
    pano, _ = _rt.sphere_texture(64, seed=2)
    cam = Camera.pinhole(32, 24, 60.0)
    a = MitsubaRenderer(spp=2).render(pano, cam, rotations[:2])
    b = MitsubaRenderer(spp=2).render(pano, cam, rotations[:2])
    np.testing.assert_array_equal(a, b)
    c = MitsubaRenderer(spp=2).render(pano, cam, rotations[1:2])
    np.testing.assert_array_equal(a[1], c[0])
    buf = np.zeros((2, 24, 32), np.float32)
    assert MitsubaRenderer(spp=2).render(pano, cam, rotations[:2], out=buf) is buf
    np.testing.assert_array_equal(buf, a)
    with pytest.raises(PanoScanError, match="out must be"):
        MitsubaRenderer(spp=2).render(pano, cam, rotations[:2], out=buf[:1])
