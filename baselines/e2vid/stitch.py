"""Brown-Lowe registration of views with OpenCV: each view's camera (K, R) from the images alone.

Two registration paths, both OpenCV's rotation-model panorama pipeline (features, pairwise matching,
homography-based initial cameras, ray bundle adjustment):

- ``matcher="all"``: ``cv2.Stitcher_create(cv2.Stitcher_PANORAMA).estimateTransform``, every pair of views
  matched (the cost grows with the square of the views);
- ``matcher="range"``: the same stages through ``cv2.detail`` with ``BestOf2NearestRangeMatcher`` (each view
  matched with the next ``range_width - 1`` views only: linear growth; OpenCV 5's Python Stitcher cannot
  take another matcher, so this path calls the stages itself).

Only registration runs (no warping, seams or blending): the panorama is re-rendered into the
equirectangular map by :func:`baselines.e2vid.project.render_equirect` from the returned cameras. Views are
given as float images; they are contrast-stretched to 8-bit BGR (the stitcher's input) and upsampled so
that their short side has ``min_side`` pixels (features need more than a 48-pixel-high frame).

A failure is a :class:`StitchError` naming OpenCV's status (``ERR_NEED_MORE_IMGS``,
``ERR_HOMOGRAPHY_EST_FAIL``, ``ERR_CAMERA_PARAMS_ADJUST_FAIL``), never a crash.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["StitchError", "StitchResult", "register_views", "to_bgr8", "STATUS_NAMES"]

#: cv2.Stitcher's status codes.
STATUS_NAMES: dict[int, str] = {0: "OK", 1: "ERR_NEED_MORE_IMGS", 2: "ERR_HOMOGRAPHY_EST_FAIL",
                                3: "ERR_CAMERA_PARAMS_ADJUST_FAIL"}


class StitchError(PanoScanError):
    """The stitcher could not register the views; ``status`` is OpenCV's status name."""

    def __init__(self, status: str, detail: str) -> None:
        super().__init__(f"stitching failed: {status} ({detail})")
        self.status = status


@dataclass
class StitchResult:
    """Registered views.

    Attributes:
        indices: the input views kept (the biggest connected component), increasing.
        K: ``[n, 3, 3]`` intrinsics of the kept views in the ``scale``-upsampled images' pixels.
        R: ``[n, 3, 3]`` rotations (camera to the stitcher's world, OpenCV axes), one per kept view.
        scale: the upsampling factor applied to the input images.
        timings: seconds per stage (features, matching, estimate, adjust).
        pairs_matched: image pairs the matcher compared.
    """

    indices: np.ndarray
    K: np.ndarray
    R: np.ndarray
    scale: float
    timings: dict[str, float] = field(default_factory=dict)
    pairs_matched: int = 0


