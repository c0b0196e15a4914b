"""Procedural Mitsuba worlds: sensor mapping, determinism, families, the inspect contact sheet."""

from __future__ import annotations

import json

import numpy as np
import pytest

from panoscan.errors import PanoScanError

mi = pytest.importorskip("mitsuba")

from renderers.procedural import FAMILIES, ProceduralConfig, ProceduralSource  # noqa: E402
from renderers.procedural.geometry import Material, World  # noqa: E402
from renderers.procedural.sensor import direction_to_pixel, equirect_direction  # noqa: E402

pytestmark = pytest.mark.mitsuba

H = 64
SPP = 2


@pytest.fixture(scope="module")
def source() -> ProceduralSource:
    return ProceduralSource(height=H, spp=SPP, max_depth=3)


@pytest.fixture(scope="module")
def panos(source: ProceduralSource) -> dict:
    return {f: source.panorama(0, 11, family=f) for f in FAMILIES}


def test_numpy_mapping_round_trip() -> None:
    u = np.array([0.5, 64.0, 100.25, 127.5])
    v = np.array([0.5, 32.0, 10.0, 63.5])
    uu, vv = direction_to_pixel(equirect_direction(u, v, 64, 128), 64, 128)
    np.testing.assert_allclose(uu, u, atol=1e-9)
    np.testing.assert_allclose(vv, v, atol=1e-9)
    # phi = 0 is the centre column, +z forward; theta positive down (+y)
    np.testing.assert_allclose(equirect_direction(np.array(64.0), np.array(32.0), 64, 128), [0, 0, 1], atol=1e-12)
    assert equirect_direction(np.array(64.0), np.array(48.0), 64, 128)[1] > 0


def _marker_world(dirs: list[np.ndarray], dist: float, radius: float) -> World:
    w = World(family="test", camera=(0.0, 0.0, 0.0))
    m = w.material("marker", Material("emitter", radiance=(50.0, 50.0, 50.0)))
    for d in dirs:
        p_g = np.diag([1.0, -1.0, -1.0]) @ (d * dist)  # our frame -> G frame (Rx(180) is its own inverse)
        m.blob(p_g, (radius, radius, radius), np.random.default_rng(0), subdiv=2, bumps=0.0)
    return w


def test_sensor_marker_lands_where_the_mapping_predicts() -> None:
    from renderers.procedural.render import render_world

    height = 128
    angles = [(40.0, -10.0), (-120.0, 30.0), (170.0, 5.0)]
    dirs = []
    for phi, theta in angles:
        p, t = np.deg2rad(phi), np.deg2rad(theta)
        dirs.append(np.array([np.cos(t) * np.sin(p), np.sin(t), np.cos(t) * np.cos(p)]))
    w = _marker_world(dirs, 10.0, 0.25)
    rgb, _ = render_world(w, height=height, spp=16, max_depth=2, seed=1)
    y = rgb.mean(axis=2)
    assert y.max() > 1.0
    for d in dirs:
        u, v = direction_to_pixel(d, height, 2 * height)
        i0, j0 = int(v), int(u)
        win = y[max(i0 - 6, 0):i0 + 7, max(j0 - 6, 0):j0 + 7]
        ii, jj = np.nonzero(win > 0.05 * y.max())
        assert len(ii) > 0, f"no marker near {(u, v)}"
        wts = win[ii, jj]
        ci = np.sum((ii + max(i0 - 6, 0) + 0.5) * wts) / wts.sum()
        cj = np.sum((jj + max(j0 - 6, 0) + 0.5) * wts) / wts.sum()
        assert abs(ci - v) < 1.0 and abs(cj - u) < 1.0, (ci, cj, v, u)
    # nothing elsewhere: the markers are the only light
    assert np.count_nonzero(y > 0.05 * y.max()) < 3 * 40


def test_each_family_renders(panos: dict) -> None:
    for family, p in panos.items():
        assert p.id.startswith(f"procedural-{family}-") and len(p.id) == len(f"procedural-{family}-") + 8
        assert p.luminance.shape == (H, 2 * H) and p.luminance.dtype == np.float32
        assert p.rgb is not None and p.rgb.shape == (H, 2 * H, 3) and p.rgb.dtype == np.float32
        assert np.isfinite(p.rgb).all() and (p.luminance >= 0).all()
        assert p.y_white > 0 and np.isfinite(p.y_white)
        assert np.mean(p.luminance > 0) > 0.5, f"{family}: mostly black"
        assert len(p.sha256) == 64 and p.meta["family"] == family
        json.dumps(p.meta)  # JSON-able
        assert p.meta["params"]["sky"]["sun_elevation_deg"] >= 10
    assert len({p.sha256 for p in panos.values()}) == len(panos)


