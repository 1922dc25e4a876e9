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
_U8_VALID, _U8_LOW, _U8_ORDER, _U8_SAT = (np.uint8(v) for v in range(4))
#: rows per block of the batch kernel (sums of a block stay in L2; frames read in runs)
_BLOCK_ROWS = 16
#: offsets modulo 4 KiB of the large arrays (outputs, streaming sums) and of the batch
#: kernel's row buffers, chosen pairwise apart (see `aligned_empty`)
_OFFSET_UP, _OFFSET_MOD, _OFFSET_REASON, _OFFSET_VALID = 0, 2048, 1024, 3072
_OFFSET_S, _OFFSET_C = 512, 2560
_BLOCK_OFFSET = 256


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


# -- row helpers: small loops LLVM vectorises (runtime alias checks), called per row ----------

@nb.njit(fastmath=_FM, cache=True)
def _row_zero(sa, ca, mx):
    for x in range(sa.shape[0]):
        sa[x] = _ZERO
        ca[x] = _ZERO
        mx[x] = 0


@nb.njit(fastmath=_FM, cache=True)
def _row_acc1(f0, s0, c0, sa, ca, mx):
    for x in range(f0.shape[0]):
        v0 = f0[x]
        mx[x] = max(mx[x], v0)
        a = np.float32(v0)
        sa[x] += a * s0
        ca[x] += a * c0


@nb.njit(fastmath=_FM, cache=True)
def _row_acc2(f0, f1, s0, c0, s1, c1, sa, ca, mx):
    for x in range(f0.shape[0]):
        v0 = f0[x]
        v1 = f1[x]
        mx[x] = max(mx[x], max(v0, v1))
        a = np.float32(v0)
        b = np.float32(v1)
        sa[x] += a * s0 + b * s1
        ca[x] += a * c0 + b * c1


@nb.njit(fastmath=_FM, cache=True)
def _row_acc4(f0, f1, f2, f3, s0, c0, s1, c1, s2, c2, s3, c3, sa, ca, mx):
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
        sa[x] += (a * s0 + b * s1) + (d * s2 + e * s3)
        ca[x] += (a * c0 + b * c1) + (d * c2 + e * c3)


@nb.njit(fastmath=_FM, cache=True)
def _row_dif1(fa, fb, s0, c0, sa, ca, mx):
    """Frames n and n + N/2 of an even-N group carry opposite weights: add their difference."""
    for x in range(fa.shape[0]):
        va = fa[x]
        vb = fb[x]
        mx[x] = max(mx[x], max(va, vb))
        d = np.float32(va) - np.float32(vb)
        sa[x] += d * s0
        ca[x] += d * c0


@nb.njit(fastmath=_FM, cache=True)
def _row_dif2(fa0, fb0, fa1, fb1, s0, c0, s1, c1, sa, ca, mx):
    for x in range(fa0.shape[0]):
        va0 = fa0[x]
        vb0 = fb0[x]
        va1 = fa1[x]
        vb1 = fb1[x]
        mx[x] = max(mx[x], max(max(va0, vb0), max(va1, vb1)))
        d0 = np.float32(va0) - np.float32(vb0)
        d1 = np.float32(va1) - np.float32(vb1)
        sa[x] += d0 * s0 + d1 * s1
        ca[x] += d0 * c0 + d1 * c1


@nb.njit(fastmath=_FM, cache=True)
def _row_unit(sa, ca, norm, period, lo, thr, need_m, u, m, r):
    """Group 0 of a row: column from the unit-period phase; reason LOW_MODULATION or VALID.

    m (modulation, DN) is written only when `need_m`; otherwise the threshold is compared
    on S^2 + C^2 and the square root is saved.
    """
    inv_period = _ONE / period
    if need_m:
        for x in range(sa.shape[0]):
            sv = sa[x]
            cv = ca[x]
            mm = norm * math.sqrt(sv * sv + cv * cv)
            uu = atan2_f32(sv, cv) * _INV_2PI * period
            u[x] = uu - period * np.floor((uu - lo) * inv_period)
            m[x] = mm
            r[x] = _U8_VALID if mm >= thr else _U8_LOW
    else:
        thr2 = (thr / norm) * (thr / norm)
        for x in range(sa.shape[0]):
            sv = sa[x]
            cv = ca[x]
            uu = atan2_f32(sv, cv) * _INV_2PI * period
            u[x] = uu - period * np.floor((uu - lo) * inv_period)
            r[x] = _U8_VALID if sv * sv + cv * cv >= thr2 else _U8_LOW


