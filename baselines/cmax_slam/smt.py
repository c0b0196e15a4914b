"""SMT-style intensity mapping (Kim et al., BMVC 2014) on a given rotation trajectory.

1. Per-pixel EKF on the panorama's log-intensity gradient ``g`` (:func:`.kernels.ekf_gradient_map`): an
   event at a sensor pixel, ``tau`` after that pixel's previous event, measures the rate of brightness
   change along the pixel's path on the panorama, ``pol C / tau = g . pdot`` (SMT's ``z = 1/tau``,
   ``h = g . v / C``), ``pdot`` the pixel's panorama velocity (pixels/s) from the trajectory. ``C`` is a
   nominal contrast threshold (a scene's true thresholds are hidden from methods).
2. Poisson integration (:func:`poisson_periodic`): the log intensity ``L`` whose forward differences best
   match ``g`` in least squares, periodic in longitude and Neumann in latitude, solved exactly by an FFT
   along the columns and a DCT-II along the rows.
3. Display (:func:`display_luma`): ``L`` is only known up to an offset (and, through the nominal C, a
   scale); it is mapped to luma in [0, 1] by ``srgb``: ``sRGB_OETF(clip(exp(L - L_hi), 0, 1))`` with
   ``L_hi`` the ``white_percentile`` of L on the mask (display-referred like the ground truth), or by
   ``stretch``: a linear stretch of L between two percentiles.
"""

from __future__ import annotations

import math

import numpy as np

from panoscan.errors import PanoScanError

__all__ = ["DISPLAYS", "pixel_velocity", "poisson_periodic", "forward_differences", "centred_to_forward",
           "display_luma"]

DISPLAYS: tuple[str, ...] = ("srgb", "stretch")


def pixel_velocity(d: np.ndarray, omega_w: np.ndarray, H: int, W: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Equirectangular coordinates and velocity of world directions rotating at ``omega_w``.

    Args:
        d: [N, 3] unit world directions.
        omega_w: [N, 3] world-frame angular velocity (rad/s): ``d_dot = omega_w x d``.
        H: the panorama's rows.
        W: the panorama's columns.

    Returns:
        (u, v, du/dt, dv/dt), each [N] (pixels, pixels per second).
    """
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    dd = np.cross(omega_w, d)
    r2 = np.maximum(x * x + z * z, 1e-18)
    rho = np.sqrt(r2)
    n2 = r2 + y * y
    su, sv = W / (2 * math.pi), H / math.pi
    u = (np.arctan2(x, z) / (2 * math.pi) + 0.5) * W
    v = (np.arctan2(y, rho) / math.pi + 0.5) * H
    du = su * (z * dd[:, 0] - x * dd[:, 2]) / r2
    dv = sv * (rho * dd[:, 1] - y * (x * dd[:, 0] + z * dd[:, 2]) / rho) / n2
    return u, v, du, dv


def forward_differences(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(gu, gv): ``L[:, j+1] - L[:, j]`` (periodic) and ``L[i+1] - L[i]`` (0 on the last row)."""
    gu = np.roll(L, -1, axis=1) - L
    gv = np.zeros_like(L)
    gv[:-1] = L[1:] - L[:-1]
    return gu, gv


def centred_to_forward(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients at pixel centres ``g [H, W, 2]`` moved to the half-pixel (forward-difference) positions."""
    gu = 0.5 * (g[..., 0] + np.roll(g[..., 0], -1, axis=1))
    gv = np.zeros(g.shape[:2])
    gv[:-1] = 0.5 * (g[:-1, :, 1] + g[1:, :, 1])
    return gu, gv


def poisson_periodic(gu: np.ndarray, gv: np.ndarray) -> np.ndarray:
    """Least-squares integration of forward-difference gradients: periodic columns, Neumann rows.

    Solves ``D^T D L = D^T g`` exactly (``D`` the forward differences of :func:`forward_differences`):
    ``D_u^T D_u`` is circulant (FFT along columns, eigenvalues ``2 - 2 cos(2 pi k / W)``) and ``D_v^T D_v``
    is the path-graph Laplacian (DCT-II along rows, eigenvalues ``2 - 2 cos(pi l / H)``). The free offset
    is set by a zero mean.

    Args:
        gu: [H, W] ``L[:, j+1] - L[:, j]`` (the last column wraps to the first).
        gv: [H, W] ``L[i+1] - L[i]`` (the last row is ignored).

    Returns:
        L [H, W] float64 with zero mean.
    """
    from scipy.fft import dct, idct, irfft, rfft

    gu = np.asarray(gu, dtype=np.float64)
    gv = np.asarray(gv, dtype=np.float64)
    if gu.ndim != 2 or gu.shape != gv.shape:
        raise PanoScanError(f"poisson: gu and gv must be equal 2-D shapes, got {gu.shape} and {gv.shape}")
    H, W = gu.shape
    gvz = gv.copy()
    gvz[-1] = 0.0
    # D^T g: -(backward divergence)
    rhs = (np.roll(gu, 1, axis=1) - gu)
    rhs[1:] += gvz[:-1]
    rhs -= gvz
    F = dct(rfft(rhs, axis=1), type=2, axis=0, norm="ortho")
    lam = (2 - 2 * np.cos(2 * math.pi * np.arange(F.shape[1]) / W))[None, :] + \
          (2 - 2 * np.cos(math.pi * np.arange(H) / H))[:, None]
    lam[0, 0] = 1.0
    F = F / lam
    F[0, 0] = 0.0
    L = irfft(idct(F, type=2, axis=0, norm="ortho"), n=W, axis=1)
    return L - L.mean()


def display_luma(L: np.ndarray, mask: np.ndarray, mode: str = "srgb", white_percentile: float = 99.0,
                 low_percentile: float = 1.0) -> np.ndarray:
    """Map log intensity to display luma in [0, 1] (see the module docstring); outside the mask: its mean.

    Raises:
        PanoScanError: unknown ``mode`` or an empty mask.
    """
    if mode not in DISPLAYS:
        raise PanoScanError(f"cmax-slam-smt: display must be one of {', '.join(DISPLAYS)}, got {mode!r}")
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        raise PanoScanError("cmax-slam-smt: the mapping observed no panorama pixel (empty mask)")
    vals = L[m]
    if mode == "srgb":
        hi = float(np.percentile(vals, white_percentile))
        y = np.clip(np.exp(L - hi), 0.0, 1.0)
        luma = np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1 / 2.4) - 0.055)
    else:
        lo, hi = np.percentile(vals, [low_percentile, white_percentile])
        luma = np.clip((L - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    out = np.where(m, luma, float(luma[m].mean()))
    return np.clip(out, 0.0, 1.0).astype(np.float32)
