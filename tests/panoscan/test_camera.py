from __future__ import annotations

import json

import numpy as np
import pytest

from panoscan.errors import PanoScanError, UnknownNameError
from panoscan.geometry import Camera

PRESETS = Camera.presets()


def _pixel_grid(cam: Camera) -> np.ndarray:
    ys, xs = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    return np.stack([xs, ys], axis=-1)


def test_presets_sizes_and_fov() -> None:
    sizes = {"dvxplorer": (640, 480), "davis346": (346, 260), "davis240": (240, 180), "gen4": (1280, 720),
             "dvs128": (128, 128)}
    assert set(PRESETS) == set(sizes)
    for name, (w, h) in sizes.items():
        cam = Camera.preset(name)
        assert (cam.width, cam.height) == (w, h)
        assert 0 < cam.cx < w and 0 < cam.cy < h
        assert 40 < cam.hfov_deg < 90 and 30 < cam.vfov_deg < 70
    assert 58 < Camera.preset("dvxplorer").hfov_deg < 70
    with pytest.raises(UnknownNameError, match="dvxplorer"):
        Camera.preset("dvxplorr")


def test_davis240_matches_ecd_calibration(shared_data) -> None:
    calib = next((shared_data / "events" / "ecd_rotation").glob("*/calib.txt"))
    fx, fy, cx, cy, *coeffs = (float(v) for v in calib.read_text().split())
    cam = Camera.preset("davis240")
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((fx, fy, cx, cy), abs=1e-9)
    assert cam.distortion == "radtan"
    assert cam.dist_coeffs == pytest.approx(tuple(coeffs), abs=1e-12)


@pytest.mark.parametrize("name", PRESETS)
def test_undistort_distort_round_trip_full_sensor(name: str) -> None:
    cam = Camera.preset(name)
    px = _pixel_grid(cam)
    xd = cam.pixel_to_normalized(px)
    xn = cam.undistort(xd)
    back = cam.normalized_to_pixel(cam.distort(xn))
    assert np.abs(back - px).max() < 1e-3
    # and the other way round: distort then undistort recovers the undistorted point
    xn2 = cam.undistort(cam.distort(xn))
    err_px = np.abs(xn2 - xn).max() * max(cam.fx, cam.fy)
    assert err_px < 1e-3
    # distortion really does something at the corners (so the test above is not trivial)
    assert np.abs(xn - xd).max() * cam.fx > 1.0


def test_distort_matches_opencv_radtan() -> None:
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    for name in ("dvxplorer", "davis346", "davis240", "dvs128"):
        cam = Camera.preset(name)
        pts = np.concatenate([rng.uniform(-0.6, 0.6, (200, 2)), np.ones((200, 1))], axis=1)
        img, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.array(cam.K),
                                   np.array(cam.dist_coeffs))
        ours = cam.normalized_to_pixel(cam.distort(pts[:, :2]))
        assert np.abs(img.reshape(-1, 2) - ours).max() < 1e-8, name


def test_distort_matches_opencv_fisheye() -> None:
    cv2 = pytest.importorskip("cv2")
    cam = Camera.preset("gen4")
    assert cam.distortion == "equidistant"
    rng = np.random.default_rng(2)
    pts = np.concatenate([rng.uniform(-0.7, 0.7, (200, 2)), np.ones((200, 1))], axis=1)
    img, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.array(cam.K),
                                       np.array(cam.dist_coeffs))
    ours = cam.normalized_to_pixel(cam.distort(pts[:, :2]))
    assert np.abs(img.reshape(-1, 2) - ours).max() < 1e-6


def test_undistort_matches_opencv() -> None:
    cv2 = pytest.importorskip("cv2")
    cam = Camera.preset("davis240")
    px = _pixel_grid(cam)[::7, ::7].reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    ref = cv2.undistortPoints(px, np.array(cam.K), np.array(cam.dist_coeffs), None, None, None, crit)
    ours = cam.undistort(cam.pixel_to_normalized(px.reshape(-1, 2)))
    assert np.abs(ref.reshape(-1, 2) - ours).max() * cam.fx < 1e-3


@pytest.mark.parametrize("name", PRESETS)
def test_project_unproject_round_trip(name: str) -> None:
    cam = Camera.preset(name)
    px = _pixel_grid(cam)[::5, ::5]
    b = cam.unproject(px)
    assert np.allclose(np.linalg.norm(b, axis=-1), 1.0)
    back, valid = cam.project(b * 3.0)  # any length
    assert valid.all()
    assert np.abs(back - px).max() < 1e-6


def test_project_validity() -> None:
    cam = Camera.pinhole(64, 48, 70.0)
    f = cam.fx
    pts = np.array([
        [0.0, 0.0, 1.0],  # centre
        [0.0, 0.0, -1.0],  # behind
        [(-0.5 - cam.cx) / f, 0.0, 1.0],  # left edge, inclusive
        [(63.5 - cam.cx) / f, 0.0, 1.0],  # right edge, exclusive
        [(63.4 - cam.cx) / f, 0.0, 1.0],
        [0.0, (47.5 - cam.cy) / f, 1.0],  # bottom edge, exclusive
        [0.0, 0.0, 0.0],
    ])
    px, valid = cam.project(pts)
    assert valid.tolist() == [True, False, True, False, True, False, False]
    assert px[0] == pytest.approx([cam.cx, cam.cy])


