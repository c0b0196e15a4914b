"""Numba kernels of the pixel model: pure functions on flat per-pixel arrays (state arrays updated in place).

Everything random after construction comes from a counter-based hash of (scene key, pixel index, counter,
stream), never from a sequential generator, so a pixel's behaviour depends only on its own inputs: results
are the same whatever the chunking of the frames, the number of threads or the order of the pixels.

Per pixel and frame interval (t0, t1] the kernel

1. converts the new frame to the photoreceptor input ``X = lin_log(I)`` and interpolates X (and I)
   linearly in time between the two frames;
2. low-pass filters it with the exact first-order update for a linearly varying input
   (``L1 = X1 - (X1 - X0) (1 - e^-a) / a + (L0 - X0) e^-a``, ``a = dt / tau(I)``), in ``n`` equal sub-steps
   when ``dt`` exceeds ``filter_substep_fraction * tau``; the filtered signal is linear within a sub-step;
3. walks the interval event by event: the next threshold crossing of ``L(t) - ref(t)`` (both linear in t,
   the reference drifting down with the leak), the next shot-noise candidate, and the end of a refractory
   period, whichever comes first.

Shot noise is drawn by thinning: candidates form a Poisson process at the pixel's highest possible rate
(exponential gaps), and a candidate at time t is kept with probability ``rate(I(t)) / max rate``, I(t)
interpolated linearly between the frames: an exact Poisson process with the intensity-dependent rate.

The state is written back only where it changed: a pixel without events only stores its new signal, so
the common case costs a few loads, one log and three stores. A vectorised pass over a block takes one
filter step for every pixel and decides which pixels cannot have an event in the interval (:func:`_pass_one`:
the signal at t1, or for a pixel with sub-steps the range its sub-steps cannot leave, inside the threshold
band) and commits those; only the others are walked. A quiet pixel with sub-steps needs only its signal at
t1, which the one step gives within ``filter_quiet_tolerance`` where its error bound allows (else it is
walked with its sub-steps): that spares the vectorised sub-steps of the ~95 % of pixels that are quiet.

Layout (:func:`run_blocks`): the pixels are split into blocks (contiguous ranges); a block goes through all
the frames of a chunk before the next block starts, so its state stays in the cache, and blocks are
independent, so the caller runs them in any number of threads (the kernels release the GIL). Events are
written to per-block buffers, with each frame's end recorded; :func:`gather_frames` merges them per frame.
A block whose buffer fills up stops *before* the pixel that did not fit (that pixel's state is not
written), so the caller can grow the buffers and resume. Event times are rounded to the nearest
microsecond and clamped into (t0, t1], so the events of one interval all come before those of the next.

Sub-step arithmetic (frames with ``dt * omega0 > filter_substep_fraction``): the sub-step count, its
reciprocal, the bandwidth at each sub-step's middle and the sub-step length are computed the same way in
the walk and its vectorised preparation (:func:`_walk_chains`), and the one step the same way in the pass
and the walk; the filter coefficient ``e^-a`` above the series' range (a >= 0.5) is :func:`_exp_neg`
(within 1.5 ulp of ``math.exp``, vectorisable).
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types, uint64
from numba.extending import intrinsic

__all__ = ["PRM", "FLAG_DEAD", "FLAG_HOT", "run_blocks", "init_pixels", "gather_frames", "first_nonfinite", "lin_log",
           "uniform01"]

#: Indices into the float64 parameter vector handed to the kernels.
#: ``walk_all`` (verification only) walks every pixel, which the vectorised passes must only speed up.
PRM = dict(scale=0, knee=1, log_knee=2, omega0=3, substep_frac=4, max_substeps=5, shot_k=6, shot_smax=7,
           refractory_s=8, leak_jitter=9, log_floor=10, leak_on=11, noise_on=12, inv_knee=13, walk_all=14,
           quiet_tol=15)

FLAG_DEAD = np.uint8(1)
FLAG_HOT = np.uint8(2)

# Hash streams (one per kind of random draw).
_S_NOISE_EXP = 1
_S_NOISE_POL = 2
_S_LEAK_A = 3
_S_LEAK_B = 4
_S_NOISE_ACCEPT = 5

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G1 = np.uint64(0x9E3779B97F4A7C15)
_G2 = np.uint64(0xD1B54A32D192ED03)
_G3 = np.uint64(0x8CB92BA72F3D8DD7)
_SH30 = np.uint64(30)
_SH27 = np.uint64(27)
_SH31 = np.uint64(31)
_SH11 = np.uint64(11)
_TWO_M53 = 2.0 ** -53

# Fast-math flags that keep results reproducible (no reassociation: the same code gives bit-identical
# results on every call, whatever the chunking).
_FM = {"nsz", "arcp", "contract"}
_INF = np.inf


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _mix(z):
    z = (z ^ (z >> _SH30)) * _M1
    z = (z ^ (z >> _SH27)) * _M2
    return z ^ (z >> _SH31)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def uniform01(key, pixel, counter, stream):
    """A uniform number in (0, 1] from the hash of (key, pixel, counter, stream)."""
    z = _mix(key ^ (uint64(pixel) * _G1))
    z = _mix(z ^ (uint64(counter) * _G2) ^ (uint64(stream) * _G3))
    return (float(z >> _SH11) + 1.0) * _TWO_M53


@intrinsic
def _f32_bits(typingctx, x):
    """The bits of a float32 as an int32 (a no-op bitcast)."""
    sig = types.int32(types.float32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return sig, codegen


@intrinsic
def _bits_f32(typingctx, x):
    """An int32's bits as a float32 (a no-op bitcast)."""
    sig = types.float32(types.int32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return sig, codegen


@intrinsic
def _f64_bits(typingctx, x):
    """The bits of a float64 as an int64 (a no-op bitcast)."""
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


@intrinsic
def _bits_f64(typingctx, x):
    """An int64's bits as a float64 (a no-op bitcast)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


_LN2 = 0.6931471805599453
_LN2_HI = 6.93147180369123816490e-01  # ln 2 split so that k * _LN2_HI is exact (fdlibm)
_LN2_LO = 1.90821492927058770002e-10
_ROUND = 6755399441055744.0  # 1.5 * 2^52: adding it rounds to an integer, kept in the low mantissa bits


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _exp_reduce(a):
    """``(r, 2^k)`` with ``-a = k ln 2 + r``, |r| <= ln(2) / 2 (``-a`` clamped at -708); branch-free.

    ``k`` is rounded by adding 1.5 * 2^52 and ``2^k`` built from its bits: the common part of the
    exponentials below, which differ only in their series for ``e^r``.
    """
    z = -a if a < 708.0 else -708.0
    kd = z * 1.4426950408889634 + _ROUND
    k = kd - _ROUND
    r = (z - k * _LN2_HI) - k * _LN2_LO
    return r, _bits_f64((_f64_bits(kd) + np.int64(1023)) << np.int64(52))


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _exp_tail8(p, r):
    """The last eight Horner steps of ``e^r``'s Taylor series (1/7! .. 1), continuing from ``p``."""
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    return p * r + 1.0


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _exp_neg(a):
    """``e^-a`` for ``a > -708`` (relative error < 3e-16; e^-708 beyond a = 708); branch-free, vectorisable.

    :func:`_exp_reduce`, then ``e^r`` by its Taylor series to r^12.
    """
    r, scale = _exp_reduce(a)
    p = 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    return _exp_tail8(p, r) * scale


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _exp_neg8(a):
    """``e^-a`` for ``a >= 0`` to 3e-10 relative (:func:`_exp_neg` with the series to r^8): the one filter step's.

    Enough for a signal stored in float32 (6e-8) and cheaper in the pass that evaluates it for every pixel.
    """
    r, scale = _exp_reduce(a)
    return _exp_tail8(1.0 / 40320.0, r) * scale


_SQRT2_BITS = np.int64(0x3FF6A09E667F3BCD)
_MANT64 = np.int64(0x000FFFFFFFFFFFFF)
_ONE64 = np.int64(0x3FF0000000000000)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _log_u(u):
    """Natural log of ``u`` in [2^-1022, 1] (the draws of :func:`uniform01`); relative error < 1e-15.

    The per-event draws (noise intervals, leak jitter) use it instead of libm's log, which is a call LLVM
    cannot schedule around. ``u = m 2^e`` with m in [sqrt(1/2), sqrt(2)); ``log m = 2 atanh(z)``,
    ``z = (m - 1) / (m + 1)`` (|z| < 0.172), by its series to z^23.
    """
    b = _f64_bits(u)
    mb = (b & _MANT64) | _ONE64
    big = np.int64(1) if mb > _SQRT2_BITS else np.int64(0)
    mb = mb - (big << np.int64(52))
    e = float((b >> np.int64(52)) - np.int64(1023) + big)
    m = _bits_f64(mb)
    z = (m - 1.0) / (m + 1.0)
    z2 = z * z
    q = 1.0 / 23.0
    q = q * z2 + 1.0 / 21.0
    q = q * z2 + 1.0 / 19.0
    q = q * z2 + 1.0 / 17.0
    q = q * z2 + 1.0 / 15.0
    q = q * z2 + 1.0 / 13.0
    q = q * z2 + 1.0 / 11.0
    q = q * z2 + 1.0 / 9.0
    q = q * z2 + 1.0 / 7.0
    q = q * z2 + 1.0 / 5.0
    q = q * z2 + 1.0 / 3.0
    return e * _LN2_HI + (e * _LN2_LO + 2.0 * z * (1.0 + z2 * q))


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _cos_2pi(u):
    """``cos(2 pi u)`` for ``u`` in [0, 1] (absolute error < 1e-15): folded to [0, pi/2], series to t^20."""
    y = u if u <= 0.5 else 1.0 - u  # cos is symmetric about u = 0.5: y in [0, 0.5]
    neg = y > 0.25
    y = 0.5 - y if neg else y  # cos(2 pi y) = -cos(2 pi (0.5 - y)): y in [0, 0.25]
    t = 2.0 * math.pi * y
    t2 = t * t
    c = -1.0 / 2432902008176640000.0
    c = c * t2 + 1.0 / 6402373705728000.0
    c = c * t2 - 1.0 / 20922789888000.0
    c = c * t2 + 1.0 / 87178291200.0
    c = c * t2 - 1.0 / 479001600.0
    c = c * t2 + 1.0 / 3628800.0
    c = c * t2 - 1.0 / 40320.0
    c = c * t2 + 1.0 / 720.0
    c = c * t2 - 1.0 / 24.0
    c = c * t2 + 0.5
    c = 1.0 - t2 * c
    return -c if neg else c


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _log_f32(v):
    """Natural log of a positive normal float32, in float64 (abs. error < 2e-11); branch-free, vectorisable.

    ``v = m 2^e`` with m in [sqrt(1/2), sqrt(2)); ``log m = 2 atanh(z)``, ``z = (m - 1) / (m + 1)``, by its
    series to z^11 (|z| < 0.172). Zero and subnormals give about -88 (callers floor or replace that).
    """
    b = _f32_bits(v)
    mb = (b & np.int32(0x7FFFFF)) | np.int32(0x3F800000)
    big = np.int32(1) if mb > np.int32(0x3FB504F3) else np.int32(0)
    mb = mb - (big << np.int32(23))
    e = (b >> np.int32(23)) - np.int32(127) + big
    m = np.float64(_bits_f32(mb))
    z = (m - 1.0) / (m + 1.0)
    z2 = z * z
    poly = 1.0 + z2 * (1.0 / 3.0 + z2 * (1.0 / 5.0 + z2 * (1.0 / 7.0 + z2 * (1.0 / 9.0 + z2 * (1.0 / 11.0)))))
    return e * _LN2 + 2.0 * z * poly


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def lin_log(i, knee, log_knee, log_floor):
    """Lin-log photoreceptor input of a sensor intensity ``i >= 0`` (float64 result).

    ``log(i)`` above the knee, the tangent ``log(knee) + (i - knee) / knee`` below it; ``knee == 0``: pure
    log with ``i`` floored at ``exp(log_floor)``. (The log is of ``i`` rounded to float32.)
    """
    ln = _log_f32(np.float32(i))
    if knee > 0.0:
        return ln if i >= knee else log_knee + (i - knee) * (1.0 / knee)
    return ln if ln > log_floor else log_floor


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _bandwidth(i, knee):
    """Relative photoreceptor bandwidth at sensor intensity ``i``: min(1, (i + knee) / (1 + knee))."""
    f = (i + knee) / (1.0 + knee)
    return f if f < 1.0 else 1.0


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _leak_drift(key, p, ec, leak_rate, thr, jitter):
    """Reference drift speed (log units / s) after the pixel's ``ec``-th event (0: the start)."""
    if leak_rate <= 0.0:
        return 0.0
    d = leak_rate * thr
    if jitter > 0.0:
        u1 = uniform01(key, p, ec, _S_LEAK_A)
        u2 = uniform01(key, p, ec, _S_LEAK_B)
        z = math.sqrt(-2.0 * _log_u(u1)) * _cos_2pi(u2)  # Box-Muller
        d = d * _exp_neg(jitter * z - 0.5 * jitter * jitter)
    return d


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _phi_series(a):
    """``(1 - e^-a) / a`` by its Taylor series to a^9 (error < 3e-11 for 0 <= a < 0.5; Horner, vectorisable).

    The one place of the series: the vectorised passes and the walk must evaluate it operation for
    operation alike (inlined, it takes each caller's fast-math flags).
    """
    phi = 1.0 / 3628800.0
    phi = phi * -a + 1.0 / 362880.0
    phi = phi * -a + 1.0 / 40320.0
    phi = phi * -a + 1.0 / 5040.0
    phi = phi * -a + 1.0 / 720.0
    phi = phi * -a + 1.0 / 120.0
    phi = phi * -a + 1.0 / 24.0
    phi = phi * -a + 1.0 / 6.0
    phi = phi * -a + 0.5
    return phi * -a + 1.0


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _filter_coeffs(a):
    """``(e^-a, (1 - e^-a) / a)`` for ``a >= 0``; a series below 0.5 (error < 3e-11), :func:`_exp_neg` above."""
    if a < 0.5:
        phi = _phi_series(a)
        return 1.0 - a * phi, phi
    e = _exp_neg(a)
    return e, (1.0 - e) / a


@njit(cache=True, nogil=True, error_model="numpy")
def init_pixels(frame, t0_us, prm, key, cpos, leak_rate, noise_rate, ref_offset,
                i_prev, x_prev, lpf, ref, t_ref, drift, refr_until, noise_next, noise_count, ev_count):
    """Initialise the state from the first frame (``frame`` flat, raw input units).

    ``ref_offset`` (per pixel, in [0, 1)) places the reference ``offset * C+`` below the signal.
    """
    scale = prm[0]
    knee = prm[1]
    log_knee = prm[2]
    log_floor = prm[10]
    jitter = prm[9]
    for p in range(frame.shape[0]):
        i = frame[p] * scale
        if not (i > 0.0):
            i = 0.0
        x = lin_log(i, knee, log_knee, log_floor)
        i_prev[p] = i
        x_prev[p] = x
        lpf[p] = x
        c = cpos[p]
        ref[p] = x - ref_offset[p] * c if c < _INF else x
        t_ref[p] = float(t0_us)
        drift[p] = _leak_drift(key, p, 0, leak_rate[p], cpos[p], jitter)
        refr_until[p] = float(t0_us)
        noise_count[p] = 0
        r = noise_rate[p]
        if r > 0.0:
            noise_next[p] = t0_us - _log_u(uniform01(key, p, 0, _S_NOISE_EXP)) / r * 1e6
        else:
            noise_next[p] = _INF
        ev_count[p] = 0


# The first passes over a block touch few arrays each, so that LLVM vectorises them (its runtime alias
# checks give up beyond a handful of arrays per loop).

# They widen the float32 state with np.float64(): numba's float() of a float32 stays a float32, and
# L0 - x0 of two float32 values is inexact in float32 (the walk computes in float64; the two must agree).

# They take views of one block and index them from 0 (numba then knows the index is not negative and
# emits plain vector loads instead of gathers).

@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _pass_linlog(frame, scale, knee, log_knee, inv_knee, log_floor, s_x1):
    """``s_x1 = lin_log(max(frame * scale, 0))`` (same values as :func:`lin_log`)."""
    for q in range(frame.shape[0]):
        i = frame[q] * scale
        i = i if i > 0.0 else 0.0
        ln = _log_f32(np.float32(i))
        if knee > 0.0:
            s_x1[q] = ln if i >= knee else log_knee + (i - knee) * inv_knee
        else:
            s_x1[q] = ln if ln > log_floor else log_floor


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _pass_band(t1f, s_lb, ref, cpos, cneg, t_ref, drift, noise_next, s_ok, dyn):
    """``s_ok = 1`` where the pixel has no event in the interval.

    That is: the signal ``s_lb`` stays inside the threshold band at t1 (so all along, both being linear),
    there is no noise candidate before t1, the pixel is not refractory (NaN ``ref``) and one filter step
    suffices (NaN ``s_lb`` otherwise).
    """
    for q in range(s_lb.shape[0]):
        rf = float(ref[q])
        quiet = True
        if dyn:
            rf = rf - drift[q] * ((t1f - t_ref[q]) * 1e-6)
            quiet = noise_next[q] > t1f
        diff = s_lb[q] - rf
        s_ok[q] = 1 if (quiet and diff < cpos[q] and diff > -cneg[q]) else 0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _pass_store(frame, scale, s_ok, s_x1, s_lb, i_prev, x_prev, lpf, filt, keep_i):
    """Commit the new signal of the quiet pixels (the others keep their old state for the walk)."""
    for q in range(frame.shape[0]):
        ok = s_ok[q] != 0
        if filt:
            lpf[q] = np.float32(s_lb[q]) if ok else lpf[q]
            x_prev[q] = np.float32(s_x1[q]) if ok else x_prev[q]
        else:
            lpf[q] = np.float32(s_x1[q]) if ok else lpf[q]
        if keep_i:
            i1 = frame[q] * scale
            i_prev[q] = np.float32(i1 if i1 > 0.0 else 0.0) if ok else i_prev[q]


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _n_substeps(amax, inv_frac, max_sub):
    """Sub-steps (a float) of a pixel whose largest filter exponent over the interval is ``amax``."""
    n = np.ceil(amax * inv_frac)
    n = n if n < max_sub else float(max_sub)
    return n if n > 1.0 else 1.0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _substeps(i0, i1, knee, inv1k, a_max, dt, omega0, inv_frac, max_sub):
    """(count, its reciprocal, length, exponent at full bandwidth) of a pixel's sub-steps over (I0, I1).

    One place for the pass's count test, the walk and its preparation, which must agree bit for bit.
    """
    ih = i0 if i0 > i1 else i1
    bwh = (ih + knee) * inv1k
    bwh = bwh if bwh < 1.0 else 1.0
    nsegf = _n_substeps(a_max * bwh, inv_frac, max_sub)
    inv_n = 1.0 / nsegf
    h = dt * inv_n
    return nsegf, inv_n, h, h * omega0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _one_step(use_exp, i0, i1, x0, x1, la, knee, inv1k, a_max):
    """(filtered signal at t1 after one exact step at the middle bandwidth, its exponent a, e^-a).

    The pass and the walk both take it. ``use_exp`` (frames with ``a_max >= 0.5``): ``e^-a`` by
    :func:`_exp_neg8` (3e-10 relative) and ``(1 - e^-a) / a`` from it above ``a = 0.01``, its series to a^3
    below (8e-11): 7e-10 relative at most from 1e-9 to 40 (tested), far below the float32 state's rounding;
    else the series alone (:func:`_phi_series`, a < 0.5).
    """
    bw = (0.5 * (i0 + i1) + knee) * inv1k
    a = a_max * (bw if bw < 1.0 else 1.0)
    if use_exp:
        e = _exp_neg8(a)
        phi = (1.0 - e) / a if a > 0.01 else 1.0 - a * (0.5 - a * (1.0 / 6.0 - a * (1.0 / 24.0)))
    else:
        phi = _phi_series(a)
        e = 1.0 - a * phi
    return x1 - (x1 - x0) * phi + (la - x0) * e, a, e


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _one_step_suffices(b0, b1, x0, x1, a_max, a, quiet_tol):
    """Whether one filter step (exponent ``a`` at the middle bandwidth) is within ``quiet_tol`` of the filter.

    One step at the middle bandwidth is exact while the bandwidth is constant; to first order in the change
    ``da`` of the exponent over the interval its error is ``da dx F(a) / a`` (``dx`` the input's change,
    ``F(a) = (1 - e^-a) / (2a) - (1 - e^-a (1 + a)) / a^2``: ``da dx / 12`` for small ``a``,
    ``da dx / (2 a^2)`` for large), below ``da dx / (12 + 2 a^2)``. ``b0``, ``b1``: the bandwidths at the
    interval's ends. A tolerance of 0 never allows it.
    """
    return quiet_tol > 0.0 and (a_max * abs(b1 - b0)) * abs(x1 - x0) <= quiet_tol * (12.0 + 2.0 * a * a)


#: Margin (log units) of the quiet test of pixels with sub-steps: far above the rounding of their nodes
#: and of the bound's e^-a (their coefficients' errors, ~3e-11, times differences of a few log units).
_HULL_MARGIN = 1e-8


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _pass_one(use_exp, multi, frame, scale, knee, a_max, inv_frac, max_sub, quiet_tol, t0f, t1f, i_prev, x_prev, lpf,
              s_x1, ref, cpos, cneg, t_ref, drift, noise_next, s_lb):
    """One filter step to t1 and the quiet test of every pixel: ``s_lb`` = the new signal of a quiet pixel.

    NaN where the pixel may have an event in the interval (the walk decides): a noise candidate before t1,
    refractory (NaN ``ref``), or its signal may leave the threshold band. A pixel of one step
    (:func:`_n_substeps`) has a signal linear in t, so the band test at t1 decides. A pixel with sub-steps
    (only in ``multi`` frames) is quiet when the range its signal cannot leave is inside the band at t0 and
    t1 (the reference is linear): each sub-step's end is a convex combination of its start and the input's
    two ends (weights ``e^-a``, ``phi - e^-a``, ``1 - phi``), so every node stays between L0, X0 and X1 and
    none can fire. Where the signal lags a monotone input (``L0 <= X0 <= X1`` or the mirror) the nodes move
    monotonically towards it and the last is at most ``X1 - e^-A (X1 - L0)``, ``A`` the sum of the
    sub-steps' exponents, which is at most the one step's ``a`` (the bandwidth is linear in t, clipped at 1:
    concave), so ``X1 - e^-a (X1 - L0)`` bounds them all. A quiet pixel advances in one step where that
    step's error is within ``quiet_tol`` (:func:`_one_step_suffices`); otherwise it is walked with its
    sub-steps (so is every pixel of a frame without a tolerance, ``quiet_tol = 0``).
    """
    inv1k = 1.0 / (1.0 + knee)
    for q in range(frame.shape[0]):
        i1 = frame[q] * scale
        i1 = i1 if i1 > 0.0 else 0.0
        i0 = float(i_prev[q])
        x0 = np.float64(x_prev[q])
        x1 = s_x1[q]
        la = np.float64(lpf[q])
        lb, a, e = _one_step(use_exp, i0, i1, x0, x1, la, knee, inv1k, a_max)
        d = float(drift[q])
        rf = float(ref[q])
        rf1 = rf - d * ((t1f - t_ref[q]) * 1e-6)
        cp = float(cpos[q])
        cn = float(cneg[q])
        diff = lb - rf1
        ok = diff < cp and diff > -cn
        if multi:
            b0 = (i0 + knee) * inv1k
            b0 = b0 if b0 < 1.0 else 1.0
            b1 = (i1 + knee) * inv1k
            b1 = b1 if b1 < 1.0 else 1.0
            bwh = b0 if b0 > b1 else b1  # bw(max(I0, I1)), as the walk computes it (monotone rounding)
            one = _n_substeps(a_max * bwh, inv_frac, max_sub) <= 1.0  # the walk's count
            rf0 = rf - d * ((t0f - t_ref[q]) * 1e-6)
            lo = x0 if x0 < x1 else x1
            lo = la if la < lo else lo
            hi = x0 if x0 > x1 else x1
            hi = la if la > hi else hi
            far = x1 - e * (x1 - la)  # the nodes' far bound when the signal only follows the input
            hi = far if la <= x0 and x0 <= x1 else hi
            lo = far if la >= x0 and x0 >= x1 else lo
            cpm = cp - _HULL_MARGIN
            cnm = _HULL_MARGIN - cn
            hull = hi - rf0 < cpm and hi - rf1 < cpm and lo - rf0 > cnm and lo - rf1 > cnm
            ok = ok if one else hull and _one_step_suffices(b0, b1, x0, x1, a_max, a, quiet_tol)
        ok = ok and noise_next[q] > t1f
        s_lb[q] = lb if ok else np.nan


# The variants of _pass_one, each its own compilation unit: s / e = series only (a_max < 0.5) / with the
# exponential; m = a frame with sub-steps.
@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _pass_one_s(fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn, tr, dr, nn, lb):
    """:func:`_pass_one` with use_exp=False, multi=False."""
    _pass_one(False, False, fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn,
              tr, dr, nn, lb)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _pass_one_sm(fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn, tr, dr, nn, lb):
    """:func:`_pass_one` with use_exp=False, multi=True."""
    _pass_one(False, True, fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn,
              tr, dr, nn, lb)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _pass_one_e(fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn, tr, dr, nn, lb):
    """:func:`_pass_one` with use_exp=True, multi=False."""
    _pass_one(True, False, fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn,
              tr, dr, nn, lb)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _pass_one_em(fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn, tr, dr, nn, lb):
    """:func:`_pass_one` with use_exp=True, multi=True."""
    _pass_one(True, True, fr, scale, knee, a_max, inv_frac, max_sub, tol, t0f, t1f, ip, xp, lp, sx, rf, cp, cn,
              tr, dr, nn, lb)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _pass_ok(s_lb, s_ok):
    """``s_ok = 1`` where :func:`_pass_one` found no event (a number, not NaN)."""
    for q in range(s_lb.shape[0]):
        v = s_lb[q]
        s_ok[q] = 1 if v == v else 0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _walk_pixels(s_idx, j0, j1, frame, t0_us, t1_us, prm, key, cpos, cneg, leak_rate, noise_rate, p_on, pflags,
                i_prev, x_prev, lpf, ref, t_ref, drift, refr_until, noise_next, noise_count, ev_count,
                s_x1, s_dn, s_lw, n, cap, base, buf_t, buf_pix, buf_p):
    """Walk the pixels ``s_idx[j0:j1]`` through the interval event by event; return (buffer fill, stop).

    ``s_dn[jj]`` is the drift after the next event of pixel ``s_idx[jj]`` (:func:`_next_drifts`), used at
    its first event in the interval; later ones draw theirs here. ``s_lw[j, jj]`` is its filtered signal at
    the end of sub-step ``j`` (:func:`_walk_chains`, in frames with sub-steps; ``s_lw[8, jj]`` 1 where set).

    ``stop`` is -1 when all were walked, else the position in ``s_idx`` of the pixel whose events did not
    fit: nothing of that pixel is written (its state and events stay as they were; the fill returned is
    the one before it), so a later call with larger buffers walks it again from scratch. One call per
    block and frame, with the pixel loop inside: a numba-inlined per-pixel function would bind its ~25
    array arguments at every pixel, each binding an atomic reference-count update.
    """
    scale = prm[0]
    knee = prm[1]
    omega0 = prm[3]
    frac = prm[4]
    max_sub = int(prm[5])
    shot_k = prm[6]
    shot_smax = prm[7]
    t_refr = prm[8]
    jitter = prm[9]
    leak_on = prm[11] > 0.0
    noise_on = prm[12] > 0.0
    filt = omega0 > 0.0
    keep_i = filt or noise_on
    dt = (t1_us - t0_us) * 1e-6
    a_max = dt * omega0
    t0f = float(t0_us)
    inv1k = 1.0 / (1.0 + knee)
    inv_frac = 1.0 / frac
    for jj in range(j0, j1):
        p = s_idx[jj]
        n_start = n

        i1 = frame[p] * scale
        if not (i1 > 0.0):
            i1 = 0.0
        i1s = np.float32(i1)
        x1 = s_x1[p]
        i0 = float(i_prev[p])
        la = float(lpf[p])
        x0 = float(x_prev[p]) if filt else la
        nseg = 1
        inv_n = 1.0
        av = False
        if filt and a_max > frac:  # a frame with sub-steps
            bwh = (max(i0, i1) + knee) * inv1k
            nsegf = _n_substeps(a_max * (bwh if bwh < 1.0 else 1.0), inv_frac, max_sub)
            nseg = int(nsegf)
            inv_n = 1.0 / nsegf
        if not filt:
            lb = x1
        elif nseg == 1:  # the pass's step
            lb, _, _ = _one_step(a_max >= 0.5, i0, i1, x0, x1, la, knee, inv1k, a_max)
        else:
            lb = la  # per segment below (from _walk_chains)
            av = s_lw[8, jj] > 0.0
        h = dt * inv_n
        hw = h * omega0
        dxn = (x1 - x0) * inv_n
        bw0 = (i0 + knee) * inv1k
        bws = ((i1 - i0) * inv_n) * inv1k
        rf = float(ref[p])
        tn_abs = noise_next[p] if noise_on else _INF
        pend = rf != rf
        d = float(drift[p])
        tcur = 0.0
        if pend:
            ru = (refr_until[p] - t0f) * 1e-6
        else:
            ru = 0.0
            if leak_on:
                rf = rf - d * ((t0f - t_ref[p]) * 1e-6)
        tn = (tn_abs - t0f) * 1e-6
        r_max = float(noise_rate[p])
        hot = (pflags[p] & FLAG_HOT) != 0
        cp = float(cpos[p])
        cn = float(cneg[p])
        nc = np.int64(noise_count[p])
        ec = np.int64(ev_count[p])
        ec0 = ec
        xa = x0
        lb1 = lb
        for j in range(nseg):
            if nseg == 1:
                ta = 0.0
                tb = dt
                xb = x1
                lb = lb1
            else:  # the same arithmetic as _chain_step
                last = j == nseg - 1
                ta = j * h
                tb = dt if last else (j + 1) * h
                xb = x1 if last else x0 + dxn * float(j + 1)
                if av:
                    lb = s_lw[j, jj]
                else:
                    bw = bw0 + bws * (j + 0.5)
                    bw = bw if bw < 1.0 else 1.0
                    e, phi = _filter_coeffs(hw * bw)
                    lb = xb - (xb - xa) * phi + (la - xa) * e
            if not pend:  # bring the reference to the segment start
                rf -= d * (ta - tcur)
                tcur = ta
                if tn > tb:  # no crossing when the band holds at both ends
                    diff_b = lb - rf + d * (tb - ta)
                    if diff_b < cp and diff_b > -cn:
                        la = lb
                        xa = xb
                        continue
            elif ru > tb and tn > tb:
                la = lb
                xa = xb
                continue
            sl = (lb - la) / (tb - ta)
            while True:
                t_sig = _INF
                pol = 0
                if not pend:
                    diff = la + sl * (tcur - ta) - rf
                    g = sl + d
                    if g > 0.0:
                        gap = cp - diff
                        t_sig = tcur + (gap / g if gap > 0.0 else 0.0)
                        pol = 1
                    elif g < 0.0:
                        gap = -cn - diff
                        t_sig = tcur + (gap / g if gap < 0.0 else 0.0)
                        pol = -1
                elif ru <= tn and ru <= tb:
                    # end of the refractory period: the reference takes the signal's value
                    tcur = ru if ru > ta else ta
                    rf = la + sl * (tcur - ta)
                    pend = False
                    continue
                is_noise = tn <= t_sig
                te = tn if is_noise else t_sig
                if te > tb:
                    break
                if is_noise:
                    nc += 1
                    tn = te - _log_u(uniform01(key, p, nc, _S_NOISE_EXP)) / r_max
                    if pend:
                        continue  # inside the refractory period: dropped
                    if not hot:  # thinning: keep with probability rate(I(te)) / max rate
                        it = i0 + (i1 - i0) * (te / dt)
                        keep = (1.0 - (1.0 - shot_k) * _bandwidth(it, knee)) / shot_smax
                        if uniform01(key, p, nc, _S_NOISE_ACCEPT) > keep:
                            continue
                    pol = 1 if uniform01(key, p, nc, _S_NOISE_POL) <= p_on[p] else -1
                if n >= cap:
                    return n_start, jj
                tu = int(round(te * 1e6))
                if tu < 1:
                    tu = 1
                t_ev = t0_us + tu
                if t_ev > t1_us:
                    t_ev = t1_us
                k = base + n
                buf_t[k] = t_ev
                buf_pix[k] = p
                buf_p[k] = pol
                n += 1
                ec += 1
                if t_refr > 0.0:
                    pend = True
                    ru = te + t_refr
                elif is_noise:
                    rf = la + sl * (te - ta)
                    tcur = te
                else:
                    rf = rf - d * (te - tcur) + (cp if pol > 0 else -cn)
                    tcur = te
                d = s_dn[jj] if leak_on and ec == ec0 + 1 else _leak_drift(key, p, ec, leak_rate[p], cp, jitter)
            la = lb
            xa = xb
        if keep_i:
            i_prev[p] = i1s
        if filt:
            x_prev[p] = x1
        lpf[p] = lb
        if pend:
            ref[p] = np.nan
            refr_until[p] = t0f + ru * 1e6
        else:
            ref[p] = rf
            t_ref[p] = t0f + tcur * 1e6
        drift[p] = d
        if noise_on:
            noise_next[p] = t0f + tn * 1e6
        noise_count[p] = nc
        ev_count[p] = ec
    return n, -1


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _chain_step(j, nsegf, hw, x0, dxn, x1, bw0, bws, la, xa):
    """Sub-step ``j`` (a constant, ``nsegf >= 2``) of the walk's filter: (signal and input at its end), branch-free.

    :func:`_filter_coeffs` with both branches evaluated and one selected: the same values as the walk's.
    """
    act = j < nsegf
    last = j + 1 == nsegf
    xb = x1 if last else x0 + dxn * (j + 1)
    bw = bw0 + bws * (j + 0.5)
    bw = bw if bw < 1.0 else 1.0
    a = hw * bw
    phi = _phi_series(a)
    e = 1.0 - a * phi
    ex = _exp_neg(a)
    small = a < 0.5
    e = e if small else ex
    phi = phi if small else (1.0 - ex) / a
    lb = xb - (xb - xa) * phi + (la - xa) * e
    return lb, (lb if act else la), (xb if act else xa)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _chains4(j0, fr, ip, xp, lp, x1s, scale, knee, dt, omega0, inv_frac, max_sub, o0, o1, o2, o3, ov):
    """Sub-steps ``j0`` to ``j0 + 3`` (``j0`` a constant) of the walk's filter, pixels gathered contiguously.

    ``o0..o3[q]`` = the filtered signal at the end of those sub-steps (where below the pixel's count); the
    signal before sub-step ``j0`` is ``lp`` (``lpf`` for ``j0 = 0``, the previous call's ``o3`` after). ``ov``
    = 1 where the pixel's count is at most ``j0 + 4``. One-dimensional contiguous arrays only: LLVM
    vectorises this loop then (not with rows of a 2-D array).
    """
    inv1k = 1.0 / (1.0 + knee)
    a_max = dt * omega0
    for q in range(fr.shape[0]):
        i1 = fr[q] * scale
        i1 = i1 if i1 > 0.0 else 0.0
        i0 = ip[q]
        x0 = xp[q]
        x1 = x1s[q]
        nsegf, inv_n, h, hw = _substeps(i0, i1, knee, inv1k, a_max, dt, omega0, inv_frac, max_sub)
        dxn = (x1 - x0) * inv_n
        bw0 = (i0 + knee) * inv1k
        bws = ((i1 - i0) * inv_n) * inv1k
        la = lp[q]
        xa = x0 + dxn * j0 if j0 > 0 else x0
        lb, la, xa = _chain_step(j0, nsegf, hw, x0, dxn, x1, bw0, bws, la, xa)
        o0[q] = lb
        lb, la, xa = _chain_step(j0 + 1, nsegf, hw, x0, dxn, x1, bw0, bws, la, xa)
        o1[q] = lb
        lb, la, xa = _chain_step(j0 + 2, nsegf, hw, x0, dxn, x1, bw0, bws, la, xa)
        o2[q] = lb
        lb, la, xa = _chain_step(j0 + 3, nsegf, hw, x0, dxn, x1, bw0, bws, la, xa)
        o3[q] = lb
        ov[q] = 1.0 if nsegf <= j0 + 4 else 0.0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _chains_0(fr, ip, xp, lp, x1s, scale, knee, dt, omega0, inv_frac, max_sub, o0, o1, o2, o3, ov):
    """:func:`_chains4` for sub-steps 0 to 3."""
    _chains4(0, fr, ip, xp, lp, x1s, scale, knee, dt, omega0, inv_frac, max_sub, o0, o1, o2, o3, ov)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _chains_4(fr, ip, xp, lp, x1s, scale, knee, dt, omega0, inv_frac, max_sub, o0, o1, o2, o3, ov):
    """:func:`_chains4` for sub-steps 4 to 7."""
    _chains4(4, fr, ip, xp, lp, x1s, scale, knee, dt, omega0, inv_frac, max_sub, o0, o1, o2, o3, ov)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _walk_chains(s_idx, j0, j1, frame, prm, dt, i_prev, x_prev, lpf, s_x1, s_g, s_lw):
    """``s_lw[j, jj]``: the signal at the end of sub-step ``j`` of each pixel ``s_idx[jj]`` to walk.

    What the walk computes per segment (in frames with sub-steps), made here for all its pixels at once:
    gathered into ``s_g[3:8]``, then vectorised (:func:`_chains4`, up to 8 sub-steps), instead of one
    dependent chain of coefficients (series or exponential, a division) per segment in the scalar walk.
    ``s_lw[8, jj]`` is 1 where the pixel's count of sub-steps was covered.
    """
    for jj in range(j0, j1):
        p = s_idx[jj]
        s_g[3, jj] = frame[p]
        s_g[4, jj] = i_prev[p]
        s_g[5, jj] = x_prev[p]
        s_g[6, jj] = lpf[p]
        s_g[7, jj] = s_x1[p]
    scale = prm[0]
    knee = prm[1]
    omega0 = prm[3]
    inv_frac = 1.0 / prm[4]
    max_sub = int(prm[5])
    fr = s_g[3, j0:j1]
    ip = s_g[4, j0:j1]
    xp = s_g[5, j0:j1]
    x1 = s_g[7, j0:j1]
    _chains_0(fr, ip, xp, s_g[6, j0:j1], x1, scale, knee, dt, omega0, inv_frac, max_sub, s_lw[0, j0:j1],
              s_lw[1, j0:j1], s_lw[2, j0:j1], s_lw[3, j0:j1], s_lw[8, j0:j1])
    if max_sub > 4:
        _chains_4(fr, ip, xp, s_lw[3, j0:j1], x1, scale, knee, dt, omega0, inv_frac, max_sub, s_lw[4, j0:j1],
                  s_lw[5, j0:j1], s_lw[6, j0:j1], s_lw[7, j0:j1], s_lw[8, j0:j1])


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _next_drifts(s_idx, j0, j1, key, leak_rate, cpos, ev_count, jitter, s_dn, s_g):
    """``s_dn[jj]`` = the drift after the next event of each pixel ``s_idx[jj]`` to walk (jj in [j0, j1)).

    The same draw as the walk's :func:`_leak_drift` at that event (the same operations, without its
    branches), made here for all the pixels at once: gathered into ``s_g`` (float64, rows 0-2), then one
    loop of independent iterations that the processor overlaps (65 -> 23 ns a draw; the 64-bit hash keeps
    it scalar on AVX2), instead of one dependent ~200-cycle chain (two hashes, log, sqrt, cos, exp) at
    each first event inside the walk.
    """
    for jj in range(j0, j1):
        p = s_idx[jj]
        s_g[0, jj] = leak_rate[p]
        s_g[1, jj] = cpos[p]
        s_g[2, jj] = float(ev_count[p]) + 1.0
    _draw_drifts(s_idx[j0:j1], key, s_g[0, j0:j1], s_g[1, j0:j1], s_g[2, j0:j1], jitter, s_dn[j0:j1])


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM, inline="always")
def _draw_drifts(pix, key, rate, thr, ec, jitter, out):
    """``out = _leak_drift(key, pix, ec, rate, thr, jitter)`` elementwise, without branches."""
    for q in range(pix.shape[0]):
        # a float32 product, as in the walk (numba's float() of a float32 stays float32)
        d = np.float32(rate[q]) * np.float32(thr[q])
        p = pix[q]
        c = np.int64(ec[q])
        u1 = uniform01(key, p, c, _S_LEAK_A)
        u2 = uniform01(key, p, c, _S_LEAK_B)
        z = math.sqrt(-2.0 * _log_u(u1)) * _cos_2pi(u2)
        dj = d * _exp_neg(jitter * z - 0.5 * jitter * jitter)
        d = dj if jitter > 0.0 else d
        out[q] = d if rate[q] > 0.0 else 0.0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def _passes(fr, t0_us, t1_us, prm, cpos, cneg, i_prev, x_prev, lpf, ref, t_ref, drift, noise_next,
            s_x1, s_lb, s_ok):
    """The vectorised passes over one block's pixels (views indexed from 0) for the interval (t0, t1]."""
    scale = prm[0]
    knee = prm[1]
    log_knee = prm[2]
    omega0 = prm[3]
    frac = prm[4]
    inv_frac = 1.0 / frac
    max_sub = prm[5]
    quiet_tol = prm[15]
    log_floor = prm[10]
    leak_on = prm[11] > 0.0
    noise_on = prm[12] > 0.0
    inv_knee = prm[13]
    filt = omega0 > 0.0
    dyn = leak_on or noise_on
    keep_i = filt or noise_on
    dt = (t1_us - t0_us) * 1e-6
    a_max = dt * omega0
    t0f = float(t0_us)
    t1f = float(t1_us)
    _pass_linlog(fr, scale, knee, log_knee, inv_knee, log_floor, s_x1)
    if filt:
        if a_max >= 0.5 and a_max > frac:
            _pass_one_em(fr, scale, knee, a_max, inv_frac, max_sub, quiet_tol, t0f, t1f, i_prev, x_prev, lpf,
                         s_x1, ref, cpos, cneg, t_ref, drift, noise_next, s_lb)
        elif a_max > frac:
            _pass_one_sm(fr, scale, knee, a_max, inv_frac, max_sub, quiet_tol, t0f, t1f, i_prev, x_prev, lpf,
                         s_x1, ref, cpos, cneg, t_ref, drift, noise_next, s_lb)
        elif a_max >= 0.5:
            _pass_one_e(fr, scale, knee, a_max, inv_frac, max_sub, quiet_tol, t0f, t1f, i_prev, x_prev, lpf,
                        s_x1, ref, cpos, cneg, t_ref, drift, noise_next, s_lb)
        else:
            _pass_one_s(fr, scale, knee, a_max, inv_frac, max_sub, quiet_tol, t0f, t1f, i_prev, x_prev, lpf,
                        s_x1, ref, cpos, cneg, t_ref, drift, noise_next, s_lb)
        _pass_ok(s_lb, s_ok)
    elif dyn:
        _pass_band(t1f, s_x1, ref, cpos, cneg, t_ref, drift, noise_next, s_ok, True)
    else:
        _pass_band(t1f, s_x1, ref, cpos, cneg, t_ref, drift, noise_next, s_ok, False)
    if prm[14] > 0.0:  # verification: every pixel walked (what the passes must reproduce)
        s_ok[:] = 0
    if filt:
        if keep_i:
            _pass_store(fr, scale, s_ok, s_x1, s_lb, i_prev, x_prev, lpf, True, True)
        else:
            _pass_store(fr, scale, s_ok, s_x1, s_lb, i_prev, x_prev, lpf, True, False)
    elif keep_i:
        _pass_store(fr, scale, s_ok, s_x1, s_lb, i_prev, x_prev, lpf, False, True)
    else:
        _pass_store(fr, scale, s_ok, s_x1, s_lb, i_prev, x_prev, lpf, False, False)


