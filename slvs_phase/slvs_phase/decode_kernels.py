"""Numba kernels of `slvs_phase.decode`: fused, row-parallel, float32, polynomial atan2.

Same definitions as the numpy reference `slvs_phase.decode_numpy` (which the tests compare
against); `NumbaBackend` offers them to `slvs_phase.decode` with the reference's methods.
This module imports only the modules below it (decode_layout, parallel, patterns).

The batch kernel reads every frame once, row by row: each thread takes chunks of rows and
finishes a row (all groups, then the outputs) before the next one, so its working set is
one row's sums, column, reason and maximum (9 to 13 bytes a pixel of a row, 23 to 33 KiB
at 2560 px) whatever the image height and whatever the cache sizes of the CPU; frames are
read in order, at most six frame rows at a time, with no buffer placed at a chosen offset.
A group's frames are added in as few passes as the row helpers allow (frames n and n + N/2
of an even-N group carry opposite weights, so their difference is added; 10 steps take 2
passes), the first pass assigning the sums rather than adding to zeroed ones; the last
group is unwrapped, classified, counted (int32 lanes) and written out in one loop.
Saturation is tested in the frames' own dtype (v > top). The streaming kernels add one
frame into full-size float32 sums and mark saturation by poisoning the sine sum with NaN,
so no extra per-pixel state is written.

Where the time goes (issue 15): `python bench/bench_decode.py --passes` times each pass
with its rows in cache on the machine at hand (figures: the package README). The loops are
vectorised (8 float32 lanes, ymm) and bound by the floating-point ports (two products per
frame pair, 8 FMAs per polynomial atan2), not by the caches. Tried in interleaved A/B runs
on that machine, each bit-identical and none faster: frame differences taken in int32 with
the saturation maximum in loops of its own (20 instead of 45 instructions per 3 pairs and
8 pixels, hot 1.37 vs 1.41 ns a pixel, whole decodes 5-15 % slower: the frames are then
read by two loops), 8-step groups in one pass, strips of two 1280 px rows per helper call,
prefetch hints (llvm.prefetch) for the next row during the atan2 passes. 512-bit vectors
(NUMBA_CPU_FEATURES with -prefer-256-bit, for all numba code of a process) made the whole
decode 22 % faster (4.76 -> 3.73 ns a pixel of cpu at 2560 x 2048, one thread).

The blocks of 16 rows the batch kernel used before kept 16 rows of sums in L2 and read six
frames' blocks at the same offset modulo the frame size: on an AMD EPYC (1 MiB 8-way L2)
that took 39-68 ms at 2560 x 2048 (issue 15). Simulated with callgrind (1 MiB 8-way L2 as
the last level, one decode of 20 uint8 frames of 2560 x 256): 405k L2 line misses before,
309k now, where reading the frames and writing the outputs once is 297k.

Outputs: `up` (float32), modulation (float32) and `reason` (uint8); `PhaseResult.valid` is
`reason == VALID`, computed on first use, not written. The output arrays come from the
backend's `OutputPool` (an array is handed out again once nothing outside the pool refers
to it), so that a decoder called in a loop does not fault in 47 MB of fresh pages per call
at full resolution. The modulation thresholds' subsample is computed by a serial kernel of its own
(a decode makes one parallel launch).

Every parallel launch holds `slvs_phase.parallel.PARALLEL_LOCK` (numba's workqueue
threading layer aborts on concurrent parallel launches) and the kernels are compiled with
nogil=True, so other Python threads run while a decode does. Compiled with cache=True: the
first call in a fresh checkout, or after an edit of this file, compiles for about 30 s of
CPU, later processes load the cache; `warm_up()` compiles every kernel for uint8 and uint16.
Figures: bench/bench_decode.py (see the package README).
"""

from collections import OrderedDict
import math
import sys
import threading

import numba as nb
import numpy as np

from slvs_phase.decode_layout import layout_of, Reason
from slvs_phase.parallel import PARALLEL_LOCK
from slvs_phase.patterns import PatternGroup, PatternSet

# fast-math without 'nnan' / 'ninf': NaN marks saturated and invalid pixels
_FM = {'nsz', 'arcp', 'contract', 'afn', 'reassoc'}