def test_pinhole() -> None:
    cam = Camera.pinhole(64, 48, 70.0)
    assert cam.hfov_deg == pytest.approx(70.0, abs=1e-9)
    assert cam.vfov_deg == pytest.approx(2 * np.degrees(np.arctan(24 / cam.fx)), abs=1e-9)
    assert (cam.cx, cam.cy) == (31.5, 23.5)
    assert cam.distortion == "none" and cam.dist_coeffs == ()


def test_bearings_cached_readonly_and_correct() -> None:
    cam = Camera.preset("dvs128")
    b = cam.bearings()
    assert b.shape == (128, 128, 3)
    assert b is cam.bearings()
    assert not b.flags.writeable
    assert np.allclose(np.linalg.norm(b, axis=-1), 1.0)
    # right is +x, down is +y
    assert b[64, 127, 0] > 0.3 and b[127, 64, 1] > 0.3 and b[0, 64, 1] < -0.3
    px, valid = cam.project(b)
    assert valid.all()
    assert np.abs(px - _pixel_grid(cam)).max() < 1e-6


def _pattern(d: np.ndarray) -> np.ndarray:
    """A smooth function of viewing direction (independent of any camera)."""
    x, y = d[..., 0] / d[..., 2], d[..., 1] / d[..., 2]
    return (np.sin(9 * x) * np.cos(7 * y) + 1.0).astype(np.float32)


@pytest.mark.parametrize("name", ["davis240", "gen4"])
def test_undistortion_maps_rectify_an_image(name: str) -> None:
    cv2 = pytest.importorskip("cv2")
    cam = Camera.preset(name)
    distorted_img = _pattern(cam.bearings())
    map_x, map_y = cam.undistortion_maps()
    assert map_x.dtype == np.float32 and map_x.shape == (cam.height, cam.width)
    rect = cv2.remap(distorted_img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    pin = Camera(cam.width, cam.height, cam.K)
    expected = _pattern(pin.bearings())
    inside = (rect >= 0)
    inside[:2], inside[-2:], inside[:, :2], inside[:, -2:] = False, False, False, False
    assert inside.mean() > 0.5
    assert np.abs(rect - expected)[inside].max() < 0.05
    # without rectification the images differ clearly
    assert np.abs(distorted_img - expected)[inside].max() > 0.3


def test_to_dict_round_trip_and_equality() -> None:
    for name in PRESETS:
        cam = Camera.preset(name)
        d = json.loads(json.dumps(cam.to_dict()))
        back = Camera.from_dict(d)
        assert back == cam and hash(back) == hash(cam)
        flat = Camera.from_dict({**d, "K": np.asarray(d["K"]).ravel(), "dist_coeffs": np.asarray(d["dist_coeffs"])})
        assert flat == cam
    assert Camera.preset("dvxplorer") != Camera.preset("davis346")


def test_camera_does_not_keep_callers_K() -> None:
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    cam = Camera(64, 48, K)
    K[0, 0] = 5.0
    assert cam.fx == 100.0
    with pytest.raises(ValueError):
        cam.K[0, 0] = 1.0


def test_validation_errors() -> None:
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    with pytest.raises(UnknownNameError, match="radtan"):
        Camera(64, 48, K, "radtann", (0, 0, 0, 0, 0))
    with pytest.raises(PanoScanError, match="needs 4 coefficients"):
        Camera(64, 48, K, "equidistant", (0.1, 0.0))
    with pytest.raises(PanoScanError, match="3 x 3"):
        Camera(64, 48, np.eye(2))
    with pytest.raises(PanoScanError, match="fx, fy > 0"):
        Camera(64, 48, np.diag([-1.0, 1.0, 1.0]))
    with pytest.raises(PanoScanError, match="positive integers"):
        Camera(0, 48, K)
    with pytest.raises(PanoScanError, match="lacks"):
        Camera.from_dict({"width": 3})
    assert Camera(64, 48, K, "radtan", (0.1, 0.0, 0.0, 0.0)).dist_coeffs == (0.1, 0.0, 0.0, 0.0, 0.0)


def test_folding_distortion_is_not_valid_beyond_its_monotonic_range() -> None:
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    cam = Camera(64, 48, K, "radtan", (-0.5, 0.0, 0.0, 0.0, 0.0))  # r_d = r - 0.5 r^3 folds at r = sqrt(2/3)
    assert cam.max_undistorted_radius() == pytest.approx(np.sqrt(2 / 3), abs=1e-3)
    # r = 2.0 maps to r_d = -2: it would land near the centre of the image if not rejected
    px, valid = cam.project(np.array([[0.1, 0.0, 1.0], [2.0, 0.0, 1.0]]))
    assert valid.tolist() == [True, False]


def test_with_size_scales_intrinsics() -> None:
    cam = Camera.preset("dvxplorer")
    half = cam.with_size(320, 240)
    assert half.fx == pytest.approx(cam.fx / 2)
    assert half.hfov_deg == pytest.approx(cam.hfov_deg, abs=1e-9)
