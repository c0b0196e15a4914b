"""The kernels: their elementary functions against libm, and the walk against what it loads."""

import dataclasses
import math

import numpy as np
from numba import njit

from simulator import EventSimulator, SimulatorConfig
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
        elif fn_id == 2:
            out[i] = K._exp_neg(x)
        else:
            out[i] = K._exp_neg8(x)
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


@njit(cache=False)
def _one_step_phi(a_arr):
    out = np.empty_like(a_arr)
    for i in range(a_arr.shape[0]):  # x0 = L0 = 0, x1 = 1, bandwidth 1/2: the step gives 1 - phi(a)
        lb, _, _ = K._one_step(True, 0.5, 0.5, 0.0, 1.0, 0.0, 0.0, 1.0, 2.0 * a_arr[i])
        out[i] = 1.0 - lb
    return out


def test_exp_neg8_and_the_one_step_within_their_stated_precision():
    a = np.concatenate([np.linspace(0.0, 40.0, 40001), np.random.default_rng(2).uniform(0.0, 5.0, 20000)])
    rel = np.abs(_apply(3, a) / np.exp(-a) - 1.0)
    assert rel.max() < 3e-10 and rel.max() > 1e-11  # the series to r^8: not the full one
    a = np.geomspace(1e-9, 40.0, 20000)  # (1 - e^-a) / a of the one step, through the cut-off at 0.01
    assert np.max(np.abs(_one_step_phi(a) / (-np.expm1(-a) / a) - 1.0)) < 1e-9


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
    knee = 0.1
    bw = (float(i[0]) + knee) / (1.0 + knee)
    zeros, far = np.zeros(n), np.full(n, np.inf)
    band = np.full(n, 10.0, f32)
    ref32, drift = np.zeros(n, f32), np.zeros(n, f32)

    def expected(a: float, steps: int) -> float:
        lv = float(la[0])
        for _ in range(steps):
            lv = float(x0[0]) + (lv - float(x0[0])) * math.exp(-a)
        return lv

    # one step: the series (a < 0.5, no sub-steps) and the exponential (a >= 0.5, a frame with sub-steps, in
    # which a static pixel far from its thresholds is quiet and exact in one step)
    for a_max, fn in ((0.3, K._pass_one_s), (3.57e-3 * 2 * math.pi * 383.0, K._pass_one_em)):
        out = np.zeros(n)
        fn(i, 1.0, knee, a_max, 3.0, 4.0, 1e-3, 0.0, 100.0, i, x0, la, x1, ref32, band, band, zeros, drift, far, out)
        np.testing.assert_allclose(out, expected(a_max * bw, 1), rtol=0, atol=1e-13)


@njit(cache=False, fastmath=K._FM, error_model="numpy")
def _drifts_as_the_walk(idx, key, leak_rate, cpos, ev_count, jitter):
    out = np.empty(idx.shape[0])
    for jj in range(idx.shape[0]):
        p = idx[jj]
        cp = float(cpos[p])  # the walk's argument types (a float32: numba's float() keeps it)
        out[jj] = K._leak_drift(key, p, np.int64(ev_count[p]) + 1, leak_rate[p], cp, jitter)
    return out


