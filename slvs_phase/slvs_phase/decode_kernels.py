"""Numba kernels of `slvs_phase.decode`: fused, row-parallel, float32, polynomial atan2.

Same definitions as the numpy reference in `slvs_phase.decode` (which the tests compare
against). The batch kernel reads every frame once, row by row, keeping the running sums of
one row in cache; the streaming kernels add one frame into full-size float32 sums and mark
saturation by poisoning the sine sum with NaN, so no extra per-pixel state is written.

Compiled with cache=True (first call in a fresh checkout compiles for a few seconds, later
processes load the cache); `warm_up()` compiles the uint8 and uint16 variants. Calls are
serialised by a lock: numba's default threading layer is not safe for concurrent parallel
calls from several Python threads.
"""

import math
import threading

import numba as nb
import numpy as np

_lock = threading.Lock()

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

_R_VALID, _R_LOW, _R_ORDER, _R_SAT = 0, 1, 2, 3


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
def _finish_pixel(sv, cv, norm, g, period, lo, up_prev, r, thr, tol):
    """Phase, modulation, unwrapped column and reason of one pixel of group g."""
    t = atan2_f32(sv, cv) * _INV_2PI
    m = norm * math.sqrt(sv * sv + cv * cv)
    if r == _R_VALID and not (m >= thr):
        r = _R_LOW
    if g == 0:
        u = t * period
        u = u - period * math.floor((u - lo) / period)
    else:
        k = math.floor(up_prev / period - t + _HALF)
        u = (k + t) * period
        if r == _R_VALID and not (abs(up_prev - u) <= tol * period):
            r = _R_ORDER
    return u, m, r


@nb.njit(parallel=True, fastmath=_FM, cache=True)
def _decode_batch(frames, sins, coss, group_start, periods, norms, thresholds, lo, tol, sat,
                  n_blocks, up, mod, reason, counts):
    n_frames, h, w = frames.shape
    n_groups = periods.shape[0]
    for b in nb.prange(n_blocks):
        y0 = b * h // n_blocks
        y1 = (b + 1) * h // n_blocks
        s_acc = np.empty(w, np.float32)
        c_acc = np.empty(w, np.float32)
        u_row = np.empty(w, np.float32)
        r_row = np.empty(w, np.uint8)
        m_row = np.empty(w, np.float32)
        mx = np.empty(w, frames.dtype)
        for y in range(y0, y1):
            for x in range(w):
                r_row[x] = _R_VALID
                mx[x] = 0
            for g in range(n_groups):
                k0 = group_start[g]
                k1 = group_start[g + 1]
                s = sins[k0]
                c = coss[k0]
                for x in range(w):
                    v = frames[k0, y, x]
                    mx[x] = max(mx[x], v)
                    fv = np.float32(v)
                    s_acc[x] = fv * s
                    c_acc[x] = fv * c
                for k in range(k0 + 1, k1):
                    s = sins[k]
                    c = coss[k]
                    for x in range(w):
                        v = frames[k, y, x]
                        mx[x] = max(mx[x], v)
                        fv = np.float32(v)
                        s_acc[x] += fv * s
                        c_acc[x] += fv * c
                norm = norms[g]
                period = periods[g]
                thr = thresholds[g]
                for x in range(w):
                    u, m, r = _finish_pixel(s_acc[x], c_acc[x], norm, g, period, lo, u_row[x],
                                            r_row[x], thr, tol)
                    u_row[x] = u
                    m_row[x] = m
                    r_row[x] = r
            n0 = 0
            n1 = 0
            n2 = 0
            n3 = 0
            for x in range(w):
                r = r_row[x]
                if mx[x] >= sat:
                    r = _R_SAT
                up[y, x] = u_row[x] if r == _R_VALID else _NAN
                mod[y, x] = _NAN if r == _R_SAT else m_row[x]
                reason[y, x] = r
                n0 += r == _R_VALID
                n1 += r == _R_LOW
                n2 += r == _R_ORDER
                n3 += r == _R_SAT
            counts[y, 0] = n0
            counts[y, 1] = n1
            counts[y, 2] = n2
            counts[y, 3] = n3


@nb.njit(parallel=True, fastmath=_FM, cache=True)
def _accumulate(frame, s, c, sat, first, s_acc, c_acc):
    h, w = frame.shape
    for y in nb.prange(h):
        if first:
            for x in range(w):
                v = frame[y, x]
                fv = np.float32(v)
                s_acc[y, x] = fv * s if v < sat else _NAN
                c_acc[y, x] = fv * c
        else:
            for x in range(w):
                v = frame[y, x]
                fv = np.float32(v)
                s_acc[y, x] = s_acc[y, x] + fv * s if v < sat else _NAN
                c_acc[y, x] = c_acc[y, x] + fv * c