@nb.njit(fastmath=_FM, cache=True)
def _row_step(sa, ca, norm, period, thr, tol, need_m, wrap, lo, u, m, r):
    """Group g > 0 of a row: Eq. 5 from the coarser u, order check; u, r (and m) updated.

    wrap > 0 (last group of a periodic set): u is finally wrapped into [lo, lo + wrap).
    """
    inv_period = _ONE / period
    tol_px = tol * period
    thr2 = (thr / norm) * (thr / norm)
    for x in range(sa.shape[0]):
        sv = sa[x]
        cv = ca[x]
        t = atan2_f32(sv, cv) * _INV_2PI
        uc = u[x]
        k = np.floor(uc * inv_period - t + _HALF)
        un = (k + t) * period
        u[x] = un
        low = _U8_LOW if not (sv * sv + cv * cv >= thr2) else _U8_VALID
        bad = _U8_ORDER if not (abs(uc - un) <= tol_px) else _U8_VALID
        rr = r[x]
        r[x] = rr if rr != _U8_VALID else (low if low != _U8_VALID else bad)
    if need_m:
        for x in range(sa.shape[0]):
            sv = sa[x]
            cv = ca[x]
            m[x] = norm * math.sqrt(sv * sv + cv * cv)
    if wrap > _ZERO:
        inv_wrap = _ONE / wrap
        for x in range(sa.shape[0]):
            uu = u[x]
            u[x] = uu - wrap * np.floor((uu - lo) * inv_wrap)


@nb.njit(fastmath=_FM, cache=True)
def _row_out(u, m, r, mx, sat, up, mod, reason, valid, counts):
    n0 = 0
    n1 = 0
    n2 = 0
    n3 = 0
    for x in range(u.shape[0]):
        rr = _U8_SAT if mx[x] >= sat else r[x]
        ok = rr == _U8_VALID
        up[x] = u[x] if ok else _NAN
        mod[x] = _NAN if rr == _U8_SAT else m[x]
        reason[x] = rr
        valid[x] = ok
        n0 += rr == _U8_VALID
        n1 += rr == _U8_LOW
        n2 += rr == _U8_ORDER
        n3 += rr == _U8_SAT
    counts[0] += n0
    counts[1] += n1
    counts[2] += n2
    counts[3] += n3


