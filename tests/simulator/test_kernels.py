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