def test_walk_preparations_match_the_draws_bit_for_bit():
    """The walk loads what _next_drifts and _walk_chains computed beforehand: they must be its own values.

    Drifts: equal to ``_leak_drift`` at the pixel's next event (jitter on and off, a pixel without leak).
    Filter: the walk gives the same events and state when it computes every sub-step itself (chains
    marked absent) as when it loads them, on pixels with differing intensities, lags and counts.
    """
    rng = np.random.default_rng(3)
    n = 300
    idx = np.sort(rng.choice(2 * n, n, replace=False)).astype(np.int32)
    m = 2 * n
    rate = rng.uniform(0.1, 1.0, m).astype(np.float32)
    rate[idx[5]] = 0.0
    cpos = rng.uniform(0.1, 0.3, m).astype(np.float32)
    evc = rng.integers(0, 50, m).astype(np.uint32)
    key = np.uint64(0x1234567)
    for jitter in (0.0, 0.3):
        dn = np.zeros(m)
        K._next_drifts(idx, 0, n, key, rate, cpos, evc, jitter, dn, np.zeros((8, m)))
        assert np.array_equal(dn[:n], _drifts_as_the_walk(idx, key, rate, cpos, evc, jitter))

    f32 = np.float32
    f0 = rng.uniform(0.0, 1.3, m).astype(f32)
    f1 = (f0 * np.exp(rng.normal(0.0, 0.8, m))).astype(f32)
    for cap in (4, 16):  # 16: pixels beyond the chains' 8 sub-steps are computed in the walk either way
        cfg = dataclasses.replace(SimulatorConfig(), cutoff_hz=383.0, filter_substep_fraction=1.0,
                                  max_filter_substeps=cap, shot_noise_rate_hz=20.0, refractory_us=200.0)
        sim = EventSimulator(m, 1, cfg, seed=5)
        sim.feed(f0[None], 0)
        st = {k: v for k, v in sim.state.items() if isinstance(v, np.ndarray)}
        st["lpf"] = (st["x_prev"] + rng.normal(0.0, 0.3, m)).astype(f32)  # lags of both signs
        pp, prm = sim._pix, sim._prm
        knee, omega0 = prm[K.PRM["knee"]], prm[K.PRM["omega0"]]
        t1 = 3570
        dt = t1 * 1e-6
        x1 = np.array([K.lin_log(float(v), knee, prm[K.PRM["log_knee"]], prm[K.PRM["log_floor"]]) for v in f1])
        counts = np.array([K._substeps(float(st["i_prev"][p]), float(f1[p]), knee, 1.0 / (1.0 + knee), dt * omega0,
                                       dt, omega0, 1.0, cap)[0] for p in idx])
        assert {1, 2, 4} <= set(counts.astype(int).tolist()) and (cap == 4 or counts.max() > 8)
        results = []
        for chains in (True, False):
            s = {k: v.copy() for k, v in st.items()}
            lw = np.zeros((9, m))
            K._walk_chains(idx, 0, n, f1, prm, dt, s["i_prev"], s["x_prev"], s["lpf"], x1, np.zeros((8, m)), lw)
            assert np.array_equal(lw[8, :n] == 1.0, counts <= 8)
            if not chains:
                lw[8] = 0.0
            buf_t, buf_pix, buf_p = np.zeros(1 << 16, np.int64), np.zeros(1 << 16, np.int32), np.zeros(1 << 16, np.int8)
            fill, stop = K._walk_pixels(idx, 0, n, f1, 0, t1, prm, sim._key, pp.cpos, pp.cneg, pp.leak_rate,
                                        pp.noise_rate, pp.p_on, pp.flags, s["i_prev"], s["x_prev"], s["lpf"], s["ref"],
                                        s["t_ref"], s["drift"], s["refr_until"], s["noise_next"], s["noise_count"],
                                        s["ev_count"], x1, np.zeros(m), lw, 0, 1 << 16, 0, buf_t, buf_pix, buf_p)
            assert stop == -1 and fill > 100
            results.append((buf_t[:fill], buf_pix[:fill], buf_p[:fill], s))
        (t_a, x_a, p_a, s_a), (t_b, x_b, p_b, s_b) = results
        assert np.array_equal(t_a, t_b) and np.array_equal(x_a, x_b) and np.array_equal(p_a, p_b)
        for k in s_a:
            assert np.array_equal(s_a[k], s_b[k], equal_nan=True), k


def test_walk_list_skips_quiet_words_and_lists_every_other_pixel():
    """``_walk_list`` (eight flags a word) equals the plain per-pixel gathering, for any range and density."""
    rng = np.random.default_rng(5)
    n = 8 * 50 + 3  # a tail that is not a whole word
    buf = np.ones(-(-n // 8) * 8, np.uint8)  # padded to whole words, as the engine allocates it
    s_ok = buf[:n]
    for density in (0.0, 0.01, 0.06, 0.5, 1.0):
        s_ok[:] = rng.random(n) >= density
        s_ok[40:56] = 1  # two whole quiet words
        for q0, q1, lo in ((0, n, 0), (3, n, 0), (13, 200, 5), (16, 24, 16), (17, 22, 0), (n, n, 0)):
            s_idx = np.full(n + 8, -1, np.int32)
            end = K._walk_list(buf, s_idx, q0, q1, lo)
            want = np.flatnonzero(s_ok[q0:q1] == 0) + q0
            assert end == lo + len(want)
            np.testing.assert_array_equal(s_idx[lo:end], want)