def test_outdoor_sky_is_up(panos: dict) -> None:
    for family in ("street", "park"):
        y = panos[family].luminance
        # the top rows see sky (bright and bluish), the bottom rows the ground
        rgb = panos[family].rgb
        assert rgb[:4, :, 2].mean() > rgb[:4, :, 0].mean()
        assert y[:3].mean() > 0 and y[-3:].mean() > 0


def test_deterministic(source: ProceduralSource, panos: dict) -> None:
    again = source.panorama(0, 11, family="street")
    assert again.id == panos["street"].id and again.sha256 == panos["street"].sha256
    assert np.array_equal(again.rgb, panos["street"].rgb)


def test_render_uses_the_worker_thread_budget_with_identical_pixels(source: ProceduralSource, panos: dict) -> None:
    import drjit as dr
    import numba

    before = (numba.get_num_threads(), dr.thread_count())
    try:
        dr.set_thread_count(2)
        numba.set_num_threads(1)  # what panoscan.pipeline.execution.limit_threads gives a one-thread worker
        one = source.panorama(0, 11, family="street")
        assert dr.thread_count() == 1  # Dr.Jit follows it instead of one thread per core
    finally:
        numba.set_num_threads(before[0])
        dr.set_thread_count(before[1])
    assert np.array_equal(one.rgb, panos["street"].rgb)


def test_different_seeds_differ(source: ProceduralSource, panos: dict) -> None:
    other = source.panorama(0, 12, family="street")
    assert other.id != panos["street"].id
    assert np.abs(other.luminance - panos["street"].luminance).mean() > 1e-3 * panos["street"].y_white
    # the layout does not depend on the resolution; the texture detail does not move anything
    a = ProceduralSource(height=64).world(3, 5).params
    b = ProceduralSource(height=512).world(3, 5).params
    assert a == b
    assert ProceduralSource().world(3, 6).params != a


def test_config_and_registry() -> None:
    from panoscan import registry

    assert registry.get("scenes", "procedural") is ProceduralSource
    with pytest.raises(PanoScanError, match="height"):
        ProceduralConfig(height=5)
    with pytest.raises(PanoScanError, match="families"):
        ProceduralConfig(families=(0.0, 0.0, 0.0))
    src = ProceduralSource(ProceduralConfig(height=32), spp="3")
    assert src.config.height == 32 and src.config.spp == 3
    assert len(src) > 10 ** 6
    with pytest.raises(PanoScanError, match="family"):
        src.world(0, 0, family="moon")
    # the family weights are honoured
    only_rooms = ProceduralSource(families=(0.0, 0.0, 1.0))
    assert {only_rooms.world(i, 0).family for i in range(5)} == {"room"}


def test_cli_inspect_writes_contact_sheet(tmp_path) -> None:
    import cv2

    from panoscan.cli import main

    out = tmp_path / "sheet.png"
    rc = main(["inspect", "--source", "procedural", "--n", "2", "--height", "32", "--spp", "1", "--cols", "2",
               "--out", str(out), "--quiet"])
    assert rc == 0 and out.exists()
    img = cv2.imread(str(out))
    assert img.shape == (32 + 2 * 4, 2 * 64 + 3 * 4, 3)
    assert img[4:36, 4:68].std() > 1.0  # a real picture, not a flat tile


def test_cli_inspect_missing_scene_file_is_one_line(tmp_path, capsys) -> None:
    from panoscan.cli import main

    rc = main(["inspect", str(tmp_path / "scene.h5")])
    assert rc == 1
    err = capsys.readouterr().err
    assert "scene.h5" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_make_grid_layout() -> None:
    from panoscan.pipeline.contact_sheet import make_grid

    imgs = [np.full((10, 20, 3), k / 4, np.float32) for k in range(5)]
    sheet = make_grid(imgs, [f"#{k}" for k in range(5)], cols=3, gap=2)
    assert sheet.dtype == np.uint8 and sheet.shape == (2 * 10 + 3 * 2, 3 * 20 + 4 * 2, 3)
    with pytest.raises(PanoScanError):
        make_grid(imgs, ["a"], cols=2)