_PI = np.float32(math.pi)
_HALF_PI = np.float32(0.5 * math.pi)
_INV_2PI = np.float32(0.5 / math.pi)
_ONE = np.float32(1.0)
_HALF = np.float32(0.5)
_ZERO = np.float32(0.0)
_NAN = np.float32(np.nan)
_TINY = np.float32(1e-30)
# atan(a) / a = 1 + sum A_2k a^2k on [0, 1], |error| <= 2e-8 rad (Abramowitz & Stegun 4.4.49)
_A2 = np.float32(-0.3333314528)
_A4 = np.float32(0.1999355085)
_A6 = np.float32(-0.1420889944)
_A8 = np.float32(0.1065626393)
_A10 = np.float32(-0.0752896400)
_A12 = np.float32(0.0429096138)
_A14 = np.float32(-0.0161657367)
_A16 = np.float32(0.0028662257)

# the reason codes as uint8 constants (frozen into the compiled kernels)
_U8_VALID = np.uint8(Reason.VALID)
_U8_LOW = np.uint8(Reason.LOW_MODULATION)
_U8_ORDER = np.uint8(Reason.ORDER_INCONSISTENT)
_U8_SAT = np.uint8(Reason.SATURATED)
#: row chunks per thread of the batch kernel (dynamic scheduling: a thread that loses its
#: core to another process leaves its chunks to the others)
_CHUNKS_PER_THREAD = 64
#: offsets modulo 4 KiB of the large arrays (outputs, streaming sums) and of the batch
#: kernel's row buffers, chosen pairwise apart (see `aligned_empty`)
_OFFSET_UP, _OFFSET_MOD, _OFFSET_REASON = 0, 2048, 1024
_OFFSET_S, _OFFSET_C = 512, 2560


