"""EPBA / EMBA: spline and residual Jacobians against finite differences, LM recovery on a noise-free
synthetic problem, the Schur step against a dense solve, the Poisson solve, the event budget."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.epba import kernels as K
from baselines.epba import solve as S
from baselines.epba.events import load_events, pair_previous, select_pixels
from baselines.epba.spline import knot_times, retract, spline_eval
from baselines.epba.synthetic import make_synthetic, perturb
from panoscan.geometry import so3_exp, so3_log


@pytest.fixture(scope="module")
def syn():
    return make_synthetic(n_events=30000, H=24, W=48, seed=3)


def _act(syn):
    pb = syn.problem
    return S.active_pixels(S.project_events(pb, syn.R_true)[0], pb.shape, 5)


def test_spline_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    knots = knot_times(0, 400_000, 0.1)
    R = so3_exp(rng.normal(scale=0.4, size=(len(knots), 3)))
    tq = rng.uniform(0, 400_000, 50)
    Rq, seg, A, B = spline_eval(knots, R, tq)
    eps = 1e-6
    for knot in (1, 2):
        for c in range(3):
            d = np.zeros((len(knots), 3))
            d[knot, c] = eps
            Rp = spline_eval(knots, retract(R, d), tq, jacobians=False)[0]
            Rm = spline_eval(knots, retract(R, -d), tq, jacobians=False)[0]
            # world-frame perturbation of R(t): Log(R' R^T) / eps
            fd = (so3_log(Rp @ np.swapaxes(Rq, 1, 2)) - so3_log(Rm @ np.swapaxes(Rq, 1, 2))) / (2 * eps)
            an = np.where((seg == knot)[:, None], A[:, :, c], 0.0) + np.where((seg + 1 == knot)[:, None], B[:, :, c], 0.0)
            assert np.abs(fd - an).max() < 1e-7
    # the spline interpolates its knots and equals slerp between them
    Rk = spline_eval(knots, R, knots.astype(float), jacobians=False)[0]
    assert np.abs(Rk - R).max() < 1e-12


def _epba_rows(pb, lin, kvar, nr, act):
    """Dense J of EPBA through the matrix-free product (mode 0) applied to unit vectors."""
    H, W = pb.shape
    act_flat = np.flatnonzero(act.ravel() >= 0)
    n = nr + len(act_flat)
    J = np.zeros((len(lin["pairs"]), n))
    nb = lin["A"].shape[0]
    for i in range(n):
        vk = np.zeros((len(pb.knots_us), 3))
        vm = np.zeros(H * W)
        if i < nr:
            vk[1 + i // 3, i % 3] = 1.0
        else:
            vm[act_flat[i - nr]] = 1.0
        seg = lin["seg"]
        theta = np.einsum("bij,bj->bi", lin["A"], vk[seg]) + np.einsum("bij,bj->bi", lin["B"], vk[seg + 1])
        y = np.zeros(len(lin["pairs"]))
        K.epba_apply(lin["pairs"], pb.ev.prev, lin["w"], lin["base"], lin["frac"], lin["g"], pb.ev.batch, W,
                     np.ascontiguousarray(theta), vm, np.zeros(H * W), np.zeros((nb, 3)), y, 0)
        J[:, i] = y
    return J


def test_epba_jacobian_matches_finite_differences(syn):
    pb = syn.problem
    act = _act(syn)
    rng = np.random.default_rng(1)
    R = perturb(syn.R_true, 0.2, rng)
    M = np.where(act >= 0, syn.M_true + 0.05 * rng.standard_normal(act.shape), 0.0)
    lin = S.epba_evaluate(pb, R, M, act)
    kvar, nr = S._kvar(len(pb.knots_us), False)
    J = _epba_rows(pb, lin, kvar, nr, act)
    eps = 1e-6
    for i in (0, 4, 3 * 4 + 2, nr + 3, nr + 40):  # rotations of knots 1, 2, 5 and two map pixels
        if i < nr:
            d = np.zeros((len(pb.knots_us), 3))
            d[1 + i // 3, i % 3] = eps
            lp = S.epba_evaluate(pb, retract(R, d), M, act)
            lm = S.epba_evaluate(pb, retract(R, -d), M, act)
        else:
            dm = np.zeros(act.size)
            dm[np.flatnonzero(act.ravel() >= 0)[i - nr]] = eps
            lp = S.epba_evaluate(pb, R, M + dm.reshape(act.shape), act)
            lm = S.epba_evaluate(pb, R, M - dm.reshape(act.shape), act)
        assert np.array_equal(lp["pairs"], lin["pairs"]) and np.array_equal(lm["pairs"], lin["pairs"])
        fd = (lp["r"] - lm["r"]) / (2 * eps)
        assert np.abs(fd).max() > 1e-3  # the column is not trivially zero
        assert np.abs(fd - J[:, i]).max() < 1e-6 * max(1.0, np.abs(fd).max())
    # the Gauss-Newton matvec and the block diagonal agree with the dense J
    grad, matvec, dmap, blocks = S._epba_ops(pb, lin, act, kvar, nr, 0.0)
    Hd = J.T @ J
    n_act = Hd.shape[0] - nr
    Hd[nr:, nr:] += lin["wg"] / n_act ** 2
    x = rng.standard_normal(Hd.shape[0])
    assert np.allclose(matvec(x), Hd @ x, rtol=1e-10, atol=1e-10)
    assert np.allclose(np.concatenate([np.einsum("kii->ki", blocks).ravel(), dmap]), np.diag(Hd), rtol=1e-10)
    g = J.T @ lin["r"]
    g[nr:] += lin["wg"] / n_act * lin["mvals"].mean()
    assert np.allclose(grad, g, rtol=1e-10, atol=1e-12)


def test_epba_lm_recovers_rotations_and_map_noise_free(syn):
    pb = syn.problem
    act = _act(syn)
    R0 = perturb(syn.R_true, 0.5, np.random.default_rng(2))
    res = S.epba_solve(pb, R0, act, S.LMOptions(max_iter=15, cg_tol=1e-10, cg_maxiter=1000, rel_tol=1e-9))
    err0 = np.degrees(np.linalg.norm(so3_log(R0 @ np.swapaxes(syn.R_true, 1, 2)), axis=1)).max()
    err = np.degrees(np.linalg.norm(so3_log(res.R @ np.swapaxes(syn.R_true, 1, 2)), axis=1)).max()
    assert err0 > 0.5 and err < 1e-8
    on = act >= 0
    dm = res.map[on] - syn.M_true[on]
    assert np.abs(dm - dm.mean()).max() < 1e-8  # the map up to its (gauge-fixed) offset
    assert abs(res.map[on].mean()) < 1e-8  # the gauge term pins the offset at mean zero
    assert res.rms < 1e-9


def _emba_dense(pb, lin, kvar, nr, alpha):
    P = len(lin["ks"])
    n_act = lin["Gv"].shape[0]
    J = np.zeros((P, nr + 2 * n_act))
    bk = lin["ks"] // pb.ev.batch
    bp = pb.ev.prev[lin["ks"]] // pb.ev.batch
    seg, A, B = lin["seg"], lin["A"], lin["B"]
    for knot in range(1, len(pb.knots_us)):
        col = np.zeros((P, 3))
        for bb, gg in ((bk, lin["gks"]), (bp, lin["gps"])):
            m = seg[bb] == knot
            col[m] += np.einsum("ni,nij->nj", gg[m], A[bb[m]])
            m = seg[bb] + 1 == knot
            col[m] += np.einsum("ni,nij->nj", gg[m], B[bb[m]])
        J[:, kvar[knot]:kvar[knot] + 3] = col
    J[np.arange(P), nr + 2 * lin["nn"]] = -lin["dps"][:, 0]
    J[np.arange(P), nr + 2 * lin["nn"] + 1] = -lin["dps"][:, 1]
    return J


def test_emba_jacobian_and_schur_step_match_dense(syn):
    pb = syn.problem
    act = _act(syn)
    rng = np.random.default_rng(4)
    R = perturb(syn.R_true, 0.2, rng)
    G = 0.1 * rng.standard_normal((*act.shape, 2))
    alpha = 5.0
    lin = S.emba_evaluate(pb, R, G, act, alpha=alpha)
    kvar, nr = S._kvar(len(pb.knots_us), False)
    J = _emba_dense(pb, lin, kvar, nr, alpha)
    eps = 1e-6
    for i in (0, 5, 3 * 6 + 1):
        d = np.zeros((len(pb.knots_us), 3))
        d[1 + i // 3, i % 3] = eps
        lp, lm = S.emba_evaluate(pb, retract(R, d), G, act), S.emba_evaluate(pb, retract(R, -d), G, act)
        assert np.array_equal(lp["ks"], lin["ks"]) and np.array_equal(lm["ks"], lin["ks"])
        fd = (lp["r"] - lm["r"]) / (2 * eps)
        assert np.abs(fd).max() > 1e-3 and np.abs(fd - J[:, i]).max() < 1e-6
    n_act = lin["Gv"].shape[0]
    on = np.flatnonzero(act.ravel() >= 0)
    for m in (3, 17):  # the map columns: G of one pixel
        Gp = G.copy().reshape(-1, 2)
        Gp[on[m], 0] += eps
        Gm = G.copy().reshape(-1, 2)
        Gm[on[m], 0] -= eps
        fd = (S.emba_evaluate(pb, R, Gp.reshape(G.shape), act)["r"] - S.emba_evaluate(pb, R, Gm.reshape(G.shape), act)["r"]) / (2 * eps)
        assert np.abs(fd - J[:, nr + 2 * m]).max() < 1e-7
    H = J.T @ J
    H[nr:, nr:] += alpha * np.eye(2 * n_act)
    g = J.T @ lin["r"]
    g[nr:] += alpha * lin["Gv"].ravel()
    for lam in (1e-3, 1.0):
        dx = np.linalg.solve(H + lam * np.diag(np.diag(H)), -g)
        dR, dG = S.emba_step(pb, lin, kvar, nr, alpha, lam)
        assert np.abs(dR - dx[:nr]).max() < 1e-9 * max(1.0, np.abs(dx).max())
        assert np.abs(dG.ravel() - dx[nr:]).max() < 1e-9 * max(1.0, np.abs(dx).max())


def test_emba_lm_lowers_its_cost_and_recovers_the_gradients(syn):
    pb = syn.problem
    act = _act(syn)
    # map only at the true rotations: G matches the true map's gradients where the pairs constrain them
    res = S.emba_solve(pb, syn.R_true, act, S.LMOptions(fix_rotations=True), alpha=1e-3)
    on = act >= 0
    gu = (np.roll(syn.M_true, -1, 1) - np.roll(syn.M_true, 1, 1)) / 2
    assert np.corrcoef(res.map[on][:, 0], gu[on])[0, 1] > 0.9
    R0 = perturb(syn.R_true, 0.3, np.random.default_rng(5))
    r0 = S.emba_solve(pb, R0, act, S.LMOptions(fix_rotations=True), alpha=1e-3)
    r1 = S.emba_solve(pb, R0, act, S.LMOptions(max_iter=20), alpha=1e-3)
    assert r1.cost < r0.cost and r1.rms < r0.rms


def test_poisson_periodic_recovers_a_smooth_map():
    H, W = 48, 96
    v = (np.arange(H)[:, None] + 0.5) / H
    u = (np.arange(W)[None, :] + 0.5) / W
    L = np.cos(2 * np.pi * u) * np.cos(np.pi * v) + 0.5 * np.sin(4 * np.pi * u)
    G = np.zeros((H, W, 2))
    G[:, :, 0] = (np.roll(L, -1, 1) - np.roll(L, 1, 1)) / 2
    G[1:-1, :, 1] = (L[2:] - L[:-2]) / 2
    G[0, :, 1] = L[1] - L[0]
    G[-1, :, 1] = L[-1] - L[-2]
    Lr = S.poisson_periodic(G)
    assert abs(Lr.mean()) < 1e-10
    assert np.abs(Lr - (L - L.mean())).max() < 0.01
    assert np.allclose(S.poisson_periodic(np.zeros((H, W, 2))), 0)


def test_event_budget_keeps_whole_pixels_and_exact_pairs():
    rng = np.random.default_rng(0)
    n, w, h = 20000, 16, 12
    dt = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")])
    ev = np.zeros(n, dt)
    ev["x"], ev["y"] = rng.integers(0, w, n), rng.integers(0, h, n)
    ev["t"] = np.sort(rng.integers(0, 10**6, n))
    ev["p"] = rng.choice([-1, 1], n)
    full = load_events(ev, w, h)
    sub = load_events(ev, w, h, budget=5000, seed=1)
    assert full.n == n and 4000 < sub.n <= 5000
    kept = np.unique(sub.pix)
    pix_all = ev["y"].astype(np.int64) * w + ev["x"]
    assert sub.n == np.isin(pix_all, kept).sum()  # every event of a kept pixel
    # the previous event of every kept event is its true predecessor at that pixel
    for k in rng.choice(sub.n, 50, replace=False):
        j = sub.prev[k]
        same = np.flatnonzero((pix_all == sub.pix[k]) & (ev["t"] < sub.t[k]))
        if j < 0:
            assert len(same) == 0 or ev["t"][same].max() == sub.t[k]
        else:
            assert sub.t[j] == ev["t"][same].max() and sub.pix[j] == sub.pix[k]
    assert np.array_equal(pair_previous(np.array([3, 1, 3, 3], np.int32), 4), [-1, -1, 0, 2])
    assert select_pixels(np.array([5, 0, 7]), 0).tolist() == [True, False, True]


def test_projection_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    bear = rng.standard_normal((10, 3))
    bear /= np.linalg.norm(bear, axis=1, keepdims=True)
    pix = np.arange(10, dtype=np.int32)
    R = so3_exp(rng.normal(size=(1, 3)))
    uv = np.empty((10, 2))
    Jp = np.empty((10, 2, 3))
    K.project(bear, pix, R, 100, 64, 128, uv, Jp)
    eps = 1e-7
    for c in range(3):
        d = np.zeros(3)
        d[c] = eps
        up, um = np.empty((10, 2)), np.empty((10, 2))
        K.project(bear, pix, so3_exp(d)[None] @ R, 100, 64, 128, up, np.empty((10, 2, 3)))
        K.project(bear, pix, so3_exp(-d)[None] @ R, 100, 64, 128, um, np.empty((10, 2, 3)))
        du = up - um
        du[:, 0] = (du[:, 0] + 64) % 128 - 64
        assert np.abs(du / (2 * eps) - Jp[:, :, c]).max() < 1e-5


def test_display_normalisation_is_documented_behaviour():
    L = np.log(np.linspace(0.01, 1, 100)).reshape(10, 10)
    m = np.ones((10, 10), bool)
    out = S.to_display(L, m, anchor="percentile", percentile=100, gamma=1.0)
    assert np.allclose(out, np.exp(L), atol=1e-6)  # linear, anchored at the maximum
    out2 = S.to_display(L + 3.0, m, anchor="percentile", percentile=100, gamma=1.0)
    assert np.allclose(out, out2, atol=1e-6)  # the log map's offset is removed
    med = S.to_display(L + 3.0, m, gamma=2.0)
    assert abs(float(np.median(med)) - 0.5) < 0.01 and np.allclose(med, S.to_display(L, m, gamma=2.0))
    tail = L.copy()
    tail[0, :3] = 40.0  # a few wild pixels move the percentile anchor, not the median one
    assert np.abs(S.to_display(tail, m, gamma=2.0)[1:] - med[1:]).max() < 0.03
    with pytest.raises(Exception, match="anchor"):
        S.to_display(L, m, anchor="max")


def test_map_block_assembly_and_lu_preconditioned_step(syn):
    pb = syn.problem
    act = _act(syn)
    rng = np.random.default_rng(6)
    R = perturb(syn.R_true, 0.2, rng)
    M = np.where(act >= 0, syn.M_true, 0.0)
    lin = S.epba_evaluate(pb, R, M, act, smooth=0.3)
    kvar, nr = S._kvar(len(pb.knots_us), False)
    J = _epba_rows(pb, lin, kvar, nr, act)
    n = lin["n_act"]
    data, idx, ptr = K.epba_map_block(lin["pairs"], pb.ev.prev, lin["w"], lin["base"], lin["frac"], pb.shape[1],
                                      act.ravel().astype(np.int64), n)
    import scipy.sparse as sp

    Hmm = sp.csr_matrix((data, idx, ptr), shape=(n, n)).toarray()
    assert np.allclose(Hmm, (J.T @ J)[nr:, nr:], atol=1e-12)
    # both preconditioners reach the same step as a dense solve (smoothness and gauge included)
    grad, matvec, dmap, blocks = S._epba_ops(pb, lin, act, kvar, nr, 0.3)
    Hd = np.stack([matvec(e) for e in np.eye(nr + n)], axis=1)
    D = np.concatenate([np.einsum("kii->ki", blocks).ravel(), dmap])
    lam = 1e-2
    dx = np.linalg.solve(Hd + lam * np.diag(np.maximum(D, 1e-9 * D.max())), -grad)
    for pre in ("lu", "jacobi"):
        step, info = S.epba_step(pb, lin, act, kvar, nr, lam, S.LMOptions(precond=pre, cg_tol=1e-12,
                                                                          cg_maxiter=5000), 0.3)
        assert np.abs(step - dx).max() < 1e-6 * np.abs(dx).max(), pre
        if pre == "lu":
            n_lu = info["cg"]
        else:
            assert info["cg"] > n_lu  # the exact map block saves iterations
