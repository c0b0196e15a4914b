"""EPBA and EMBA: photometric bundle adjustment of rotational event scans (method plugins ``epba``, ``emba``).

Both refine a front-end's rotations (ES-ICP by default, or CMax-SLAM) jointly with a panoramic map, from
pairs of consecutive events at one sensor pixel (k and its predecessor k-), each pair saying that the
log brightness changed by one contrast step between the two panorama points the pixel saw.

- Geometry: events in mini-batches of 100 share one rotation ``R(tau_b)`` of a linear SO(3) spline (knots
  every 0.05 s, left perturbations: :mod:`baselines.epba.spline`); ``p_k`` is the equirectangular point of
  ``R(tau_b) f(x_k, y_k)``. Pairs with ``|p_k - p_k-| > 10`` panorama pixels are outliers; active map pixels
  (the variables, and the returned mask) are those hit by >= 5 events at the initial rotations.
- ``epba`` (Guo & Gallego, TPAMI 2025): the log-brightness map M itself, residual
  ``M(p_k) - M(p_k-) - s_k C`` (bilinear M), sparse LM over the rotations (first knot fixed) and M; the
  map's offset, which no residual sees, is fixed by a gauge term on its mean. M starts at zero (no map
  initialisation). Each step solves the damped normal equations matrix-free by CG from scipy.sparse with a
  block-Jacobi preconditioner (3 x 3 per knot, 1 x 1 per pixel): the map block couples pixels up to the
  gate apart, so a direct or Schur solve would fill in, while the matvec costs one pass over the pairs.
- ``emba`` (Guo & Gallego, ECCV 2024): the linearised form on a 2-channel gradient map G, residual
  ``s_k C - G(round(p_k)) . (p_k - p_k-)``, cost ``1/2 |e|^2 + alpha/2 |G|^2``; every residual touches one
  pixel, so the map block is 2 x 2 block-diagonal and is eliminated exactly (Schur complement); the reduced
  rotation system is dense (3 (K-1) unknowns) and solved by Cholesky. The image is the Poisson
  integration of G (periodic in longitude).
- LM: Marquardt damping ``lambda0 = 1e-3``, x10 / /10, <= 50 iterations, converged when the relative cost
  decrease is < 1e-3 twice running; a wall-time budget; optional Huber/Cauchy by IRLS.
- Display: ``exp(L)`` normalised by a percentile anchor and display-encoded (:func:`solve.to_display`).

Code written from the papers' descriptions (REFERENCES.md section 5); none copied from tub-rip/emba.
"""

from baselines.epba.plugin import Emba, EmbaConfig, Epba, EpbaConfig

__all__ = ["Epba", "Emba", "EpbaConfig", "EmbaConfig"]