@nb.njit(inline='always', fastmath=_FM, cache=True)
def atan2_f32(y, x):
    """atan2(y, x) in (-pi, pi] by a degree-17 odd polynomial, float32."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    a = mn / max(mx, _TINY)
    s = a * a
    p = ((((((((_A16 * s + _A14) * s + _A12) * s + _A10) * s + _A8) * s + _A6) * s + _A4) * s
          + _A2) * s + _ONE)
    r = p * a
    r = _HALF_PI - r if ay > ax else r
    r = _PI - r if x < _ZERO else r
    return -r if y < _ZERO else r


@nb.njit(inline='always', fastmath=_FM, cache=True)
def _unit_column(sv, cv, period, inv_period, lo):
    """Column of a unit-period phase atan2(sv, cv), in [lo, lo + period), px."""
    uu = atan2_f32(sv, cv) * _INV_2PI * period
    return uu - period * np.floor((uu - lo) * inv_period)


@nb.njit(inline='always', fastmath=_FM, cache=True)
def _step_column(sv, cv, uc, period, inv_period):
    """Eq. 5: the column from the coarser estimate uc and the phase atan2(sv, cv), px."""
    t = atan2_f32(sv, cv) * _INV_2PI
    return (np.floor(uc * inv_period - t + _HALF) + t) * period


@nb.njit(inline='always', fastmath=_FM, cache=True)
def _merge(rp, q, thr2, uc, un, tol_px):
    """Reason after a group g > 0: the earlier one, else LOW_MODULATION, else ORDER."""
    low = _U8_LOW if not (q >= thr2) else _U8_VALID
    bad = _U8_ORDER if not (abs(uc - un) <= tol_px) else _U8_VALID
    return rp if rp != _U8_VALID else (low if low != _U8_VALID else bad)


@nb.njit(inline='always', cache=True)
def _inc(n, flag):
    """Return n + flag as int32 (numba widens int32 + int32 to int64: half the lanes)."""
    return np.int32(n + np.int32(flag))


@nb.njit(inline='always', fastmath=_FM, cache=True)
def _wrap(uu, wrap, inv_wrap, lo):
    return uu - wrap * np.floor((uu - lo) * inv_wrap)


# -- row helpers: small loops LLVM vectorises (runtime alias checks), called per row ----------
# `first`: the pass assigns the sums (first pass of a group) instead of adding to them.

@nb.njit(inline='always', fastmath=_FM, cache=True)
def _put(first, acc, v):
    """`v` if first else `acc + v` (`first` is loop-invariant: LLVM unswitches the loop)."""
    return v if first else acc + v


@nb.njit(fastmath=_FM, cache=True)
def _row_acc1(f0, s0, c0, first, sa, ca, mx):
    for x in range(f0.shape[0]):
        v0 = f0[x]
        mx[x] = max(mx[x], v0)
        a = np.float32(v0)
        sa[x] = _put(first, sa[x], a * s0)
        ca[x] = _put(first, ca[x], a * c0)


@nb.njit(fastmath=_FM, cache=True)
def _row_acc2(f0, f1, s0, c0, s1, c1, first, sa, ca, mx):
    for x in range(f0.shape[0]):
        v0 = f0[x]
        v1 = f1[x]
        mx[x] = max(mx[x], max(v0, v1))
        a = np.float32(v0)
        b = np.float32(v1)
        sa[x] = _put(first, sa[x], a * s0 + b * s1)
        ca[x] = _put(first, ca[x], a * c0 + b * c1)


@nb.njit(fastmath=_FM, cache=True)
def _row_acc4(f0, f1, f2, f3, s0, c0, s1, c1, s2, c2, s3, c3, first, sa, ca, mx):
    for x in range(f0.shape[0]):
        v0 = f0[x]
        v1 = f1[x]
        v2 = f2[x]
        v3 = f3[x]
        mx[x] = max(mx[x], max(max(v0, v1), max(v2, v3)))
        a = np.float32(v0)
        b = np.float32(v1)
        d = np.float32(v2)
        e = np.float32(v3)
        sa[x] = _put(first, sa[x], (a * s0 + b * s1) + (d * s2 + e * s3))
        ca[x] = _put(first, ca[x], (a * c0 + b * c1) + (d * c2 + e * c3))


@nb.njit(inline='always', fastmath=_FM, cache=True)
def _dif(va, vb):
    """Difference of two frame values as float32 (exact: integers below 2^24)."""
    return np.float32(va) - np.float32(vb)


@nb.njit(fastmath=_FM, cache=True)
def _row_dif1(fa, fb, s0, c0, first, sa, ca, mx):
    """Frames n and n + N/2 of an even-N group carry opposite weights: add their difference."""
    for x in range(fa.shape[0]):
        va = fa[x]
        vb = fb[x]
        mx[x] = max(mx[x], max(va, vb))
        d = _dif(va, vb)
        sa[x] = _put(first, sa[x], d * s0)
        ca[x] = _put(first, ca[x], d * c0)


@nb.njit(fastmath=_FM, cache=True)
def _row_dif2(fa0, fb0, fa1, fb1, s0, c0, s1, c1, first, sa, ca, mx):
    for x in range(fa0.shape[0]):
        va0 = fa0[x]
        vb0 = fb0[x]
        va1 = fa1[x]
        vb1 = fb1[x]
        mx[x] = max(mx[x], max(max(va0, vb0), max(va1, vb1)))
        d0 = _dif(va0, vb0)
        d1 = _dif(va1, vb1)
        sa[x] = _put(first, sa[x], d0 * s0 + d1 * s1)
        ca[x] = _put(first, ca[x], d0 * c0 + d1 * c1)


@nb.njit(fastmath=_FM, cache=True)
def _row_dif3(fa0, fb0, fa1, fb1, fa2, fb2, s0, c0, s1, c1, s2, c2, first, sa, ca, mx):
    for x in range(fa0.shape[0]):
        va0 = fa0[x]
        vb0 = fb0[x]
        va1 = fa1[x]
        vb1 = fb1[x]
        va2 = fa2[x]
        vb2 = fb2[x]
        mx[x] = max(mx[x], max(max(max(va0, vb0), max(va1, vb1)), max(va2, vb2)))
        d0 = _dif(va0, vb0)
        d1 = _dif(va1, vb1)
        d2 = _dif(va2, vb2)
        sa[x] = _put(first, sa[x], (d0 * s0 + d1 * s1) + d2 * s2)
        ca[x] = _put(first, ca[x], (d0 * c0 + d1 * c1) + d2 * c2)


@nb.njit(fastmath=_FM, cache=True)
def _row_unit(sa, ca, period, lo, thr2, u, r):
    """Group 0 of a row: column from the unit-period phase; reason LOW_MODULATION or VALID.

    The threshold is compared on S^2 + C^2 (thr2 = (threshold / norm)^2): no square root.
    """
    inv_period = _ONE / period
    for x in range(sa.shape[0]):
        sv = sa[x]
        cv = ca[x]
        u[x] = _unit_column(sv, cv, period, inv_period, lo)
        r[x] = _U8_VALID if sv * sv + cv * cv >= thr2 else _U8_LOW


@nb.njit(fastmath=_FM, cache=True)
def _row_step(sa, ca, period, thr2, tol, u, r):
    """Group g > 0 of a row: Eq. 5 from the coarser u, order check; u and r updated."""
    inv_period = _ONE / period
    tol_px = tol * period
    for x in range(sa.shape[0]):
        sv = sa[x]
        cv = ca[x]
        uc = u[x]
        un = _step_column(sv, cv, uc, period, inv_period)
        u[x] = un
        r[x] = _merge(r[x], sv * sv + cv * cv, thr2, uc, un, tol_px)


@nb.njit(fastmath=_FM, cache=True)
def _row_final(sa, ca, unit, norm, period, lo, thr2, tol, wrap, top, u, r, mx, up, mod,
               reason, counts):
    """The last group of a row, fused with the output: up, mod and reason written, counted.

    unit: the last group is group 0 (a single-group set); otherwise Eq. 5 from u and r.
    wrap > 0: the column is finally wrapped into [lo, lo + wrap) (a periodic set).
    """
    inv_period = _ONE / period
    tol_px = tol * period
    inv_wrap = _ONE / wrap if wrap > _ZERO else _ZERO
    n0 = np.int32(0)
    n1 = np.int32(0)
    n2 = np.int32(0)
    n = sa.shape[0]
    if unit:
        for x in range(n):
            sv = sa[x]
            cv = ca[x]
            q = sv * sv + cv * cv
            un = _unit_column(sv, cv, period, inv_period, lo)
            rr = _U8_VALID if q >= thr2 else _U8_LOW
            rr = _U8_SAT if mx[x] > top else rr
            up[x] = un if rr == _U8_VALID else _NAN
            reason[x] = rr
            mod[x] = _NAN if rr == _U8_SAT else norm * math.sqrt(q)
            n0 = _inc(n0, rr == _U8_VALID)
            n1 = _inc(n1, rr == _U8_LOW)
    elif wrap > _ZERO:
        for x in range(n):
            sv = sa[x]
            cv = ca[x]
            q = sv * sv + cv * cv
            uc = u[x]
            un = _step_column(sv, cv, uc, period, inv_period)
            rr = _merge(r[x], q, thr2, uc, un, tol_px)
            rr = _U8_SAT if mx[x] > top else rr
            up[x] = _wrap(un, wrap, inv_wrap, lo) if rr == _U8_VALID else _NAN
            mod[x] = _NAN if rr == _U8_SAT else norm * math.sqrt(q)
            reason[x] = rr
            n0 = _inc(n0, rr == _U8_VALID)
            n1 = _inc(n1, rr == _U8_LOW)
            n2 = _inc(n2, rr == _U8_ORDER)
    else:
        for x in range(n):
            sv = sa[x]
            cv = ca[x]
            q = sv * sv + cv * cv
            uc = u[x]
            un = _step_column(sv, cv, uc, period, inv_period)
            rr = _merge(r[x], q, thr2, uc, un, tol_px)
            rr = _U8_SAT if mx[x] > top else rr
            up[x] = un if rr == _U8_VALID else _NAN
            mod[x] = _NAN if rr == _U8_SAT else norm * math.sqrt(q)
            reason[x] = rr
            n0 = _inc(n0, rr == _U8_VALID)
            n1 = _inc(n1, rr == _U8_LOW)
            n2 = _inc(n2, rr == _U8_ORDER)
    counts[0] += n0
    counts[1] += n1
    counts[2] += n2
    counts[3] += n - n0 - n1 - n2


@nb.njit(fastmath=_FM, cache=True)
def _row_group(frames, sins, coss, k0, k1, y, sa, ca, mx):
    """Add row y of the frames k0 .. k1 - 1 of one group into sa, ca; their maximum into mx.

    The first pass assigns the sums. At most six frame rows are read at once (dif3).
    """
    n = k1 - k0
    first = True
    if n % 2 == 0:
        # even N: frame k0 + i and k0 + i + N/2 have opposite weights
        half = n // 2
        i = 0
        while i < half:
            a = k0 + i
            b = a + half
            if half - i >= 3:
                _row_dif3(frames[a, y], frames[b, y], frames[a + 1, y], frames[b + 1, y],
                          frames[a + 2, y], frames[b + 2, y], sins[a], coss[a], sins[a + 1],
                          coss[a + 1], sins[a + 2], coss[a + 2], first, sa, ca, mx)
                i += 3
            elif half - i == 2:
                _row_dif2(frames[a, y], frames[b, y], frames[a + 1, y], frames[b + 1, y],
                          sins[a], coss[a], sins[a + 1], coss[a + 1], first, sa, ca, mx)
                i += 2
            else:
                _row_dif1(frames[a, y], frames[b, y], sins[a], coss[a], first, sa, ca, mx)
                i += 1
            first = False
    else:
        k = k0
        while k < k1:
            # frames in fours, then twos, then one: fewer passes over the sums
            if k1 - k >= 4:
                _row_acc4(frames[k, y], frames[k + 1, y], frames[k + 2, y], frames[k + 3, y],
                          sins[k], coss[k], sins[k + 1], coss[k + 1], sins[k + 2],
                          coss[k + 2], sins[k + 3], coss[k + 3], first, sa, ca, mx)
                k += 4
            elif k1 - k >= 2:
                _row_acc2(frames[k, y], frames[k + 1, y], sins[k], coss[k], sins[k + 1],
                          coss[k + 1], first, sa, ca, mx)
                k += 2
            else:
                _row_acc1(frames[k, y], sins[k], coss[k], first, sa, ca, mx)
                k += 1
            first = False


@nb.njit(parallel=True, nogil=True, fastmath=_FM, cache=True)
def _decode_batch(frames, sins, coss, group_start, periods, norms, thr2, lo, tol, top, wrap,
                  n_chunks, up, mod, reason, counts):
    """Decode rows chunk by chunk (prange), each row completely before the next one.

    Per chunk five row buffers (sums, column, reason, maximum; 9 to 13 bytes a pixel of
    one row): the working set does not grow with the image height and stays in the
    first-level caches of any x86-64 core up to widths of about 2500 px (L2 beyond).
    """
    n_frames, h, w = frames.shape
    n_groups = periods.shape[0]
    for b in nb.prange(n_chunks):
        sa = np.empty(w, np.float32)
        ca = np.empty(w, np.float32)
        u = np.empty(w, np.float32)
        r = np.empty(w, np.uint8)
        mx = np.empty(w, frames.dtype)
        for y in range(b * h // n_chunks, (b + 1) * h // n_chunks):
            mx[:] = 0
            for g in range(n_groups):
                _row_group(frames, sins, coss, group_start[g], group_start[g + 1], y, sa, ca,
                           mx)
                if g == n_groups - 1:
                    _row_final(sa, ca, g == 0, norms[g], periods[g], lo, thr2[g], tol, wrap,
                               top, u, r, mx, up[y], mod[y], reason[y], counts[b])
                elif g == 0:
                    _row_unit(sa, ca, periods[g], lo, thr2[g], u, r)
                else:
                    _row_step(sa, ca, periods[g], thr2[g], tol, u, r)


@nb.njit(fastmath=_FM, cache=True)
def _row_sample_acc(fr, sk, ck, first, n, s, c, mx):
    """Weighted sums and maximum of the first n pixels of a frame row (assigned if first)."""
    for x in range(n):
        v = fr[x]
        a = np.float32(v)
        s[x] = _put(first, s[x], a * sk)
        c[x] = _put(first, c[x], a * ck)
        mx[x] = v if first else max(mx[x], v)


@nb.njit(nogil=True, fastmath=_FM, cache=True)
def _subsample_modulation(frames, sins, coss, group_start, norms, sy, sx, top, out):
    """B' of every group on the subsample frames[:, ::sy, ::sx]; NaN if saturated.

    out : (n_groups, ceil(H / sy), ceil(W / sx)) float32, DN. Serial: 0.2 to 0.7 ms (warm
    or cold caches) at 2560 x 2048, where a parallel launch on a loaded machine can wait a
    time slice for its second thread.
    """
    n_groups = norms.shape[0]
    ny = out.shape[1]
    nx = out.shape[2]
    # every pixel of a sampled row, then every sx-th picked: sx times the arithmetic, but
    # vectorised (strided loads are not), several times faster
    n = (nx - 1) * sx + 1
    s = np.empty(n, np.float32)
    c = np.empty(n, np.float32)
    mx = np.empty(n, frames.dtype)
    for i in range(ny):
        y = i * sy
        for g in range(n_groups):
            k0 = group_start[g]
            for k in range(k0, group_start[g + 1]):
                _row_sample_acc(frames[k, y], sins[k], coss[k], k == k0, n, s, c, mx)
            # a pixel saturated in a frame of the group is left out of its reference
            for j in range(nx):
                x = j * sx
                m = norms[g] * math.sqrt(s[x] * s[x] + c[x] * c[x])
                out[g, i, j] = _NAN if mx[x] > top else m


@nb.njit(fastmath=_FM, cache=True)
def _row_stream_acc(fr, s, c, top, first, sa, ca):
    for x in range(fr.shape[0]):
        v = fr[x]
        a = np.float32(v)
        sa[x] = _put(first, sa[x], a * s) if v <= top else _NAN
        ca[x] = _put(first, ca[x], a * c)


@nb.njit(parallel=True, nogil=True, fastmath=_FM, cache=True)
def _accumulate(frame, s, c, top, first, s_acc, c_acc):
    h, w = frame.shape
    for y in nb.prange(h):
        _row_stream_acc(frame[y], s, c, top, first, s_acc[y], c_acc[y])


@nb.njit(fastmath=_FM, cache=True)
def _row_stream_fold(sa, ca, r, last, norm, wrap, lo, u, up, mod, reason, counts):
    """Saturation (NaN sums) into the row's reasons; on the last group, the outputs."""
    n0 = np.int32(0)
    n1 = np.int32(0)
    n2 = np.int32(0)
    n = sa.shape[0]
    for x in range(n):
        rr = _U8_SAT if sa[x] != sa[x] else r[x]
        reason[x] = rr
        n0 = _inc(n0, rr == _U8_VALID)
        n1 = _inc(n1, rr == _U8_LOW)
        n2 = _inc(n2, rr == _U8_ORDER)
    if last:
        inv_wrap = _ONE / wrap if wrap > _ZERO else _ZERO
        for x in range(n):
            rr = reason[x]
            uu = _wrap(u[x], wrap, inv_wrap, lo) if wrap > _ZERO else u[x]
            up[x] = uu if rr == _U8_VALID else _NAN
            sv = sa[x]
            cv = ca[x]
            mod[x] = _NAN if rr == _U8_SAT else norm * math.sqrt(sv * sv + cv * cv)
    else:
        for x in range(n):
            up[x] = u[x]
    counts[0] += n0
    counts[1] += n1
    counts[2] += n2
    counts[3] += n - n0 - n1 - n2