def to_bgr8(img: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0) -> np.ndarray:
    """A float image stretched between its percentiles to 8-bit, as 3 equal channels (H x W x 3 uint8)."""
    a = np.asarray(img, dtype=np.float64)
    lo, hi = np.percentile(a, [lo_pct, hi_pct])
    g = np.clip((a - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    g8 = np.round(g * 255).astype(np.uint8)
    return np.repeat(g8[:, :, None], 3, axis=2)


def _prepare(images: Sequence[np.ndarray], min_side: int) -> tuple[list[np.ndarray], float]:
    import cv2

    h, w = np.asarray(images[0]).shape[:2]
    scale = max(1.0, float(min_side) / min(h, w))
    size = (int(round(w * scale)), int(round(h * scale)))
    out = []
    for img in images:
        b = to_bgr8(img)
        if scale != 1.0:
            b = cv2.resize(b, size, interpolation=cv2.INTER_CUBIC)
        out.append(b)
    return out, size[0] / w


def register_views(images: Sequence[np.ndarray], *, matcher: str = "range", range_width: int = 4,
                   min_side: int = 360, features: str = "orb", n_features: int = 1500,
                   conf_thresh: float = 1.0, match_conf: float = 0.3, ba_iterations: int = 0) -> StitchResult:
    """Register views with OpenCV's rotation-model stitching pipeline (no compositing).

    Args:
        images: float ``[h, w]`` views of one size, in capture order (the range matcher pairs neighbours).
        matcher: ``range`` (sequential neighbours, ``cv2.detail.BestOf2NearestRangeMatcher``) or ``all``
            (``cv2.Stitcher_create(cv2.Stitcher_PANORAMA)``, all pairs).
        range_width: views each one is compared with, itself included (``range`` only).
        min_side: the short side, in pixels, the views are upsampled to before feature detection.
        features: ``orb`` or ``sift`` (``range`` only; the Stitcher uses its default ORB).
        n_features: features per view (``range`` only).
        conf_thresh: the matching confidence a pair needs to join the panorama (OpenCV's 1.0 default).
        match_conf: the ratio-test confidence of the matcher (``range`` only; OpenCV's 0.3 for ORB).
        ba_iterations: at most this many bundle-adjustment iterations (``range`` only; 0 = OpenCV's 1000).

    Returns:
        The kept views' cameras.

    Raises:
        StitchError: OpenCV could not register the views (its status is named).
        PanoScanError: a bad argument.
    """
    import cv2

    if matcher not in ("range", "all"):
        raise PanoScanError(f"stitch: matcher must be 'range' or 'all', got {matcher!r}")
    if features not in ("orb", "sift"):
        raise PanoScanError(f"stitch: features must be 'orb' or 'sift', got {features!r}")
    if range_width < 2:
        raise PanoScanError(f"stitch: range_width must be >= 2, got {range_width}")
    if len(images) < 2:
        raise StitchError("ERR_NEED_MORE_IMGS", f"{len(images)} view(s) given, at least 2 needed")
    imgs, scale = _prepare(images, min_side)
    timings: dict[str, float] = {}
    n = len(imgs)
    if matcher == "all":
        t = time.perf_counter()
        st = cv2.Stitcher_create(cv2.Stitcher_PANORAMA)
        st.setPanoConfidenceThresh(float(conf_thresh))
        st.setRegistrationResol(-1)  # register at the given size (the default 0.6 Mpx would shrink nothing here)
        status = int(st.estimateTransform(imgs))
        timings["register"] = time.perf_counter() - t
        if status != 0:
            raise StitchError(STATUS_NAMES.get(status, f"status {status}"),
                              f"cv2.Stitcher.estimateTransform on {n} views")
        cams = st.cameras()
        idx = np.asarray(st.component(), dtype=np.int64).ravel()
        return _result(idx, cams, scale, timings, n * (n - 1) // 2)

    t = time.perf_counter()
    finder = cv2.ORB_create(nfeatures=int(n_features)) if features == "orb" else cv2.SIFT_create(int(n_features))
    feats = []
    for i, img in enumerate(imgs):
        f = cv2.detail.computeImageFeatures2(finder, img)
        f.img_idx = i
        feats.append(f)
    timings["features"] = time.perf_counter() - t
    t = time.perf_counter()
    m = cv2.detail_BestOf2NearestRangeMatcher(range_width=int(range_width), try_use_gpu=False,
                                              match_conf=float(match_conf))
    pairwise = m.apply2(feats)
    m.collectGarbage()
    timings["match"] = time.perf_counter() - t
    pairs = sum(min(range_width - 1, n - 1 - i) for i in range(n))
    t = time.perf_counter()
    idx = np.asarray(cv2.detail.leaveBiggestComponent(feats, pairwise, float(conf_thresh)), dtype=np.int64).ravel()
    if len(idx) < 2:
        raise StitchError("ERR_NEED_MORE_IMGS", f"only {len(idx)} of {n} views match a neighbour with "
                                                f"confidence >= {conf_thresh}")
    feats, pairwise = _subset(feats, pairwise, idx)
    est = cv2.detail_HomographyBasedEstimator()
    ok, cams = est.apply(feats, pairwise, None)
    timings["estimate"] = time.perf_counter() - t
    if not ok:
        raise StitchError("ERR_HOMOGRAPHY_EST_FAIL", f"homography-based estimation on {len(idx)} views")
    for c in cams:
        c.R = c.R.astype(np.float32)
    t = time.perf_counter()
    adj = cv2.detail_BundleAdjusterRay()
    adj.setConfThresh(float(conf_thresh))
    if ba_iterations:
        adj.setTermCriteria((cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(ba_iterations), 1e-6))
    ok, cams = adj.apply(feats, pairwise, cams)
    timings["adjust"] = time.perf_counter() - t
    if not ok:
        raise StitchError("ERR_CAMERA_PARAMS_ADJUST_FAIL", f"ray bundle adjustment on {len(idx)} views")
    return _result(idx, cams, scale, timings, pairs)


def _subset(feats: list[Any], pairwise: Sequence[Any], idx: np.ndarray) -> tuple[list[Any], list[Any]]:
    """The features and pairwise matches of the kept views, renumbered 0..k-1.

    ``cv2.detail.leaveBiggestComponent`` prunes its arguments in place in C++, but Python passes copies.
    """
    n = len(feats)
    new = {int(i): a for a, i in enumerate(idx)}
    out_f = []
    for a, i in enumerate(idx):
        f = feats[int(i)]
        f.img_idx = a
        out_f.append(f)
    out_p = []
    for i in idx:
        for j in idx:
            mi = pairwise[int(i) * n + int(j)]
            if mi.src_img_idx >= 0:
                mi.src_img_idx = new[int(mi.src_img_idx)]
            if mi.dst_img_idx >= 0:
                mi.dst_img_idx = new[int(mi.dst_img_idx)]
            out_p.append(mi)
    return out_f, out_p


def _result(idx: np.ndarray, cams: Any, scale: float, timings: dict[str, float], pairs: int) -> StitchResult:
    K = np.stack([np.asarray(c.K(), dtype=np.float64) for c in cams])
    R = np.stack([np.asarray(c.R, dtype=np.float64) for c in cams])
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R))):
        raise StitchError("ERR_CAMERA_PARAMS_ADJUST_FAIL", "non-finite camera parameters")
    order = np.argsort(idx, kind="stable")
    return StitchResult(indices=idx[order], K=K[order], R=R[order], scale=scale, timings=timings,
                        pairs_matched=int(pairs))
