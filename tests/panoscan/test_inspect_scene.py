"""`panoscan inspect`'s contact sheets at small sizes: net-polarity colours, labels that fit their tiles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from panoscan.events import EVENT_DTYPE
from panoscan.format import SceneWriter
from panoscan.geometry import Camera, rotvec_to_quat

W, H = 40, 30  # the sensor
PANO_H = 64  # a tiny panorama (GT 64 x 128)


def tiny_scene(path: Path, rng: np.random.Generator, *, n: int = 3000) -> Path:
    """A complete scene: events (left third of the sensor positive, right third negative, the middle
    mixed), a slow yaw, calibration, a 64 x 128 GT with its mask, and two stored frames."""
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, 200_000, n))
    ev["x"], ev["y"] = rng.integers(0, W, n), rng.integers(0, H, n)
    third = ev["x"] * 3 // W
    ev["p"] = np.where(third == 0, 1, np.where(third == 2, -1, rng.choice([-1, 1], n)))
    t_us = np.arange(0, 200_001, 1000, dtype=np.int64)
    q = rotvec_to_quat(np.stack([np.zeros(len(t_us)), 0.5 * t_us * 1e-6, np.zeros(len(t_us))], axis=1))
    luma = np.tile(np.linspace(0.1, 0.9, 2 * PANO_H, dtype=np.float32), (PANO_H, 1))
    mask = np.zeros((PANO_H, 2 * PANO_H), np.uint8)
    mask[PANO_H // 4: 3 * PANO_H // 4, : PANO_H] = 1
    with SceneWriter(path, width=W, height=H) as w:
        w.write_events(ev)
        w.write_trajectory(t_us, q)
        w.write_calibration(Camera.pinhole(W, H, 60.0))
        w.write_gt(luma, mask)
        w.append_frames(rng.uniform(0.1, 1.0, (2, H, W)).astype(np.float32), np.array([0, 100_000], np.int64))
        w.set_attrs(scene_id="tiny_scene_with_a_long_identifier_0001", split="test", seed=0, content="scene",
                    sensor="custom", scan="yaw-sweep", renderer="none",
                    source={"kind": "synthetic", "id": "gradient", "sha256": "0" * 64},
                    simulator={"preset": "clean"})
    return path


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def _text_columns(band: np.ndarray, level: int = 120) -> np.ndarray:
    """Columns of a label band (BGR or grey) holding bright text pixels."""
    grey = band if band.ndim == 2 else band.max(axis=2)
    return np.flatnonzero((grey > level).any(axis=0))


# ------------------------------------------------------------------------------------------ net polarity
def test_net_polarity_is_blue_white_red_with_zero_white():
    from panoscan.errors import PanoScanError
    from panoscan.pipeline.inspect_scene import net_polarity_image

    pos = np.array([[3, 0, 2, 0, 1]])
    neg = np.array([[0, 3, 2, 0, 0]])
    img, scale = net_polarity_image(pos, neg)  # BGR
    assert scale == 3 and img.dtype == np.uint8 and img.shape == (1, 5, 3)
    assert img[0, 0].tolist() == [0, 0, 255]  # net +3: red
    assert img[0, 1].tolist() == [255, 0, 0]  # net -3: blue
    assert img[0, 2].tolist() == img[0, 3].tolist() == [255, 255, 255]  # as many of each sign, none: white
    b, g, r = (int(v) for v in img[0, 4])  # net +1 of 3: a light red
    assert r == 255 and b == g and 150 < g < 200
    with pytest.raises(PanoScanError, match=r"pos and neg must be 2-D of one shape, got \(1, 5\) and \(5,\)"):
        net_polarity_image(pos, neg[0])


def test_scene_sheet_shows_net_polarity_not_magenta(tmp_path, rng, capsys):
    import json

    import cv2

    from panoscan.cli import main

    scene = tiny_scene(tmp_path / "tiny.h5", rng)
    out = tmp_path / "sheet.png"
    assert main(["inspect", str(scene), "--out", str(out), "--json"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert facts["panels"] == ["gt_luma", "gt_mask", "sphere_events", "sensor_events", "event_rate", "frames",
                               "trajectory"]
    img = cv2.imread(str(out)).astype(int)
    # the sensor panel's rows: the 4-px dark gap between its two halves (columns 510..513 of 1024), where
    # the label bars (dark across the whole width) are not
    gap = (img[:, 510:514] == 30).all(axis=(1, 2)) & (img[:, 600] != 30).any(axis=1)
    pol = img[gap, 514:]  # the polarity half: red left, mixed middle, blue right (tiny_scene)
    assert pol.shape[0] > 100, pol.shape
    b, g, r = pol[..., 0], pol[..., 1], pol[..., 2]
    assert not (np.minimum(r, b) - g > 40).any()  # no red + blue overlay (magenta): g follows the paler one
    assert ((r > 200) & (g < 120) & (b < 120)).sum() > 10  # saturated red (net positive)
    assert ((b > 200) & (g < 120) & (r < 120)).sum() > 10  # saturated blue (net negative)
    assert (pol.min(axis=2) > 250).sum() > 10  # white: zero net polarity


# ----------------------------------------------------------------------------------------- labels fit
LONG = "tiny_scene_with_a_long_identifier_0001  GT luma 64x128  split test (and a long tail of words)"


def test_fit_text_shrinks_then_cuts_and_checks_its_input():
    import cv2

    from panoscan.errors import PanoScanError
    from panoscan.pipeline.contact_sheet import MIN_FONT_SCALE, fit_text

    assert fit_text("short", 400, 0.5) == ("short", 0.5)
    text, scale = fit_text("a label a little too wide", 150, 0.5)
    assert text == "a label a little too wide" and MIN_FONT_SCALE <= scale < 0.5
    text, scale = fit_text(LONG, 128, 0.5)
    assert text.endswith("...") and LONG.startswith(text[:-3].rstrip()) and scale == MIN_FONT_SCALE
    assert cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= 128 - 2 * 4
    for bad, match in (({"width": 0}, "width must be >= 1 pixel, got 0"), ({"pad": -1}, "pad must be >= 0, got -1"),
                       ({"scale": 0.1}, "need 0 < min_scale <= scale, got min_scale=0.3, scale=0.1")):
        kw = {"width": 128, "scale": 0.5, **bad}
        with pytest.raises(PanoScanError, match=match):
            fit_text(LONG, kw.pop("width"), kw.pop("scale"), **kw)


@pytest.mark.parametrize("width", [96, 128, 256])
def test_scene_sheet_labels_stay_inside_small_tiles(width):
    from panoscan.pipeline.inspect_scene import _label

    img = _label(np.zeros((20, width), np.uint8), LONG)
    bar = img[: img.shape[0] - 20]
    cols = _text_columns(bar)
    assert cols.size and cols.max() < width - 4, (cols.max(), width)  # ends before the edge: not clipped
    assert bar.shape[0] < 26  # the bar shrinks with the font


def test_source_grid_labels_stay_inside_64_row_tiles():
    """`panoscan inspect --source ... --height 64`: 128-pixel tiles, each label inside its own tile."""
    from panoscan.pipeline.contact_sheet import make_grid

    tiles = [np.zeros((64, 128)) for _ in range(3)]
    labels = [f"{i}: procedural-indoor-{i:02d}0123456789abcdef (indoor)" for i in range(3)]
    gap = 4
    sheet = make_grid(tiles, labels, cols=3, tile_width=128, gap=gap)
    for c in range(3):
        x = gap + c * (128 + gap)
        cols = _text_columns(sheet[gap:gap + 14, x:x + 128], level=200)
        assert cols.size and cols.max() < 128 - 4, (c, cols.max())  # ends before the edge: not clipped
        assert not (sheet[gap:gap + 14, x + 128:x + 128 + gap] > 200).any()  # nothing drawn in the gap


def test_trajectory_bands_keep_their_lowest_tick_label_whole():
    from panoscan.pipeline.inspect_scene import _plot, _plot_bands

    t = np.linspace(0.0, 1.0, 200)
    series = {"yaw": np.linspace(0, 90, 200), "pitch": np.sin(t), "roll": np.cos(t)}
    img = _plot_bands(t, series, 400, 260)
    assert img.shape[0] <= 260  # no resampling: the bands are drawn as is
    part_h = (img.shape[0] + 2 * 24) // 3  # three plots, the upper two without 24 of their 30 axis rows
    top = _plot(t, {"yaw": series["yaw"]}, 400, part_h)
    frame = part_h - 30  # the first band's frame ends here; its lowest tick label is drawn just below
    assert np.array_equal(img[:frame + 6, :60], top[:frame + 6, :60])  # that label's rows are the first band's
