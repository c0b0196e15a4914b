"""Marker errors of both renderers (a script, not a test): where a bright spot lands vs where the camera model says.

A synthetic panorama with small Gaussian markers at known directions is rendered by ``remap`` (davis346,
346 x 260) and by ``mitsuba`` at 64 spp (davis346 geometry at 64 x 48) for six rotations (identity + five
seeded random ones); each marker's intensity centroid is compared with the pixel ``camera.project``
predicts. The helpers are the renderer tests' (tests/renderers/test_remap.py).

    .venv/bin/python tests/perf/perf_markers.py
"""

from __future__ import annotations

import os
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "tests", "renderers"))


def main() -> None:
    import test_remap as helpers

    from panoscan.geometry import Camera, so3_exp
    from renderers.mitsuba_render import MitsubaRenderer
    from renderers.remap import RemapRenderer

    rng = np.random.default_rng(3)
    R = so3_exp(np.concatenate([np.zeros((1, 3)), rng.normal(0, 0.6, (5, 3))]))
    cases = [("remap davis346 346x260", Camera.preset("davis346"), 512, 0.5, RemapRenderer(), 8),
             ("mitsuba 64 spp davis346 at 64x48", Camera.preset("davis346").with_size(64, 48), 256, 1.8,
              MitsubaRenderer(spp=64), 5)]
    for name, cam, H, sigma, renderer, radius in cases:
        errs = []
        for (pano, px), Ri in zip(helpers.marker_views(cam, R, H, sigma_deg=sigma), R):
            frame = renderer.render(pano, cam, Ri[None])[0]
            errs += [float(np.linalg.norm(helpers.centroid(frame, p, radius) - p)) for p in px]
        print(f"{name}: {len(errs)} markers over {len(R)} rotations: max {max(errs):.3f} px, "
              f"mean {np.mean(errs):.3f} px")


if __name__ == "__main__":
    main()