@nb.njit(parallel=True, nogil=True, fastmath=_FM, cache=True)
def _complete_group(frame, s, c, top, s_acc, c_acc, g, last, norm, period, lo, thr2, tol,
                    wrap, n_blocks, up, reason, mod, counts):
    h, w = frame.shape
    for b in nb.prange(n_blocks):
        u = np.empty(w, np.float32)
        r = np.empty(w, np.uint8)
        for y in range(b * h // n_blocks, (b + 1) * h // n_blocks):
            sa = s_acc[y]
            ca = c_acc[y]
            _row_stream_acc(frame[y], s, c, top, False, sa, ca)
            if g == 0:
                _row_unit(sa, ca, period, lo, thr2, u, r)
            else:
                u[:] = up[y]
                r[:] = reason[y]
                _row_step(sa, ca, period, thr2, tol, u, r)
            _row_stream_fold(sa, ca, r, last, norm, wrap, lo, u, up[y], mod[y], reason[y],
                             counts[b])


def aligned_empty(shape, dtype, offset):
    """np.empty whose data starts `offset` bytes past a 4 KiB boundary.

    Large arrays otherwise all start at the same offset (fresh pages), so that element i of
    two of them is 4 KiB-aliased, and a load after a store to the other stalls.
    """
    dtype = np.dtype(dtype)
    n = int(np.prod(shape)) * dtype.itemsize
    buf = np.empty(n + 4096, np.uint8)
    start = (offset - buf.ctypes.data) % 4096
    return buf[start:start + n].view(dtype).reshape(shape)


def _references(a):
    """Reference counts of an array and of the buffer that owns its memory."""
    return sys.getrefcount(a), sys.getrefcount(a.base)


class OutputPool:
    """Output arrays handed out again once nothing outside the pool refers to them.

    A freshly allocated 20 MB array costs its page faults (the kernel zeroes every page) on
    first write, a few ms per decode at full resolution; re-using the arrays of a result
    the caller has dropped avoids that. An array is free when its reference count and that
    of its memory's owner are what the pool alone holds: any result, view or memoryview a
    caller keeps holds one of them, so a kept result is never overwritten. Thread-safe.

    Parameters
    ----------
    per_key : int
        Arrays kept per (shape, dtype, offset); more in use at once are allocated unpooled.
    max_keys : int
        Distinct (shape, dtype, offset) kept; the least recently used is forgotten.
    """

    def __init__(self, per_key=2, max_keys=6):
        self._per_key = int(per_key)
        self._max_keys = int(max_keys)
        self._lock = threading.Lock()
        self._arrays = OrderedDict()
        self._free_refs = None

    def take(self, shape, dtype, offset):
        """An array (uninitialised) of this shape and dtype, `offset` bytes past 4 KiB."""
        key = (tuple(int(n) for n in shape), np.dtype(dtype).str, int(offset))
        with self._lock:
            arrays = self._arrays.get(key)
            if arrays is None:
                arrays = self._arrays[key] = []
                while len(self._arrays) > self._max_keys:
                    self._arrays.popitem(last=False)
            else:
                self._arrays.move_to_end(key)
            for a in arrays:
                if _references(a) == self._free_refs:
                    return a
            a = aligned_empty(key[0], dtype, offset)
            if len(arrays) < self._per_key:
                arrays.append(a)
                # measured in the same situation as the test above: the list, this frame
                self._free_refs = _references(a)
            return a

    def clear(self):
        """Forget every pooled array (memory is freed once no result holds it)."""
        with self._lock:
            self._arrays.clear()


def _top(saturation, dtype):
    """The largest unsaturated value (saturation - 1, at most the dtype's maximum) as dtype.

    The kernels test v > top: a comparison in the frames' own type (against an int64
    level, numba widens every pixel to 64 bits, a quarter of the vector lanes).
    """
    return np.dtype(dtype).type(min(int(saturation), int(np.iinfo(dtype).max) + 1) - 1)


def _thr2(thresholds, norms):
    """Thresholds on S^2 + C^2 instead of B' = norm sqrt(S^2 + C^2), float32."""
    t = np.asarray(thresholds, np.float64) / np.asarray(norms, np.float64)
    return (t * t).astype(np.float32)


class NumbaBackend:
    """The numba backend of `slvs_phase.decode`: the methods of `decode_numpy.NumpyBackend`.

    One instance per process (`slvs_phase.decode.backend` caches it): it owns the pool of
    output arrays (up, modulation, reason) that batch and streaming decodes re-use, at most
    2 sets for each of 3 image sizes (47 MB a set at 2560 x 2048).
    """

    name = 'numba'

    def __init__(self):
        self.pool = OutputPool()

    def _outputs(self, shape):
        return (self.pool.take(shape, np.float32, _OFFSET_UP),
                self.pool.take(shape, np.float32, _OFFSET_MOD),
                self.pool.take(shape, np.uint8, _OFFSET_REASON))

    def subsample_modulation(self, frames, layout, strides, saturation):
        """B' of every group on frames[:, ::sy, ::sx], NaN where saturated, DN.

        Returns
        -------
        ndarray, (n_groups, ceil(H / sy), ceil(W / sx)) float32
        """
        frames = np.ascontiguousarray(frames)
        _, h, w = frames.shape
        sy, sx = (int(v) for v in strides)
        out = np.empty((layout.n_groups, -(-h // sy), -(-w // sx)), np.float32)
        # serial (no lock needed), releases the GIL
        _subsample_modulation(frames, layout.sin, layout.cos, layout.group_start,
                              layout.norm.astype(np.float32), sy, sx,
                              _top(saturation, frames.dtype), out)
        return out

    def decode_batch(self, frames, layout, tol, saturation, thresholds):
        """Fused decode of a whole sequence: (up, modulation, reason, counts[4]), pooled."""
        frames = np.ascontiguousarray(frames)
        _, h, w = frames.shape
        up, mod, reason = self._outputs((h, w))
        n_chunks = max(1, min(h, _CHUNKS_PER_THREAD * nb.get_num_threads()))
        counts = np.zeros((n_chunks, 4), np.int64)
        with PARALLEL_LOCK, nb.parallel_chunksize(1):
            _decode_batch(frames, layout.sin, layout.cos, layout.group_start,
                          layout.periods.astype(np.float32), layout.norm.astype(np.float32),
                          _thr2(thresholds, layout.norm), np.float32(layout.lo),
                          np.float32(tol), _top(saturation, frames.dtype),
                          np.float32(layout.wrap), n_chunks, up, mod, reason, counts)
        return up, mod, reason, counts.sum(axis=0)

    def streaming_sums(self, layout, shape):
        """Running sums of one streaming decoder (`NumbaSums`), for frames of `shape`."""
        return NumbaSums(self, layout, shape)


class NumbaSums:
    """float32 running sums of a streamed sequence; the protocol of `decode_numpy.NumpySums`.

    A saturated pixel poisons the sine sum of its group with NaN, so no per-pixel state
    beyond the two sums is written per frame.
    """

    def __init__(self, backend, layout, shape):
        self._backend = backend
        self._layout = layout
        self._shape = tuple(shape)
        # offsets apart modulo 4 KiB: see aligned_empty
        self._s = aligned_empty(self._shape, np.float32, _OFFSET_S)
        self._c = aligned_empty(self._shape, np.float32, _OFFSET_C)
        self._up = self._mod = self._reason = self._counts = None

    def add(self, index, frame, saturation):
        """Fold frame `index` (not the last of its group) into the sums of its group."""
        lay = self._layout
        first = index == lay.group_start[lay.group_of[index]]
        with PARALLEL_LOCK:
            _accumulate(frame, lay.sin[index], lay.cos[index], _top(saturation, frame.dtype),
                        bool(first), self._s, self._c)

    def _group_threshold(self, index, frame, saturation, strides, threshold_of):
        """Threshold of the group being completed, from a subsample of the float32 sums."""
        lay = self._layout
        g = lay.group_of[index]
        sub = np.s_[::strides[0], ::strides[1]]
        f = frame[sub]
        sv = self._s[sub] + f.astype(np.float32) * lay.sin[index]
        cv = self._c[sub] + f.astype(np.float32) * lay.cos[index]
        m = np.float32(lay.norm[g]) * np.hypot(sv, cv)
        m[f >= saturation] = np.nan
        return threshold_of(m)

    def complete_group(self, index, frame, saturation, strides, threshold_of, tol):
        """Fold in the last frame of a group and unwrap it: `NumpySums.complete_group`."""
        lay = self._layout
        g = int(lay.group_of[index])
        last = g == lay.n_groups - 1
        thr = self._group_threshold(index, frame, saturation, strides, threshold_of)
        if self._up is None:
            self._up, self._mod, self._reason = self._backend._outputs(self._shape)
        h = frame.shape[0]
        n_blocks = max(1, min(h, 16 * nb.get_num_threads()))
        counts = np.zeros((n_blocks, 4), np.int64)
        norm = lay.norm[g]
        with PARALLEL_LOCK, nb.parallel_chunksize(1):
            _complete_group(frame, lay.sin[index], lay.cos[index],
                            _top(saturation, frame.dtype), self._s, self._c, g, last,
                            np.float32(norm), np.float32(lay.periods[g]), np.float32(lay.lo),
                            _thr2([thr], [norm])[0], np.float32(tol), np.float32(lay.wrap),
                            n_blocks, self._up, self._reason, self._mod, counts)
        if last:
            self._counts = counts.sum(axis=0)
        return thr

    def take_outputs(self):
        """(up, modulation, reason, counts) of the sequence; see `NumpySums.take_outputs`."""
        out = (self._up, self._mod, self._reason, self._counts)
        self._up = self._reason = self._mod = self._counts = None
        return out


def warm_up():
    """Compile (or load from the cache) every kernel for uint8 and uint16 frames.

    Read-only frames (e.g. numpy.frombuffer of bytes) are a numba type of their own and
    compile on first use instead.
    """
    layout = layout_of(PatternSet((PatternGroup(8.0, 3), PatternGroup(4.0, 4)), 8, 4))
    backend = NumbaBackend()
    for dtype in (np.uint8, np.uint16):
        frames = np.zeros((layout.count, 2, 3), dtype)
        backend.decode_batch(frames, layout, 0.25, 255, (1.0, 1.0))
        backend.subsample_modulation(frames, layout, (1, 1), 255)
        sums = backend.streaming_sums(layout, (2, 3))
        for k in range(layout.count):
            if k + 1 in layout.group_start:
                sums.complete_group(k, frames[k], 255, (1, 1), lambda m: 1.0, 0.25)
            else:
                sums.add(k, frames[k], 255)
        sums.take_outputs()
