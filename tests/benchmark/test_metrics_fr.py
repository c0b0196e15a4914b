"""PSNR, SSIM and the alignment modes: against skimage, the TID2013 reference row, and known answers."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from benchmark.metrics.full_reference import (
    PSNR,
    SSIM,
    MetricWarning,
    align,
    psnr,
    score_full_reference,
    ssim,
)
from panoscan import registry
from panoscan.errors import PanoScanError, UnknownNameError

TID = ("I03", "I04", "I06", "I08", "I19")
TID_PSNR = (21.11, 20.99, 27.01, 23.30, 21.62)
TID_SSIM = (0.6993, 0.9978, 0.9989, 0.9669, 0.6519)
KW = {"gaussian_weights": True, "sigma": 1.5, "use_sample_covariance": False, "data_range": 1.0}


def smooth(rng: np.random.Generator, shape=(64, 128), lo=0.0, hi=1.0) -> np.ndarray:
    from scipy import ndimage

    x = ndimage.gaussian_filter(rng.random(shape), 2.0)
    x = (x - x.min()) / (x.max() - x.min())
    return lo + (hi - lo) * x


def load_tid(shared_data, name):
    import cv2

    base = shared_data / "reference" / "tid2013"
    if not (base / "ref" / f"{name}.bmp").is_file():
        pytest.skip("tid2013 reference pairs not present")
    ref = cv2.imread(str(base / "ref" / f"{name}.bmp"))[:, :, ::-1]
    dist = cv2.imread(str(base / "dist" / f"{name}.bmp"))[:, :, ::-1]
    return ref, dist


# ------------------------------------------------------------------------------------------------ PSNR
def test_psnr_matches_skimage_luma_and_rgb(rng):
    for shape in ((64, 128), (48, 40, 3)):
        gt = rng.random(shape)
        pred = np.clip(gt + rng.normal(0, 0.05, shape), 0, 1)
        assert psnr(pred, gt) == pytest.approx(peak_signal_noise_ratio(gt, pred, data_range=1.0), abs=1e-10)


def test_psnr_known_mse_identical_and_data_range(rng):
    gt = smooth(rng, lo=0.1, hi=0.8)
    assert psnr(gt + 0.1, gt) == pytest.approx(20.0, abs=1e-9)  # MSE 0.01
    assert psnr(gt, gt) == math.inf
    assert psnr(gt + 0.1, gt, data_range=0.5) == pytest.approx(10 * math.log10(0.25 / 0.01), abs=1e-9)
    with pytest.raises(PanoScanError, match="data_range"):
        psnr(gt, gt, data_range=0)


def test_psnr_mask_excludes_a_corrupted_region(rng):
    gt = smooth(rng)
    pred = gt.copy()
    pred[10:30, 40:80] = rng.random((20, 40))
    mask = np.ones(gt.shape, bool)
    mask[10:30, 40:80] = False
    assert psnr(pred, gt, mask) == math.inf
    assert psnr(pred, gt) < 25
    pred2 = rng.random(gt.shape)  # garbage outside the mask, a known error inside
    pred2[mask] = np.clip(gt[mask] + 0.02, 0, 1)
    exp = 10 * math.log10(1 / np.mean((pred2[mask] - gt[mask]) ** 2))
    assert psnr(pred2, gt, mask.astype(np.uint8)) == pytest.approx(exp, abs=1e-9)


# ------------------------------------------------------------------------------------------------ SSIM
def test_ssim_matches_skimage(rng):
    gt = smooth(rng)
    pred = np.clip(gt + rng.normal(0, 0.05, gt.shape), 0, 1)
    assert ssim(pred, gt) == pytest.approx(structural_similarity(gt, pred, **KW), abs=1e-12)
    full = np.ones(gt.shape, bool)
    assert ssim(pred, gt, full) == pytest.approx(ssim(pred, gt), abs=1e-15)
    rgb_gt, rgb_pred = rng.random((40, 56, 3)), rng.random((40, 56, 3))
    w = np.array([0.299, 0.587, 0.114])
    assert ssim(rgb_pred, rgb_gt) == pytest.approx(structural_similarity(rgb_gt @ w, rgb_pred @ w, **KW),
                                                   abs=1e-12)


def test_ssim_identical_and_mask_excludes_a_corrupted_region(rng):
    gt = smooth(rng)
    assert ssim(gt, gt) == pytest.approx(1.0, abs=1e-12)
    pred = gt.copy()
    pred[20:40, 50:90] = rng.random((20, 40))
    mask = np.ones(gt.shape, bool)
    mask[20:40, 50:90] = False
    assert ssim(pred, gt) < 0.9
    # windows touching the corrupted block are not counted: SSIM over the mask is exactly 1
    assert ssim(pred, gt, mask) == pytest.approx(1.0, abs=1e-12)


def test_ssim_window_rule_counts_only_windows_inside_the_mask(rng):
    gt = smooth(rng)
    pred = np.clip(gt + rng.normal(0, 0.1, gt.shape), 0, 1)
    from skimage.metrics import structural_similarity as s

    _, smap = s(gt, pred, full=True, **KW)
    mask = np.zeros(gt.shape, bool)
    mask[10:40, 20:100] = True
    assert ssim(pred, gt, mask) == pytest.approx(smap[15:35, 25:95].mean(), abs=1e-12)
    thin = np.zeros(gt.shape, bool)
    thin[10:20, :] = True  # 10 rows: no 11 x 11 window fits
    with pytest.warns(MetricWarning, match="window"):
        assert math.isnan(ssim(pred, gt, thin))


def test_tid2013_psnr_ssim_reference_row(shared_data):
    import cv2

    for name, ref_p, ref_s in zip(TID, TID_PSNR, TID_SSIM):
        ref, dist = load_tid(shared_data, name)
        assert psnr(dist / 255.0, ref / 255.0) == pytest.approx(ref_p, abs=0.01), name
        assert ssim(dist / 255.0, ref / 255.0) == pytest.approx(ref_s, abs=0.01), name
        # the table's exact protocol: SSIM on OpenCV's 8-bit gray
        g_ref = cv2.cvtColor(ref, cv2.COLOR_RGB2GRAY) / 255.0
        g_dist = cv2.cvtColor(dist, cv2.COLOR_RGB2GRAY) / 255.0
        assert ssim(g_dist, g_ref) == pytest.approx(ref_s, abs=2e-4), name


# ------------------------------------------------------------------------------------------- alignment
def test_affine_alignment_recovers_gain_and_offset_exactly(rng):
    gt = smooth(rng, lo=0.2, hi=0.8)
    pred = (gt - 0.1) / 2.0
    aligned, info = align(pred, gt, None, "affine")
    assert info["mode"] == "affine"
    assert info["gain"] == pytest.approx(2.0, abs=1e-12) and info["offset"] == pytest.approx(0.1, abs=1e-12)
    np.testing.assert_allclose(aligned, gt, atol=1e-12)
    out = score_full_reference(pred, gt, alignment="affine", metrics=("psnr", "ssim"))
    assert out["alignment"]["mode"] == "affine"
    assert out["values"]["psnr"] > 200 and out["values"]["ssim"] == pytest.approx(1.0, abs=1e-9)
    plain = score_full_reference(pred, gt, metrics=("psnr",))
    assert plain["alignment"] == {"mode": "none"} and plain["values"]["psnr"] < 15


def test_affine_fit_uses_only_the_mask_and_clips(rng):
    gt = smooth(rng, lo=0.2, hi=0.8)
    pred = 0.5 * gt + 0.05
    pred[:, :20] = 1.0  # garbage outside the mask
    mask = np.ones(gt.shape, bool)
    mask[:, :20] = False
    aligned, info = align(pred, gt, mask, "affine")
    assert info["gain"] == pytest.approx(2.0, abs=1e-10) and info["offset"] == pytest.approx(-0.1, abs=1e-10)
    np.testing.assert_allclose(aligned[mask], gt[mask], atol=1e-10)
    assert aligned.max() <= 1.0 and np.all(aligned[:, :20] == 1.0)  # 2 * 1 - 0.1 clipped
    _, const = align(np.full(gt.shape, 0.3), gt, None, "affine")
    assert const["gain"] == 0.0 and const["offset"] == pytest.approx(gt.mean())


def test_histogram_alignment_inverts_a_monotone_transform(rng):
    gt = rng.random((64, 128))
    pred = gt ** 2.2 * 0.7 + 0.1
    aligned, info = align(pred, gt, None, "histogram")
    assert info == {"mode": "histogram"}
    np.testing.assert_allclose(aligned, gt, atol=1e-12)
    # with a mask: inside exact, outside interpolated monotonically
    mask = np.zeros(gt.shape, bool)
    mask[:, :64] = True
    aligned, _ = align(pred, gt, mask, "histogram")
    np.testing.assert_array_equal(np.sort(aligned[mask]), np.sort(gt[mask]))
    order = np.argsort(pred[~mask])
    assert np.all(np.diff(aligned[~mask][order]) >= 0)
    # ties share the mean of their ranks' values
    flat, _ = align(np.full(gt.shape, 0.4), gt, None, "histogram")
    np.testing.assert_allclose(flat, gt.mean(), atol=1e-12)


def test_rgb_alignment_is_per_channel(rng):
    gt = rng.random((32, 48, 3)) * 0.5 + 0.25
    pred = gt * np.array([0.5, 1.0, 0.8]) + np.array([0.1, 0.0, -0.1])
    aligned, info = align(pred, gt, None, "affine")
    np.testing.assert_allclose(aligned, gt, atol=1e-10)
    assert info["gain"] == pytest.approx([2.0, 1.0, 1.25], abs=1e-9)


# ------------------------------------------------------------------------------------------ validation
def test_inputs_are_validated_with_clear_errors(rng):
    gt = rng.random((32, 32))
    with pytest.raises(PanoScanError, match="pred has shape"):
        psnr(rng.random((32, 31)), gt)
    bad = gt.copy()
    bad[3, 3] = np.nan
    with pytest.raises(PanoScanError, match="non-finite"):
        ssim(bad, gt)
    with pytest.raises(PanoScanError, match=r"outside \[0, 1\]"):
        psnr(gt * 255, gt)
    with pytest.raises(PanoScanError, match="H x W"):
        psnr(rng.random((4, 4, 4)), rng.random((4, 4, 4)))
    with pytest.raises(PanoScanError, match="dtype"):
        psnr(gt > 0.5, gt)
    with pytest.raises(PanoScanError, match="mask has shape"):
        psnr(gt, gt, np.ones((32, 31), bool))
    with pytest.raises(PanoScanError, match="other than 0 and 1"):
        psnr(gt, gt, np.full((32, 32), 2))
    with pytest.raises(PanoScanError, match="no pixels"):
        ssim(gt, gt, np.zeros((32, 32), bool))
    with pytest.raises(PanoScanError, match="too small"):
        ssim(rng.random((8, 40)), rng.random((8, 40)))
    with pytest.raises(UnknownNameError, match="histogram"):
        align(gt, gt, None, "histo")
    with pytest.raises(PanoScanError, match="not 'full_reference'"):
        score_full_reference(gt, gt, metrics=("brisque",))
    # float32 rounding just above 1 is accepted (clipped)
    assert psnr(np.full((32, 32), 1 + 1e-7, np.float32), np.ones((32, 32))) == math.inf


def test_callers_arrays_are_not_mutated(rng):
    gt = rng.random((32, 48)).astype(np.float32)
    pred = rng.random((32, 48)).astype(np.float32)
    mask = rng.random((32, 48)) > 0.2
    copies = [a.copy() for a in (gt, pred, mask)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MetricWarning)
        for mode in ("none", "affine", "histogram"):
            score_full_reference(pred, gt, mask, alignment=mode, metrics=("psnr", "ssim"))
    for a, c in zip((gt, pred, mask), copies):
        np.testing.assert_array_equal(a, c)


# ------------------------------------------------------------------------------------------ registration
def test_metrics_are_registered_with_their_declarations():
    psnr_m, ssim_m = registry.get("metrics", "psnr"), registry.get("metrics", "ssim")
    assert psnr_m is PSNR and ssim_m is SSIM
    assert (PSNR.higher_is_better, PSNR.range, PSNR.kind, PSNR.unit) == (True, (0.0, math.inf),
                                                                         "full_reference", "dB")
    assert (SSIM.higher_is_better, SSIM.range, SSIM.kind) == (True, (-1.0, 1.0), "full_reference")
    lp, br = registry.get("metrics", "lpips"), registry.get("metrics", "brisque")
    assert (lp.higher_is_better, lp.kind, lp.requires) == (False, "full_reference", ("torch",))
    assert (br.higher_is_better, br.kind, br.range) == (False, "reference_free", (-math.inf, math.inf))


def test_package_exports_lazily_without_torch():
    code = ("import sys, benchmark.metrics as m; assert 'torch' not in sys.modules; "
            "import benchmark.metrics.lpips_alex, benchmark.metrics.brisque_live; "
            "assert 'torch' not in sys.modules and 'cv2' not in sys.modules; "
            "from benchmark.metrics import lpips, brisque, psnr, ssim; "
            "assert callable(lpips) and lpips.__module__.endswith('lpips_alex'); "
            "assert brisque.__module__.endswith('brisque_live'); print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr
