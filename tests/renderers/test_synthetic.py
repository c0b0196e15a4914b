import numpy as np
import pytest

from panoscan import registry
from panoscan.errors import PanoScanError
from renderers.synthetic import SyntheticConfig, SyntheticSource, synthetic_panorama


def test_texture_is_deterministic_and_seeded():
    src = SyntheticSource(height=32)
    a, b, c = src.panorama(0, 7), src.panorama(3, 7), src.panorama(0, 8)
    assert a.luminance.shape == (32, 64) and a.luminance.dtype == np.float32
    assert np.array_equal(a.luminance, b.luminance) and a.sha256 == b.sha256
    assert not np.array_equal(a.luminance, c.luminance) and a.sha256 != c.sha256
    assert np.all(a.luminance > 0) and np.isfinite(a.luminance).all()
    lo, hi = np.percentile(a.luminance, [1, 99])
    assert hi / lo > 5  # real dynamic range, not a flat image


def test_texture_is_periodic_in_longitude():
    lum = synthetic_panorama(SyntheticConfig(height=64), seed=3)
    seam = np.abs(lum[:, 0] - lum[:, -1]).mean()
    inner = np.abs(np.diff(lum, axis=1)).mean()
    assert seam < 3 * inner


def test_marker_lands_at_the_design_mapping():
    H = 90
    lum = synthetic_panorama(SyntheticConfig(height=H, kind="markers", markers=((90.0, -30.0),),
                                             marker_sigma_deg=1.0, background=0.0), seed=0)
    i, j = np.unravel_index(np.argmax(lum), lum.shape)
    W = 2 * H
    # phi = 90 deg -> u = 3W/4 ; theta = -30 deg (up) -> v = H/3 ; pixel centre at (j+0.5, i+0.5)
    assert abs(j + 0.5 - 0.75 * W) <= 1.0
    assert abs(i + 0.5 - H / 3) <= 1.0


def test_registered_and_validated():
    assert registry.get("scenes", "synthetic") is SyntheticSource
    with pytest.raises(PanoScanError, match="kind"):
        SyntheticConfig(kind="plasma")
    with pytest.raises(PanoScanError, match="height"):
        SyntheticConfig(height=2)
