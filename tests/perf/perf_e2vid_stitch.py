"""Cost of registering N views: the range matcher (sequential neighbours) against cv2.Stitcher's all pairs.

Views are rendered from a textured synthetic panorama (120 x 90 pinhole, 62 deg, one every 9 deg of yaw:
e2vid-stitch's view size and spacing on a quick scene); both paths run on the same views in this process.
Prints seconds per path and their ratio for each N.

    .venv/bin/python tests/perf/perf_e2vid_stitch.py [N ...]
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main(ns: list[int]) -> None:
    """Time both matchers for each view count."""
    import torch

    torch.set_num_threads(1)
    import cv2

    cv2.setNumThreads(1)
    sys.path.insert(0, "tests/baselines")
    from test_e2vid import _textured_pano, _views

    from baselines.e2vid.stitch import StitchError, register_views
    from panoscan.geometry import Camera, axis_angle_quat, quat_to_matrix

    pano = _textured_pano(256, 512)
    cam = Camera.pinhole(120, 90, 62)
    print(f"{'views':>5} {'range s':>8} {'pairs':>6} {'all s':>8} {'pairs':>6} {'all/range':>9}")
    for n in ns:
        R = quat_to_matrix(axis_angle_quat(np.array([0.0, 1.0, 0.0]), np.deg2rad(-90 + 9.0 * np.arange(n))))
        views = _views(pano, cam, R)
        row = []
        for matcher in ("range", "all"):
            t = time.perf_counter()
            try:
                res = register_views(views, matcher=matcher)
                pairs = res.pairs_matched
            except StitchError as exc:
                pairs = exc.status
            row += [time.perf_counter() - t, pairs]
        print(f"{n:>5} {row[0]:>8.2f} {row[1]!s:>6} {row[2]:>8.2f} {row[3]!s:>6} {row[2] / row[0]:>9.2f}", flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [8, 16, 24, 32])