@nb.njit(parallel=True, fastmath=_FM, cache=True)
def _decode_batch(frames, sins, coss, group_start, periods, norms, thresholds, lo, tol, sat,
                  wrap, n_blocks, up, mod, reason, valid, counts):
    n_frames, h, w = frames.shape
    n_groups = periods.shape[0]
    for b in nb.prange(n_blocks):
        y0 = b * h // n_blocks
        y1 = (b + 1) * h // n_blocks
        rows = y1 - y0
        # the four float row buffers of the block sit 1 KiB apart modulo 4 KiB, and away
        # from the outputs' offsets: a load after a store to an address 4 KiB apart
        # stalls (4K aliasing), which otherwise happens on every pixel
        region = ((rows * w * 4 + 4095) // 4096) * 1024          # float32 elements
        fbuf = np.empty(4 * region + 2048, np.float32)
        f0 = ((_BLOCK_OFFSET - fbuf.ctypes.data % 4096) % 4096) // 4
        sa = fbuf[f0:f0 + rows * w].reshape((rows, w))
        f1 = f0 + region + 256
        ca = fbuf[f1:f1 + rows * w].reshape((rows, w))
        f2 = f1 + region + 256
        u = fbuf[f2:f2 + rows * w].reshape((rows, w))
        f3 = f2 + region + 256
        m = fbuf[f3:f3 + rows * w].reshape((rows, w))
        mx = np.empty((rows, w), frames.dtype)
        r = np.empty((rows, w), np.uint8)
        for j in range(rows):
            _row_zero(sa[j], ca[j], mx[j])
        for g in range(n_groups):
            k0 = group_start[g]
            k1 = group_start[g + 1]
            if g > 0:
                for j in range(rows):
                    sa[j, :] = _ZERO
                    ca[j, :] = _ZERO
            n = k1 - k0
            if n % 2 == 0:
                # even N: frame k0 + i and k0 + i + N/2 have opposite weights
                half = n // 2
                i = 0
                while i < half:
                    a = k0 + i
                    if half - i >= 2:
                        for j in range(rows):
                            y = y0 + j
                            _row_dif2(frames[a, y], frames[a + half, y], frames[a + 1, y],
                                      frames[a + 1 + half, y], sins[a], coss[a], sins[a + 1],
                                      coss[a + 1], sa[j], ca[j], mx[j])
                        i += 2
                    else:
                        for j in range(rows):
                            y = y0 + j
                            _row_dif1(frames[a, y], frames[a + half, y], sins[a], coss[a],
                                      sa[j], ca[j], mx[j])
                        i += 1
            else:
                k = k0
                while k < k1:
                    # frames in fours, then twos, then one: fewer passes over the sums
                    if k1 - k >= 4:
                        for j in range(rows):
                            y = y0 + j
                            _row_acc4(frames[k, y], frames[k + 1, y], frames[k + 2, y],
                                      frames[k + 3, y], sins[k], coss[k], sins[k + 1],
                                      coss[k + 1], sins[k + 2], coss[k + 2], sins[k + 3],
                                      coss[k + 3], sa[j], ca[j], mx[j])
                        k += 4
                    elif k1 - k >= 2:
                        for j in range(rows):
                            y = y0 + j
                            _row_acc2(frames[k, y], frames[k + 1, y], sins[k], coss[k],
                                      sins[k + 1], coss[k + 1], sa[j], ca[j], mx[j])
                        k += 2
                    else:
                        for j in range(rows):
                            _row_acc1(frames[k, y0 + j], sins[k], coss[k], sa[j], ca[j],
                                      mx[j])
                        k += 1
            last = g == n_groups - 1
            for j in range(rows):
                if g == 0:
                    _row_unit(sa[j], ca[j], norms[g], periods[g], lo, thresholds[g], last,
                              u[j], m[j], r[j])
                else:
                    _row_step(sa[j], ca[j], norms[g], periods[g], thresholds[g], tol, last,
                              wrap if last else _ZERO, lo, u[j], m[j], r[j])
                if last:
                    # while the row's buffers are still in L1
                    y = y0 + j
                    _row_out(u[j], m[j], r[j], mx[j], sat, up[y], mod[y], reason[y],
                             valid[y], counts[b])


@nb.njit(fastmath=_FM, cache=True)
def _row_stream_acc(fr, s, c, sat, first, sa, ca):
    if first:
        for x in range(fr.shape[0]):
            v = fr[x]
            a = np.float32(v)
            sa[x] = a * s if v < sat else _NAN
            ca[x] = a * c
    else:
        for x in range(fr.shape[0]):
            v = fr[x]
            a = np.float32(v)
            sa[x] = sa[x] + a * s if v < sat else _NAN
            ca[x] = ca[x] + a * c


@nb.njit(parallel=True, fastmath=_FM, cache=True)
def _accumulate(frame, s, c, sat, first, s_acc, c_acc):
    h, w = frame.shape
    for y in nb.prange(h):
        _row_stream_acc(frame[y], s, c, sat, first, s_acc[y], c_acc[y])


@nb.njit(fastmath=_FM, cache=True)
def _row_stream_last(fr, s, c, sat, sa, ca):
    """Add the group's last frame in place; saturated pixels get NaN in sa."""
    for x in range(fr.shape[0]):
        v = fr[x]
        a = np.float32(v)
        sa[x] = sa[x] + a * s if v < sat else _NAN
        ca[x] = ca[x] + a * c


@nb.njit(fastmath=_FM, cache=True)
def _row_stream_fold(sa, prev_r, r_tmp, last, u, m, up, mod, reason, valid, counts):
    """Merge the group's reasons (and saturation from NaN sums) into the row's state."""
    n0 = 0
    n1 = 0
    n2 = 0
    n3 = 0
    for x in range(sa.shape[0]):
        rp = prev_r[x]
        rr = r_tmp[x] if rp == _U8_VALID else rp
        rr = _U8_SAT if sa[x] != sa[x] else rr
        reason[x] = rr
        n0 += rr == _U8_VALID
        n1 += rr == _U8_LOW
        n2 += rr == _U8_ORDER
        n3 += rr == _U8_SAT
    if last:
        for x in range(sa.shape[0]):
            rr = reason[x]
            ok = rr == _U8_VALID
            up[x] = u[x] if ok else _NAN
            mod[x] = _NAN if rr == _U8_SAT else m[x]
            valid[x] = ok
    else:
        for x in range(sa.shape[0]):
            up[x] = u[x]
    counts[0] += n0
    counts[1] += n1
    counts[2] += n2
    counts[3] += n3


@nb.njit(parallel=True, fastmath=_FM, cache=True)
def _complete_group(frame, s, c, sat, s_acc, c_acc, g, last, norm, period, lo, thr, tol,
                    wrap, n_blocks, up, reason, mod, valid, counts):
    h, w = frame.shape
    for b in nb.prange(n_blocks):
        u = np.empty(w, np.float32)
        m = np.empty(w, np.float32)
        r = np.empty(w, np.uint8)
        r0 = np.zeros(w, np.uint8)
        for y in range(b * h // n_blocks, (b + 1) * h // n_blocks):
            sa = s_acc[y]
            ca = c_acc[y]
            _row_stream_last(frame[y], s, c, sat, sa, ca)
            if g == 0:
                _row_unit(sa, ca, norm, period, lo, thr, last, u, m, r)
                _row_stream_fold(sa, r0, r, last, u, m, up[y], mod[y], reason[y], valid[y],
                                 counts[b])
            else:
                u[:] = up[y]
                r[:] = _U8_VALID
                _row_step(sa, ca, norm, period, thr, tol, last, wrap if last else _ZERO, lo,
                          u, m, r)
                _row_stream_fold(sa, reason[y], r, last, u, m, up[y], mod[y], reason[y],
                                 valid[y], counts[b])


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


def decode_batch(frames, layout, tol, saturation, thresholds):
    """Fused decode of a whole sequence: (up, modulation, reason, valid, counts[4])."""
    _, h, w = frames.shape
    frames = np.ascontiguousarray(frames)
    up = aligned_empty((h, w), np.float32, _OFFSET_UP)
    mod = aligned_empty((h, w), np.float32, _OFFSET_MOD)
    reason = aligned_empty((h, w), np.uint8, _OFFSET_REASON)
    valid = aligned_empty((h, w), np.bool_, _OFFSET_VALID)
    n_blocks = max(1, min(h // _BLOCK_ROWS, 64 * nb.get_num_threads()))
    counts = np.zeros((n_blocks, 4), np.int64)
    sat = min(int(saturation), int(np.iinfo(frames.dtype).max) + 1)
    with _lock, nb.parallel_chunksize(1):
        _decode_batch(frames, layout.sin, layout.cos, layout.group_start,
                      layout.periods.astype(np.float32), layout.norm.astype(np.float32),
                      np.asarray(thresholds, np.float32), np.float32(layout.lo),
                      np.float32(tol), sat, np.float32(layout.wrap), n_blocks, up, mod,
                      reason, valid, counts)
    return up, mod, reason, valid, counts.sum(axis=0)


def accumulate(frame, s, c, saturation, first, s_acc, c_acc):
    """Add one frame (weights s, c) into the float32 sums; NaN in s_acc marks saturation."""
    sat = min(int(saturation), int(np.iinfo(frame.dtype).max) + 1)
    with _lock:
        _accumulate(frame, np.float32(s), np.float32(c), sat, bool(first), s_acc, c_acc)


def complete_group(frame, s, c, saturation, s_acc, c_acc, g, last, norm, period, lo, thr,
                   tol, wrap, up, reason, mod, valid):
    """Add the last frame of group g and fold it into up / reason (/ mod, valid if last)."""
    h, w = frame.shape
    n_blocks = max(1, min(h, 16 * nb.get_num_threads()))
    counts = np.zeros((n_blocks, 4), np.int64)
    sat = min(int(saturation), int(np.iinfo(frame.dtype).max) + 1)
    with _lock, nb.parallel_chunksize(1):
        _complete_group(frame, np.float32(s), np.float32(c), sat, s_acc, c_acc, int(g),
                        bool(last), np.float32(norm), np.float32(period), np.float32(lo),
                        np.float32(thr), np.float32(tol), np.float32(wrap), n_blocks, up,
                        reason, mod, valid, counts)
    return counts.sum(axis=0)


def warm_up():
    """Compile (or load from the cache) every kernel for uint8 and uint16 frames.

    Read-only frames (e.g. numpy.frombuffer of bytes) are a numba type of their own and
    compile on first use instead.
    """
    from slvs_phase.decode import _Layout
    from slvs_phase.patterns import PatternGroup, PatternSet
    ps = PatternSet((PatternGroup(8.0, 3), PatternGroup(4.0, 4)), 8, 4)   # odd and even N
    layout = _Layout(ps)
    for dtype in (np.uint8, np.uint16):
        frames = np.zeros((ps.count, 2, 3), dtype)
        decode_batch(frames, layout, 0.25, 255, (1.0, 1.0))
        s_acc = np.zeros((2, 3), np.float32)
        c_acc = np.zeros((2, 3), np.float32)
        up = np.zeros((2, 3), np.float32)
        mod = np.zeros((2, 3), np.float32)
        reason = np.zeros((2, 3), np.uint8)
        valid = np.zeros((2, 3), np.bool_)
        accumulate(frames[0], 0.5, 0.5, 255, True, s_acc, c_acc)
        accumulate(frames[0], 0.5, 0.5, 255, False, s_acc, c_acc)
        for g, last in ((0, False), (1, True)):
            complete_group(frames[0], 0.5, 0.5, 255, s_acc, c_acc, g, last, 1.0, 8.0, -0.5,
                           1.0, 0.25, 8.0, up, reason, mod, valid)