def test_baked_sky_matches_sunsky_and_sun_is_analytic() -> None:
    from renderers.procedural.lighting import SKY_TO_WORLD, _eval_emitter, bake_sunsky
    from renderers.procedural.render import import_mitsuba

    m, _ = import_mitsuba()
    w = ProceduralSource(height=64).world(0, 11, family="street")
    sky = bake_sunsky(m, w.sky, w.sun_direction(), height=128)
    assert sky.envmap.shape == (128, 256, 3) and np.isfinite(sky.envmap).all()
    env = m.load_dict({"type": "envmap", "bitmap": m.Bitmap(sky.envmap)})
    ref = m.load_dict({"type": "sunsky", "sun_direction": list(sky.sun_direction), "turbidity": w.sky["turbidity"],
                       "albedo": w.sky["ground_albedo"], "sun_scale": 0.0,
                       "to_world": m.ScalarTransform4f(SKY_TO_WORLD)})
    d = np.random.default_rng(0).normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 1] < -0.2]  # above the horizon (world y is down)
    a, b = _eval_emitter(m, env, d), _eval_emitter(m, ref, d)
    assert b.min() > 0 and np.abs(a - b).max() < 0.05 * b.max()
    # the sun: towards the world's sun, white-ish and much stronger than the sky; the disc radiance is
    # the irradiance over the disc's solid angle
    np.testing.assert_allclose(sky.sun_direction, w.sun_direction() / np.linalg.norm(w.sun_direction()), atol=1e-9)
    e, L = np.array(sky.sun_irradiance), np.array(sky.sun_radiance)
    assert e.min() > 0 and e.sum() > 3 * np.pi * sky.envmap.mean(axis=(0, 1)).sum()
    omega = 2 * np.pi * (1 - sky.cos_aperture)
    np.testing.assert_allclose(L * omega, e, rtol=1e-6)