@nb.njit(parallel=True, fastmath=_FM, cache=True)
def _complete_group(frame, s, c, sat, s_acc, c_acc, g, last, norm, period, lo, thr, tol,
                    up, reason, mod, counts):
    h, w = frame.shape
    for y in nb.prange(h):
        n0 = 0
        n1 = 0
        n2 = 0
        n3 = 0
        for x in range(w):
            v = frame[y, x]
            fv = np.float32(v)
            sv = s_acc[y, x] + fv * s
            cv = c_acc[y, x] + fv * c
            saturated = not (v < sat) or sv != sv
            r = reason[y, x] if g > 0 else np.uint8(_R_VALID)
            u, m, r = _finish_pixel(sv, cv, norm, g, period, lo, up[y, x], r, thr, tol)
            if saturated:
                r = _R_SAT
            if last:
                up[y, x] = u if r == _R_VALID else _NAN
                mod[y, x] = _NAN if r == _R_SAT else m
            else:
                up[y, x] = u
            reason[y, x] = r
            n0 += r == _R_VALID
            n1 += r == _R_LOW
            n2 += r == _R_ORDER
            n3 += r == _R_SAT
        counts[y, 0] = n0
        counts[y, 1] = n1
        counts[y, 2] = n2
        counts[y, 3] = n3


def decode_batch(frames, layout, tol, saturation, thresholds):
    """Fused decode of a whole sequence: (up, modulation, reason, counts[4])."""
    _, h, w = frames.shape
    frames = np.ascontiguousarray(frames)
    up = np.empty((h, w), np.float32)
    mod = np.empty((h, w), np.float32)
    reason = np.empty((h, w), np.uint8)
    counts = np.empty((h, 4), np.int64)
    sat = min(int(saturation), int(np.iinfo(frames.dtype).max) + 1)
    with _lock:
        _decode_batch(frames, layout.sin, layout.cos, layout.group_start,
                      layout.periods.astype(np.float32), layout.norm.astype(np.float32),
                      np.asarray(thresholds, np.float32), np.float32(layout.lo),
                      np.float32(tol), sat, min(h, 8 * nb.get_num_threads()),
                      up, mod, reason, counts)
    return up, mod, reason, counts.sum(axis=0)


def accumulate(frame, s, c, saturation, first, s_acc, c_acc):
    """Add one frame (weights s, c) into the float32 sums; NaN in s_acc marks saturation."""
    sat = min(int(saturation), int(np.iinfo(frame.dtype).max) + 1)
    with _lock:
        _accumulate(frame, np.float32(s), np.float32(c), sat, bool(first), s_acc, c_acc)


def complete_group(frame, s, c, saturation, s_acc, c_acc, g, last, norm, period, lo, thr,
                   tol, up, reason, mod):
    """Add the last frame of group g and fold the group into up / reason (/ mod if last)."""
    h, w = frame.shape
    counts = np.empty((h, 4), np.int64)
    sat = min(int(saturation), int(np.iinfo(frame.dtype).max) + 1)
    with _lock:
        _complete_group(frame, np.float32(s), np.float32(c), sat, s_acc, c_acc, int(g),
                        bool(last), np.float32(norm), np.float32(period), np.float32(lo),
                        np.float32(thr), np.float32(tol), up, reason, mod, counts)
    return counts.sum(axis=0)


def warm_up():
    """Compile (or load from the cache) every kernel for uint8 and uint16 frames."""
    from slvs_phase.decode import _Layout
    from slvs_phase.patterns import PatternGroup, PatternSet
    ps = PatternSet((PatternGroup(8.0, 3), PatternGroup(4.0, 3)), 8, 4)
    layout = _Layout(ps)
    for dtype in (np.uint8, np.uint16):
        frames = np.zeros((ps.count, 2, 3), dtype)
        decode_batch(frames, layout, 0.25, 255, (1.0, 1.0))
        s_acc = np.zeros((2, 3), np.float32)
        c_acc = np.zeros((2, 3), np.float32)
        up = np.zeros((2, 3), np.float32)
        mod = np.zeros((2, 3), np.float32)
        reason = np.zeros((2, 3), np.uint8)
        accumulate(frames[0], 0.5, 0.5, 255, True, s_acc, c_acc)
        complete_group(frames[0], 0.5, 0.5, 255, s_acc, c_acc, 0, False, 1.0, 8.0, -0.5, 1.0,
                       0.25, up, reason, mod)