#: Eight quiet flags (``s_ok`` bytes equal to 1) as one uint64 word.
_QUIET8 = np.uint64(0x0101010101010101)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _gather(s_ok, s_idx, q0, q1, nw):
    """Append the pixels of ``q0..q1 - 1`` with ``s_ok == 0`` to ``s_idx`` from ``nw`` (no branch a pixel)."""
    for q in range(q0, q1):
        s_idx[nw] = q
        nw += 1 - s_ok[q]
    return nw


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _walk_list(s_ok, s_idx, q0, q1, lo):
    """List the pixels of ``q0..q1 - 1`` with ``s_ok == 0`` in increasing order from ``s_idx[lo]``; return the end.

    ``s_ok`` is padded to whole 8-byte words: aligned words of eight quiet pixels are skipped with one test
    (~94 % of the pixels of a paper frame are quiet: 0.36 -> 0.08-0.11 ms a frame).
    """
    words = s_ok.view(np.uint64)
    head = min(q1, (q0 + 7) // 8 * 8)
    tail = max(head, q1 // 8 * 8)
    nw = _gather(s_ok, s_idx, q0, head, lo)
    for w in range(head // 8, tail // 8):
        if words[w] != _QUIET8:
            nw = _gather(s_ok, s_idx, 8 * w, 8 * w + 8, nw)
    return _gather(s_ok, s_idx, tail, q1, nw)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FM)
def run_blocks(blocks, frames, times, prm, key, cpos, cneg, leak_rate, noise_rate, p_on, pflags,
               i_prev, x_prev, lpf, ref, t_ref, drift, refr_until, noise_next, noise_count, ev_count,
               block_lo, block_hi, block_frame, block_start, phase, block_base, block_cap, buf_t, buf_pix, buf_p,
               block_n, frame_end, s_x1, s_lb, s_ok, s_idx, s_dn, s_g, s_lw):
    """Advance the pixel blocks ``blocks`` through the frames of a chunk (``frames`` T x n_pixels).

    Frame ``k`` covers the interval ``(times[k], times[k + 1]]``. A block is a contiguous range of pixels
    ``block_lo[b]`` to ``block_hi[b]``; it goes through all the frames before the next block starts, so its
    state stays in the cache. Blocks are independent: any subset may run in any thread.

    ``ref`` is NaN while a pixel is refractory (until ``refr_until``); otherwise the reference at time t
    (us) is ``ref - drift * (t - t_ref) * 1e-6``. ``noise_next`` is the time (us) of the next shot-noise
    candidate, drawn at the rate ``noise_rate`` (the pixel's highest). ``x_prev`` is kept only with the
    filter, ``i_prev`` only with the filter or noise.

    Per frame a block first runs the vectorised passes (the new signal of every pixel into the scratch
    ``s_*``, committed for the pixels without events) and sets ``phase[b] = 1``; then it walks the other
    pixels from ``block_start[b]`` (listed in ``s_idx`` first), appending their events to
    ``buf_*[block_base[b] + block_n[b] ...]`` (room for ``block_cap[b]`` events), and records
    ``frame_end[b, k] = block_n[b]``. Blocks start at frame ``block_frame[b]``. A block whose buffer
    fills up stops before the pixel that did not fit (``block_frame[b]`` the frame, ``block_start[b]`` the
    pixel, its state untouched); a second call (larger buffers) resumes there.
    """
    n_frames = frames.shape[0]
    for bi in range(blocks.shape[0]):
        b = blocks[bi]
        lo = block_lo[b]
        hi = block_hi[b]
        base = block_base[b]
        cap = block_cap[b]
        n = block_n[b]
        k = block_frame[b]
        while k < n_frames:
            frame = frames[k]
            t0_us = times[k]
            t1_us = times[k + 1]
            if phase[b] == 0:
                _passes(frame[lo:hi], t0_us, t1_us, prm, cpos[lo:hi], cneg[lo:hi], i_prev[lo:hi], x_prev[lo:hi],
                        lpf[lo:hi], ref[lo:hi], t_ref[lo:hi], drift[lo:hi], noise_next[lo:hi], s_x1[lo:hi],
                        s_lb[lo:hi], s_ok[lo:hi])
                phase[b] = 1
                block_start[b] = lo
            nw = _walk_list(s_ok, s_idx, block_start[b], hi, lo)
            if prm[11] > 0.0:
                _next_drifts(s_idx, lo, nw, key, leak_rate, cpos, ev_count, prm[9], s_dn, s_g)
            dt = (t1_us - t0_us) * 1e-6
            if prm[3] > 0.0 and dt * prm[3] > prm[4]:  # a frame with sub-steps
                _walk_chains(s_idx, lo, nw, frame, prm, dt, i_prev, x_prev, lpf, s_x1, s_g, s_lw)
            n, stop = _walk_pixels(s_idx, lo, nw, frame, t0_us, t1_us, prm, key, cpos, cneg, leak_rate, noise_rate,
                                   p_on, pflags, i_prev, x_prev, lpf, ref, t_ref, drift, refr_until, noise_next,
                                   noise_count, ev_count, s_x1, s_dn, s_lw, n, cap, base, buf_t, buf_pix, buf_p)
            if stop >= 0:  # the buffer is full: resume at that pixel in the next call
                block_start[b] = s_idx[stop]
                break
            frame_end[b, k] = n
            phase[b] = 0
            k += 1
        block_frame[b] = k
        block_n[b] = n


@njit(cache=True, nogil=True, error_model="numpy")
def gather_frames(k0, k1, buf_t, buf_pix, buf_p, block_base, frame_end, times, offsets, width, npix, out):
    """Write the events of frames ``k0`` to ``k1 - 1`` into ``out[offsets[k]:offsets[k + 1]]``, sorted.

    Order within a frame: (t, pixel index, generation order). The blocks hold pixels in increasing order
    and each pixel's events in time order, so a stable counting sort on t (one bin per microsecond of the
    interval) gives that order; for long intervals with few events a stable merge sort on the key
    ``(t - t0) * n_pixels + pixel`` does the same.
    """
    nb = frame_end.shape[0]
    for k in range(k0, k1):
        o = offsets[k]
        total = offsets[k + 1] - o
        if total == 0:
            continue
        t0_us = times[k]
        nbins = times[k + 1] - t0_us
        if nbins <= 4 * total + 4096:
            counts = np.zeros(nbins + 1, np.int64)
            for b in range(nb):
                base = block_base[b]
                s = base + (frame_end[b, k - 1] if k > 0 else 0)
                for i in range(s, base + frame_end[b, k]):
                    counts[buf_t[i] - t0_us] += 1
            acc = o
            for s in range(nbins + 1):
                c = counts[s]
                counts[s] = acc
                acc += c
            for b in range(nb):
                base = block_base[b]
                s = base + (frame_end[b, k - 1] if k > 0 else 0)
                for i in range(s, base + frame_end[b, k]):
                    slot = buf_t[i] - t0_us
                    j = counts[slot]
                    counts[slot] = j + 1
                    pix = buf_pix[i]
                    out[j].x = pix % width
                    out[j].y = pix // width
                    out[j].t = buf_t[i]
                    out[j].p = buf_p[i]
        else:
            keys = np.empty(total, np.int64)
            src = np.empty(total, np.int64)
            m = 0
            for b in range(nb):
                base = block_base[b]
                s = base + (frame_end[b, k - 1] if k > 0 else 0)
                for i in range(s, base + frame_end[b, k]):
                    keys[m] = (buf_t[i] - t0_us) * npix + buf_pix[i]
                    src[m] = i
                    m += 1
            order = np.argsort(keys, kind="mergesort")
            for j in range(total):
                i = src[order[j]]
                pix = buf_pix[i]
                out[o + j].x = pix % width
                out[o + j].y = pix // width
                out[o + j].t = buf_t[i]
                out[o + j].p = buf_p[i]


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc"})
def first_nonfinite(flat):
    """Index of the first NaN or Inf of the float32 vector ``flat``, -1 when all values are finite."""
    step = 4096
    zero = np.float32(0.0)
    for s in range(0, flat.shape[0], step):
        e = min(s + step, flat.shape[0])
        acc = zero
        for i in range(s, e):
            acc += flat[i] * zero  # NaN exactly when some value is NaN or +-Inf
        if acc != acc:
            for i in range(s, e):
                v = flat[i]
                if not (v - v == 0.0):
                    return i
    return -1