def _two_planes(h: int, w: int) -> dict:
    """Guides of a wall (left half, normal +x) and a floor (right half, normal +y) at distance ~5."""
    n = np.zeros((h, w, 3), np.float32)
    n[:, : w // 2, 0] = 1.0
    n[:, w // 2:, 1] = 1.0
    p = np.zeros((h, w, 3), np.float32)
    p[:, : w // 2, 0] = 5.0
    p[:, w // 2:, 1] = 5.0
    return {"normal": n, "position": p, "albedo": np.full((h, w, 3), 0.5, np.float32),
            "valid": np.ones((h, w), bool)}


def test_atrous_removes_noise_but_keeps_geometric_edges() -> None:
    from renderers.procedural.denoise import atrous, luminance_variance

    h, w = 48, 96
    g = _two_planes(h, w)
    truth = np.zeros((h, w, 3), np.float32)
    truth[:, : w // 2] = 1.0
    truth[:, w // 2:] = 0.2
    rng = np.random.default_rng(3)
    a = truth * rng.gamma(2.0, 0.5, (h, w, 1)).astype(np.float32)  # two noisy half estimates, mean = truth
    b = truth * rng.gamma(2.0, 0.5, (h, w, 1)).astype(np.float32)
    noisy = 0.5 * (a + b)
    var = luminance_variance(a, b, g["valid"])
    out = atrous(noisy, var, g["normal"], g["position"], g["albedo"], g["valid"])
    assert np.mean((out - truth) ** 2) < 0.05 * np.mean((noisy - truth) ** 2)
    # nothing leaks across the wall/floor edge
    np.testing.assert_allclose(out[:, w // 2 - 1].mean(), 1.0, rtol=0.15)
    np.testing.assert_allclose(out[:, w // 2].mean(), 0.2, rtol=0.15)
    assert np.array_equal(noisy, 0.5 * (a + b))  # inputs untouched


def test_upsample_follows_the_full_resolution_guides() -> None:
    from renderers.procedural.denoise import upsample

    lo_g, hi_g = _two_planes(16, 32), _two_planes(64, 128)
    lo = np.zeros((16, 32, 3), np.float32)
    lo[:, :16] = 1.0
    lo[:, 16:] = 0.2
    up = upsample(lo, lo_g["normal"], lo_g["position"], lo_g["albedo"], lo_g["valid"], hi_g["normal"],
                  hi_g["position"], hi_g["albedo"], hi_g["valid"])
    assert up.shape == (64, 128, 3)
    # bilinear interpolation would blend at the edge; the guided upsampling keeps both sides exact
    np.testing.assert_allclose(up[:, :64], 1.0, atol=1e-5)
    np.testing.assert_allclose(up[:, 64:], 0.2, atol=1e-5)


def test_filtered_render_is_closer_to_the_reference_than_the_raw_one() -> None:
    from renderers.procedural.render import render_world

    w = ProceduralSource(height=64).world(0, 11, family="street")
    kw = {"height": 64, "max_depth": 3}
    ref = render_world(w, spp=128, seed=1, lighting_scale=1, denoise=False, **kw)[0]
    raw = render_world(w, spp=4, seed=2, lighting_scale=1, denoise=False, **kw)[0]
    t: dict = {}
    ours = render_world(w, spp=4, lighting_spp=4, seed=2, lighting_scale=2, timings=t, **kw)[0]
    assert ours.shape == ref.shape and set(t) >= {"scene", "render_light", "render_full", "denoise"}

    def err(x: np.ndarray) -> float:
        return float(np.mean((np.sqrt(np.clip(x, 0, 1)) - np.sqrt(np.clip(ref, 0, 1))) ** 2))

    assert err(ours) < 0.5 * err(raw), (err(ours), err(raw))


def test_lighting_scale_of_config() -> None:
    assert ProceduralConfig(height=2048).lighting_scale == 4
    assert ProceduralConfig(height=1024).lighting_scale == 2
    assert ProceduralConfig(height=512).lighting_scale == 1
    assert ProceduralConfig(height=96, lighting_height=16).lighting_scale == 4  # 96 = 32 * 3: 4 divides it
    assert ProceduralConfig(height=66, lighting_height=16).lighting_scale == 2
    with pytest.raises(PanoScanError, match="lighting_height"):
        ProceduralConfig(lighting_height=0)


def test_identical_pixels_across_processes() -> None:
    import hashlib
    import subprocess
    import sys

    code = ("import hashlib; from renderers.procedural import ProceduralSource; "
            "p = ProceduralSource(height=32, lighting_height=16, lighting_spp=4).panorama(1, 3, family='street'); "
            "print(hashlib.sha256(p.rgb.tobytes()).hexdigest())")
    here = ProceduralSource(height=32, lighting_height=16, lighting_spp=4).panorama(1, 3, family="street")
    assert ProceduralConfig(height=32, lighting_height=16).lighting_scale == 2  # the filtered, upsampled path
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300,
                         cwd=root)
    assert out.stdout.strip().splitlines()[-1] == hashlib.sha256(here.rgb.tobytes()).hexdigest()


def test_band_rows() -> None:
    from renderers.procedural.render import band_rows

    assert band_rows(2048, 1 << 21) == 512
    assert band_rows(64, 1 << 40) == 64  # fits: one band
    assert band_rows(96, 2 * 96 * 8) == 8  # a power of two dividing the height
    assert band_rows(6, 24) == 2  # 6 = 2 * 3: at most 2-row bands
    assert band_rows(6, 1) == 1


def test_row_bands_give_identical_pixels() -> None:
    """The full-resolution pass rendered in row bands equals the one-film render bit for bit."""
    from renderers.procedural.render import render_world

    src = ProceduralSource(height=48, lighting_height=12)
    w = src.world(0, 3, family="street")
    kw = {"height": 48, "spp": 2, "max_depth": 3, "seed": 7, "lighting_scale": 4, "lighting_spp": 4}
    one, _ = render_world(w, max_band_pixels=1 << 30, **kw)
    banded, _ = render_world(w, max_band_pixels=2 * 48 * 16, **kw)  # three 16-row bands
    assert np.array_equal(one, banded)
    assert float(one.max()) > 0
    # and bands really are a different code path: a shifted seed changes pixels (the test can fail)
    other, _ = render_world(w, max_band_pixels=2 * 48 * 16, **{**kw, "seed": 8})
    assert not np.array_equal(one, other)


def test_every_row_band_runs_the_same_compiled_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    """The bands of the full-resolution pass trace identical kernels (one compilation for all of them).

    A cropped film would bake each band's crop offset into its kernels as a literal: a compilation per band
    (~1.4 s each at 2048 rows) in every new world.
    """
    import drjit as dr

    import renderers.procedural.render as R

    src = ProceduralSource(height=48, lighting_height=12)
    w = src.world(0, 3, family="street")
    calls: list[set[str]] = []
    inner = R._render

    def spy(*args, **kwargs):  # the kernels each render call launches, by hash
        dr.kernel_history()  # empties the history
        out = inner(*args, **kwargs)
        calls.append({k["hash"] for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT
                      and k.get("operation_count", 0) > 200})
        return out

    monkeypatch.setattr(R, "_render", spy)
    previous = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        R.render_world(w, height=48, spp=2, max_depth=3, seed=7, lighting_scale=4, lighting_spp=4,
                       max_band_pixels=2 * 48 * 16)  # three 16-row bands after the two lighting renders
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, previous)
    bands = calls[-3:]
    assert len(calls) == 5 and bands[0], calls
    assert bands[1] == bands[0] and bands[2] == bands[0]


def test_band_sampler_draws_the_full_wavefront_streams() -> None:
    from renderers.procedural.render import import_mitsuba
    from renderers.procedural.sensor import register_band_sampler

    mi_, _ = import_mitsuba()

    def draw(kind: str, size: int, offset: int = 0) -> np.ndarray:
        s = mi_.load_dict({"type": kind, "sample_count": 2})
        s.set_samples_per_wavefront(2)  # as Mitsuba's render does (2 samples per pixel in one pass)
        if offset:
            s.offset = offset
        s.seed(mi_.UInt32(1234), size)
        p, q = s.next_2d(), s.next_1d()
        return np.array([np.array(p.x), np.array(p.y), np.array(q)])

    full = draw("multijitter", 16)
    name = register_band_sampler(mi_)
    np.testing.assert_array_equal(draw(name, 8, offset=8), full[:, 8:])
    np.testing.assert_array_equal(draw(name, 8), full[:, :8])
    assert not np.array_equal(draw(name, 8, offset=4), full[:, 8:])


def test_visible_rows_are_rendered_as_a_whole_render_and_the_rest_as_a_preview() -> None:
    from renderers.procedural.render import full_rows, render_world

    w = ProceduralSource(height=64, lighting_height=16).world(0, 3, family="street")
    kw = {"height": 64, "spp": 2, "max_depth": 3, "seed": 7, "lighting_scale": 4, "lighting_spp": 4}
    whole, _ = render_world(w, **kw)
    ticks: list = []
    part, _ = render_world(w, visible=(30, 33), progress=lambda d, n: ticks.append((d, n)), **kw)
    r0, r1 = full_rows(64, 4, (30, 33))
    assert r0 <= 30 and 33 <= r1 and r1 - r0 <= 16
    assert np.array_equal(part[r0:r1], whole[r0:r1])
    outside = np.concatenate([part[:r0], part[r1:]])
    assert not np.array_equal(outside, np.concatenate([whole[:r0], whole[r1:]]))
    # the preview is the low-resolution light: constant in 4 x 4 blocks, about as bright as the render
    blocks = outside.reshape(outside.shape[0] // 4, 4, 32, 4, 3)
    assert np.array_equal(blocks, np.broadcast_to(blocks[:, :1, :, :1], blocks.shape))
    assert 0.5 < outside.mean() / np.concatenate([whole[:r0], whole[r1:]]).mean() < 2.0
    assert ticks[-1][0] == ticks[-1][1] and len(ticks) == ticks[-1][1]  # progress counts the bands rendered
    assert full_rows(64, 4, None) is None and full_rows(64, 1, (30, 33)) is None  # no split light: all rows
    assert full_rows(64, 4, (0, 64)) is None  # everything visible: a whole render
    with pytest.raises(PanoScanError, match="visible rows"):
        render_world(w, visible=(40, 30), **kw)


def test_panorama_with_visible_band_records_its_full_rows() -> None:
    src = ProceduralSource(height=64, lighting_height=16)
    whole = src.panorama(0, 3, family="street")
    part = src.panorama(0, 3, family="street", visible=(0.45, 0.55))
    r0, r1 = part.meta["full_rows"]
    assert whole.meta["full_rows"] is None and r0 <= 0.45 * 64 and r1 >= 0.55 * 64
    assert part.id == whole.id and part.sha256 != whole.sha256
    assert np.array_equal(part.luminance[r0:r1], whole.luminance[r0:r1])
    assert part.y_white == pytest.approx(float(np.percentile(part.luminance, 99.5)))  # of the whole, preview too
    with pytest.raises(PanoScanError, match="visible"):
        src.panorama(0, 3, family="street", visible=(0.6, 0.5))
