"""The kernels' own elementary functions against libm (they replace it on the per-event paths)."""

import math

import numpy as np
from numba import njit

from simulator import _kernels as K


@njit(cache=False)
def _apply(fn_id, xs):
    out = np.empty_like(xs)
    for i in range(xs.shape[0]):
        x = xs[i]
        if fn_id == 0:
            out[i] = K._log_u(x)
        elif fn_id == 1:
            out[i] = K._cos_2pi(x)
        else:
            out[i] = K._exp_neg(x)
    return out


def test_log_u_matches_libm_over_the_uniform_draws():
    rng = np.random.default_rng(0)
    u = np.concatenate([rng.random(20000), 2.0 ** -rng.uniform(0, 1000, 20000), [1.0, 0.5, 2.0 ** -53, 2.0 ** -1022,
                                                                                   math.sqrt(0.5), math.sqrt(2) / 2]])
    ref = np.log(u)
    got = _apply(0, u)
    assert np.all(np.abs(got - ref) <= 2e-15 * np.maximum(1.0, np.abs(ref)))
    assert got[-6] == 0.0


def test_cos_2pi_matches_libm_on_the_unit_interval():
    u = np.concatenate([np.linspace(0.0, 1.0, 100001), np.random.default_rng(1).random(20000)])
    assert np.max(np.abs(_apply(1, u) - np.cos(2.0 * np.pi * u))) < 1e-15


def test_exp_neg_both_signs():
    a = np.concatenate([np.linspace(-30.0, 30.0, 6001), [0.0, 700.0, 1000.0]])
    got = _apply(2, a)
    ref = np.exp(-a)
    assert np.all(np.abs(got - ref) <= 4e-16 * ref + 1e-300)


def test_passes_filter_in_float64_like_the_walk():
    """The vectorised passes' filter step of a static pixel is x + (L0 - x) e^-a to float64 accuracy.

    The state is float32; L0 - x0 of two float32 values is inexact in float32 when they are more than a
    factor 2 apart (here -0.029 and -0.0031), which the passes once computed (numba's float() of a float32 is
    a float32) while the walk did it in float64: the two then disagreed by ~1e-10.
    """
    n = 8
    f32 = np.float32
    i = np.full(n, 0.99686, f32)
    x0 = np.full(n, -0.003147424, f32)  # values met in a paper scene, whose float32 difference is inexact
    la = np.full(n, -0.029239774, f32)
    x1 = x0.astype(np.float64)
    knee, frac = 0.1, 1.0 / 3.0
    bw = (float(i[0]) + knee) / (1.0 + knee)
    zeros, far = np.zeros(n), np.full(n, np.inf)
    band = np.full(n, 10.0, f32)
    ref32, drift = np.zeros(n, f32), np.zeros(n, f32)

    def expected(a: float, steps: int) -> float:
        lv = float(la[0])
        for _ in range(steps):
            lv = float(x0[0]) + (lv - float(x0[0])) * math.exp(-a)
        return lv

    # one step, series range (a < 0.5): _single_tile and _pass_filter
    a_max = 0.3
    out = np.zeros(n)
    K._single_tile(i, 1.0, knee, a_max, 1.0, 100.0, i, x0, la, x1, ref32, band, band, zeros, drift, far, out)
    np.testing.assert_allclose(out, expected(a_max * bw, 1), rtol=0, atol=1e-13)
    out = np.zeros(n)
    K._pass_filter(i, 1.0, knee, a_max, 1.0, i, x0, la, x1, out)
    np.testing.assert_allclose(out, expected(a_max * bw, 1), rtol=0, atol=1e-13)
    # four sub-steps with the exponential (a >= 0.5 each)
    dt, omega0 = 3.57e-3, 2 * math.pi * 383.0
    out = np.zeros(n)
    K._mt_0_4_f_e(i, 1.0, knee, dt, omega0, 1.0 / frac, 4, 0.0, 3570.0, i, x0, la, x1, ref32, band, band, zeros,
                  drift, far, out)
    np.testing.assert_allclose(out, expected(dt * omega0 / 4 * bw, 4), rtol=0, atol=1e-13)
