"""Numba kernels of the feature extraction: one fused pass per row, no image-size temporaries.

Same definitions as the numpy reference, `extraction_backend.NumpyBackend` (which the
tests compare against, `backend='numpy'`; `extraction_backend.NumbaBackend` is the
adapter that calls these): the pipe's lit run per row, the per-row polynomial
vertex of the inverse depth (with re-centring), the model-cylinder vertex bias on each
row's own window and mask, and the seam band's per-pixel axial coordinates and off flags,
binned along the axis.

The per-row kernels loop over blocks of rows with `nb.prange` and are compiled twice:
serial, and parallel (parallel=True). Each is called through a wrapper of the same name
without the underscore: when the launching thread's numba thread count is 1 (`threads(1)`,
what `extract` sets by default) it runs the serial build, with no lock; otherwise the
parallel build, holding `slvs_phase.parallel.PARALLEL_LOCK` during the launch (numba's
threading layers must not see two parallel launches from two threads at once: the
decoder may share the process). Every row is computed as by a serial loop, so results do
not depend on the thread count. All kernels release the GIL (nogil), so executor threads
keep running. Compiled with cache=True; `warm_up()` compiles (or loads from the cache)
the kernels for the types extraction passes, so the first phase map is not slowed by
compilation. This module imports nothing of its callers (numba, numpy and the process's
parallel lock only).
"""

import contextlib
import functools
import math
import types

import numba as nb
import numpy as np

from slvs_phase.parallel import PARALLEL_LOCK

# error_model 'numpy': a float division by zero gives inf / NaN as in the numpy reference,
# and no per-division check (which keeps loops from vectorising) is compiled in
_NB = {'nogil': True, 'cache': True, 'error_model': 'numpy',
       'fastmath': {'nsz', 'arcp', 'contract', 'reassoc'}}
_NBP = dict(_NB, parallel=True)
# per-row helpers are inlined into the kernels' loops at numba IR level (as a call they
# cost up to 40 % more: the loops over the row's arrays lose their context)
_NBI = dict(_NB, inline='always')


class _RowKernel:
    """A kernel built serial and parallel; calls pick one by the thread's numba threads."""

    def __init__(self, fn):
        # a renamed copy, so that numba caches the two builds under different names
        name = fn.__name__ + '_serial'
        twin = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__)
        twin.__qualname__ = fn.__qualname__ + '_serial'
        self.serial = nb.njit(**_NB)(twin)
        self.parallel = nb.njit(**_NBP)(fn)
        functools.update_wrapper(self, fn)

    def __call__(self, *args):
        if nb.get_num_threads() == 1:
            return self.serial(*args)
        with PARALLEL_LOCK:
            return self.parallel(*args)


def _n_blocks(n):
    """Row blocks for a parallel kernel over n rows: a few per thread, for balance."""
    return max(1, min(int(n), 4 * nb.get_num_threads()))


@contextlib.contextmanager
def threads(n):
    """Limit the parallel kernels launched by this thread to n threads, 0 for all.

    numba's thread count is per launching thread, so other threads are not affected; the
    previous count is restored on exit.
    """
    if not n:
        yield
        return
    previous = nb.get_num_threads()
    nb.set_num_threads(min(int(n), nb.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        nb.set_num_threads(previous)


@nb.njit(**_NBI)
def _pipe_run_row(up, r, cs, g, min_run, Wc):
    """Longest bridged lit run of row r on the coarse grid: (start, end, keep, n_valid).

    One pass over the row's valid samples (the numpy reference's definition): a sample is
    lit when valid, or invalid with a valid sample at most g before and at most g after
    it. So valid samples whose gaps are at most g apart form one run (its fill: the valid
    ones), and a gap of L invalid samples with g < L < 2 g leaves an island of 2 g - L
    bridged, unlit samples (fill 0) in its middle. Runs compete in column order, the
    first of equally long ones wins.
    """
    n_valid = 0
    best_s, best_len, best_fill = -1, 0, 0
    s = -1            # start of the current run of valid samples, -1 before the first
    last = -1         # the last valid sample
    fill = 0
    for j in range(Wc):
        if not math.isfinite(up[r, j * cs]):
            continue
        n_valid += 1
        if s >= 0 and j - last - 1 <= g:
            fill += 1
            last = j
            continue
        if s >= 0:
            if last + 1 - s > best_len:
                best_s, best_len, best_fill = s, last + 1 - s, fill
            island = 2 * g - (j - last - 1)
            if island > best_len:
                best_s, best_len, best_fill = j - g, island, 0
        s, last, fill = j, j, 1
    if s >= 0 and last + 1 - s > best_len:
        best_s, best_len, best_fill = s, last + 1 - s, fill
    if best_s < 0:
        return 0, 0, False, n_valid
    keep = best_len >= min_run and best_fill >= 0.5 * best_len
    return best_s, best_s + best_len - 1, keep, n_valid


@_RowKernel
def _pipe_runs_rows(up, row_step, cs, g, min_run, n_blocks):
    H, W = up.shape
    n = (H + row_step - 1) // row_step
    Wc = (W + cs - 1) // cs
    start = np.zeros(n, np.int64)
    end = np.zeros(n, np.int64)
    keep = np.zeros(n, np.bool_)
    n_valid = np.zeros(n, np.int64)
    for blk in nb.prange(n_blocks):
        for i in range(blk * n // n_blocks, (blk + 1) * n // n_blocks):
            start[i], end[i], keep[i], n_valid[i] = _pipe_run_row(up, i * row_step, cs, g,
                                                                  min_run, Wc)
    return start, end, keep, n_valid.sum()


def pipe_runs_rows(up, row_step, cs, g, min_run):
    """Longest bridged lit run per sampled row, on the column grid j * cs.

    Returns (start, end, keep, n_valid): the run's first and last coarse column (int64,
    inclusive), whether the row keeps it (long enough, at least half lit), and the number
    of valid samples in the subsampled map (for its valid fraction).
    """
    n = (up.shape[0] + row_step - 1) // row_step
    return _pipe_runs_rows(up, row_step, cs, g, min_run, _n_blocks(n))


@nb.njit(**_NBI)
def _solve(G, b, d, A, x):
    """Solve G x = b into x (d x d, Gaussian elimination, partial pivoting; NaN if singular).

    A (d, d) is scratch.
    """
    for r in range(d):
        x[r] = b[r]
        for c in range(d):
            A[r, c] = G[r, c]
    for c in range(d):
        p = c
        for r in range(c + 1, d):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if A[p, c] == 0.0:
            x[:] = np.nan
            return
        if p != c:
            for k in range(d):
                A[c, k], A[p, k] = A[p, k], A[c, k]
            x[c], x[p] = x[p], x[c]
        for r in range(c + 1, d):
            f = A[r, c] / A[c, c]
            for k in range(c, d):
                A[r, k] -= f * A[c, k]
            x[r] -= f * x[c]
    for c in range(d - 1, -1, -1):
        s = x[c]
        for k in range(c + 1, d):
            s -= A[c, k] * x[k]
        x[c] = s / A[c, c]


@nb.njit(**_NBI)
def _moments(qw, mask, k, degree, S, bvec, Y):
    """Mask moments S_e = sum t^e and data moments b_e = sum (q - q_mean) t^e of a window.

    t = (j - k) / k; returns q_mean. Sums are taken about a reference value (the centre
    pixel's q, when finite) so that the q_mean subtraction loses no digits. Y (d,) is
    scratch.
    """
    d = degree + 1
    n = 2 * k + 1
    q_ref = qw[k] if mask[k] else 0.0
    inv_k = 1.0 / k
    if degree == 2:
        s0 = s1 = s2 = s3 = s4 = 0.0
        y0 = y1 = y2 = 0.0
        for j in range(n):
            m = mask[j]
            w = 1.0 if m else 0.0
            y = qw[j] - q_ref if m else 0.0
            tt = (j - k) * inv_k
            t2 = tt * tt
            s0 += w
            s1 += w * tt
            s2 += w * t2
            s3 += w * t2 * tt
            s4 += w * t2 * t2
            y0 += y
            y1 += y * tt
            y2 += y * t2
        S[0], S[1], S[2], S[3], S[4] = s0, s1, s2, s3, s4
        ym = y0 / max(s0, 1.0)
        bvec[0] = y0 - ym * s0
        bvec[1] = y1 - ym * s1
        bvec[2] = y2 - ym * s2
        return q_ref + ym
    S[:] = 0.0
    Y[:] = 0.0
    for j in range(n):
        if mask[j]:
            tt = (j - k) * inv_k
            y = qw[j] - q_ref
            p = 1.0
            for e in range(2 * d - 1):
                S[e] += p
                if e < d:
                    Y[e] += y * p
                p *= tt
    ym = Y[0] / max(S[0], 1.0)
    for e in range(d):
        bvec[e] = Y[e] - ym * S[e]
    return q_ref + ym


@nb.njit(**_NBI)
def _fit_scratch(degree):
    """Scratch arrays of `_poly_vertex_row` (one set per thread block)."""
    d = degree + 1
    return (np.empty(2 * d - 1), np.empty((d, d)), np.empty((d, d)), np.empty(d),
            np.empty(d), np.empty(d))


@nb.njit(**_NBI)
def _vertex_from_moments(S, bvec, qmean, k, degree, scratch):
    """Vertex (t px, q, ok) of the least-squares polynomial with moments S, bvec (`_moments`)."""
    _, G, A, _, c, _ = scratch
    d = degree + 1
    for a in range(d):
        for b in range(d):
            G[a, b] = S[a + b]
    _solve(G, bvec, d, A, c)
    t = -c[1] / (2.0 * c[2])
    if degree > 2:
        d2 = 0.0
        for _ in range(4):
            d1 = c[1] + 2 * c[2] * t + 3 * c[3] * t ** 2
            d2 = 2 * c[2] + 6 * c[3] * t
            if degree == 4:
                d1 = d1 + 4 * c[4] * t ** 3
                d2 = d2 + 12 * c[4] * t ** 2
            t = t - d1 / d2
    else:
        d2 = 2 * c[2]
    qv = qmean
    p = 1.0
    for e in range(d):
        qv += c[e] * p
        p *= t
    ok = math.isfinite(t) and d2 < 0
    if not ok:
        t = 0.0
    return t * k, qv, ok


@nb.njit(**_NBI)
def _poly_vertex_row(qw, mask, k, degree, scratch):
    """Vertex (t px, q, ok) of the least-squares polynomial of one window (as NumpyBackend)."""
    S, _, _, bvec, _, Y = scratch
    qmean = _moments(qw, mask, k, degree, S, bvec, Y)
    return _vertex_from_moments(S, bvec, qmean, k, degree, scratch)


@nb.njit(**_NBI)
def _moments2_into(S, bvec, s0, s1, s2, s3, s4, y0, y1, y2, q_ref):
    """Store degree-2 sums about q_ref as `_moments` does; returns q_mean."""
    S[0], S[1], S[2], S[3], S[4] = s0, s1, s2, s3, s4
    ym = y0 / max(s0, 1.0)
    bvec[0] = y0 - ym * s0
    bvec[1] = y1 - ym * s1
    bvec[2] = y2 - ym * s2
    return q_ref + ym


@nb.njit(**_NBI)
def _row_vertex(up, i, r, centre, n_fits, k, step, degree, min_window_valid, u_col_cx, fx,
                vc, parallel, cxp, fxp, R, t, qw, fin, mask, scratch):
    """Row r's vertex (t px, q, ok) around centre[i] (updated in place), n_fits fits at most.

    The window is re-centred on the vertex between fits.

    `mask` (2k+1,) receives the window samples that entered the last fit; qw, fin scratch.
    """
    W = up.shape[1]
    nw = 2 * k + 1
    c00 = R[0, 1] * vc + R[0, 2]
    c20 = R[2, 1] * vc + R[2, 2]
    R00, R20, t0, t2 = R[0, 0], R[2, 0], t[0], t[2]
    inv_t0 = 1.0 / t0
    tv, qv, ok = 0.0, np.nan, False
    for it in range(n_fits):
        c = centre[i]
        # window samples inside the image: 0 <= c + step (j - k) < W
        j0 = max(0, k - c // step)
        while j0 < nw and c + step * (j0 - k) < 0:
            j0 += 1
        j1 = nw
        while j1 > 0 and c + step * (j1 - 1 - k) >= W:
            j1 -= 1
        for j in range(0, j0):
            fin[j] = False
            qw[j] = np.nan
        for j in range(max(j1, 0), nw):
            fin[j] = False
            qw[j] = np.nan
        # q = 1 / Z as RigGeometry.inverse_depth_uv
        if parallel:
            for j in range(j0, j1):
                col = c + step * (j - k)
                x = ((np.float64(up[r, col]) - cxp) / fxp - (col - u_col_cx) / fx) * inv_t0
                qw[j] = x
                fin[j] = abs(x) < np.inf
        else:
            for j in range(j0, j1):
                col = c + step * (j - k)
                uc = (col - u_col_cx) / fx
                up_n = (np.float64(up[r, col]) - cxp) / fxp
                x = (up_n * (R20 * uc + c20) - (R00 * uc + c00)) / (t0 - up_n * t2)
                qw[j] = x
                fin[j] = abs(x) < np.inf
        if degree == 2:
            # the mask (no pixel beside a hole) and the sums of `_moments` in one pass
            S, _, _, bvec, _, _ = scratch
            mk = fin[k] and fin[k - 1] and fin[k + 1]
            q_ref = qw[k] if mk else 0.0
            inv_k = 1.0 / k
            s0 = s1 = s2 = s3 = s4 = 0.0
            y0 = y1 = y2 = 0.0
            for j in range(nw):
                m = fin[j]
                if 0 < j < nw - 1:
                    m = m and fin[j - 1] and fin[j + 1]
                mask[j] = m
                wt = 1.0 if m else 0.0
                y = qw[j] - q_ref if m else 0.0
                tt = (j - k) * inv_k
                t2_ = tt * tt
                s0 += wt
                s1 += wt * tt
                s2 += wt * t2_
                s3 += wt * t2_ * tt
                s4 += wt * t2_ * t2_
                y0 += y
                y1 += y * tt
                y2 += y * t2_
            if s0 / nw >= min_window_valid:
                qmean = _moments2_into(S, bvec, s0, s1, s2, s3, s4, y0, y1, y2, q_ref)
                tv, qv, ok = _vertex_from_moments(S, bvec, qmean, k, degree, scratch)
                tv *= step
            else:
                tv, qv, ok = 0.0, np.nan, False
        else:
            cnt = 0
            for j in range(nw):
                m = fin[j]
                if 0 < j < nw - 1:
                    m = m and fin[j - 1] and fin[j + 1]
                mask[j] = m
                cnt += m
            if cnt / nw >= min_window_valid:
                tv, qv, ok = _poly_vertex_row(qw, mask, k, degree, scratch)
                tv *= step
            else:
                tv, qv, ok = 0.0, np.nan, False
        shift = 0
        if ok:
            shift = int(min(max(round(tv), -k * step), k * step))
        if it == n_fits - 1 or shift == 0:
            break
        centre[i] = c + shift
    return tv, qv, ok


@_RowKernel
def _row_vertices_fit(up, rows, centre, n_fits, k, step, degree, min_window_valid, u_col_cx,
                      fx, v_row, parallel, cxp, fxp, R, t, n_blocks):
    n = rows.size
    nw = 2 * k + 1
    tv = np.zeros(n)
    qv = np.full(n, np.nan)
    okv = np.zeros(n, np.bool_)
    masks = np.zeros((n, nw), np.bool_)
    for blk in nb.prange(n_blocks):
        qw = np.zeros(nw)
        fin = np.zeros(nw, np.bool_)
        scratch = _fit_scratch(degree)
        for i in range(blk * n // n_blocks, (blk + 1) * n // n_blocks):
            r = rows[i]
            tv[i], qv[i], okv[i] = _row_vertex(
                up, i, r, centre, n_fits, k, step, degree, min_window_valid, u_col_cx, fx,
                v_row[r], parallel, cxp, fxp, R, t, qw, fin, masks[i], scratch)
    return tv, qv, okv, masks


def row_vertices_fit(up, rows, centre, n_fits, k, step, degree, min_window_valid, u_col_cx,
                     fx, v_row, parallel, cxp, fxp, R, t):
    """Per-row polynomial vertex of q around `centre` (updated in place), up to n_fits fits.

    As `extraction_backend.NumpyBackend.row_vertices_fit`: returns (t px, q, ok,
    mask (n, 2k+1)). Window samples are `step` px apart; `u_col_cx` is the camera's c_x (normalised
    u = (col - c_x) / f_x).
    """
    return _row_vertices_fit(up, rows, centre, n_fits, k, step, degree, min_window_valid,
                             u_col_cx, fx, v_row, parallel, cxp, fxp, R, t, _n_blocks(rows.size))


@_RowKernel
def _model_bias_rows(rows, centre, masks, k, step, degree, cx, fx, v_row, A, dvec, radius,
                     x_o, z_o, u, w, n_blocks):
    n = rows.size
    nw = 2 * k + 1
    dt = np.zeros(n)
    dq = np.zeros(n)
    good = np.zeros(n, np.bool_)
    Axd0 = A[1] * dvec[2] - A[2] * dvec[1]
    Axd1 = A[2] * dvec[0] - A[0] * dvec[2]
    Axd2 = A[0] * dvec[1] - A[1] * dvec[0]
    cc = Axd0 * Axd0 + Axd1 * Axd1 + Axd2 * Axd2 - radius * radius
    inv_cc = 1.0 / cc
    s = math.sqrt(1.0 + w * w)
    d0, d1, d2 = dvec[0], dvec[1], dvec[2]
    inv_k = 1.0 / k
    for blk in nb.prange(n_blocks):
        qm = np.zeros(nw)
        mk = np.zeros(nw, np.bool_)
        scratch = _fit_scratch(degree)
        for i in range(blk * n // n_blocks, (blk + 1) * n // n_blocks):
            vc = v_row[rows[i]]
            c = centre[i]
            rxd0 = vc * d2 - d1
            mrow = masks[i]
            if degree == 2:
                # the model's q, the mask and the sums of `_moments` in one pass
                S, _, _, bvec, _, _ = scratch
                uc = (c - cx) / fx
                rxd1 = d0 - uc * d2
                rxd2 = uc * d1 - vc * d0
                a = rxd0 * rxd0 + rxd1 * rxd1 + rxd2 * rxd2
                b = rxd0 * Axd0 + rxd1 * Axd1 + rxd2 * Axd2
                x = (b + math.sqrt(b * b - a * cc)) * inv_cc
                q_ref = x if (mrow[k] and abs(x) < np.inf) else 0.0
                s0 = s1 = s2 = s3 = s4 = 0.0
                y0 = y1 = y2 = 0.0
                for j in range(nw):
                    uc = (c + step * (j - k) - cx) / fx
                    rxd1 = d0 - uc * d2
                    rxd2 = uc * d1 - vc * d0
                    a = rxd0 * rxd0 + rxd1 * rxd1 + rxd2 * rxd2
                    b = rxd0 * Axd0 + rxd1 * Axd1 + rxd2 * Axd2
                    # 1 / Z with Z = c / (b + root); NaN where the ray misses (disc < 0)
                    x = (b + math.sqrt(b * b - a * cc)) * inv_cc
                    m = mrow[j] and abs(x) < np.inf
                    wt = 1.0 if m else 0.0
                    y = x - q_ref if m else 0.0
                    tt = (j - k) * inv_k
                    t2_ = tt * tt
                    s0 += wt
                    s1 += wt * tt
                    s2 += wt * t2_
                    s3 += wt * t2_ * tt
                    s4 += wt * t2_ * t2_
                    y0 += y
                    y1 += y * tt
                    y2 += y * t2_
                if not s0 / nw >= 0.5:
                    continue
                qmean = _moments2_into(S, bvec, s0, s1, s2, s3, s4, y0, y1, y2, q_ref)
                tf, qf, okf = _vertex_from_moments(S, bvec, qmean, k, degree, scratch)
            else:
                for j in range(nw):
                    uc = (c + step * (j - k) - cx) / fx
                    rxd1 = d0 - uc * d2
                    rxd2 = uc * d1 - vc * d0
                    a = rxd0 * rxd0 + rxd1 * rxd1 + rxd2 * rxd2
                    b = rxd0 * Axd0 + rxd1 * Axd1 + rxd2 * Axd2
                    qm[j] = (b + math.sqrt(b * b - a * cc)) * inv_cc
                cnt = 0
                for j in range(nw):
                    m = mrow[j] and math.isfinite(qm[j])
                    mk[j] = m
                    cnt += m
                if not cnt / nw >= 0.5:
                    continue
                tf, qf, okf = _poly_vertex_row(qm, mk, k, degree, scratch)
            tf *= step
            y = (vc * z_o - vc * radius / s - radius * w / s) / (1.0 - vc * w)
            Gx = x_o + u * y
            Gz = z_o + w * y - radius / s
            dt[i] = tf - (Gx / Gz * fx + cx - c)
            dq[i] = qf - 1.0 / Gz
            good[i] = okf
    return dt, dq, good


def model_bias_rows(rows, centre, masks, k, step, degree, cx, fx, v_row, A, dvec, radius,
                    x_o, z_o, u, w):
    """Fitted-minus-true vertex (dt px, dq 1/m, good) of the model cylinder per row.

    As `extraction_backend.NumpyBackend.model_bias`: the model's q = 1 / Z on each row's window
    and mask, fitted the same way. `A`, `dvec`: the axis point (x_o, 0, z_o) and unit
    direction.
    """
    return _model_bias_rows(rows, centre, masks, k, step, degree, cx, fx, v_row, A, dvec,
                            radius, x_o, z_o, u, w, _n_blocks(rows.size))


@_RowKernel
def _seam_band(up, rows, ucol0, B, step, u_col, v_row, A, dvec, radius, tol, cxp, fxp, R, t,
               pfx, pfy, pcx, pcy, pw, ph):
    n = rows.size
    nw = 2 * B + 1
    a_out = np.zeros((n, nw))
    code = np.zeros((n, nw), np.int8)
    row_sum = np.zeros(n)
    row_cnt = np.zeros(n, np.int64)
    row_lo = np.full(n, np.inf)
    row_hi = np.full(n, -np.inf)
    Axd0 = A[1] * dvec[2] - A[2] * dvec[1]
    Axd1 = A[2] * dvec[0] - A[0] * dvec[2]
    Axd2 = A[0] * dvec[1] - A[1] * dvec[0]
    cc = Axd0 * Axd0 + Axd1 * Axd1 + Axd2 * Axd2 - radius * radius
    # projector centre in the camera frame, C_p = -R^T t
    Cp0 = -(R[0, 0] * t[0] + R[1, 0] * t[1] + R[2, 0] * t[2])
    Cp1 = -(R[0, 1] * t[0] + R[1, 1] * t[1] + R[2, 1] * t[2])
    Cp2 = -(R[0, 2] * t[0] + R[1, 2] * t[1] + R[2, 2] * t[2])
    # q = (u_p c2 - c0) / (t_0 - u_p t_2) as RigGeometry.inverse_depth_uv; for the parallel
    # rig (R = I, t_1 = t_2 = 0) it is the same number as its (u_p - u_c) / t_0
    # every constant in a local: array reads inside the loop may alias its stores, which
    # keeps the serial build from vectorising
    A0, A1, A2 = A[0], A[1], A[2]
    d0, d1, d2 = dvec[0], dvec[1], dvec[2]
    R00, R01, R02, R10, R11, R12 = R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2]
    R20, R21, R22 = R[2, 0], R[2, 1], R[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    for i in nb.prange(n):
        r = rows[i]
        vc = v_row[r]
        rxd0 = vc * d2 - d1
        c00 = R01 * vc + R02
        c20 = R21 * vc + R22
        col0 = ucol0[i] - step * B
        up_row = up[r, col0::step]
        uc_row = u_col[col0::step]
        a_row = a_out[i]
        code_row = code[i]
        # branch-free per pixel, so that the loop vectorises: every test is a flag
        for j in range(nw):
            uc = uc_row[j]
            rxd1 = d0 - uc * d2
            rxd2 = uc * d1 - vc * d0
            a = rxd0 * rxd0 + rxd1 * rxd1 + rxd2 * rxd2
            b = rxd0 * Axd0 + rxd1 * Axd1 + rxd2 * Axd2
            disc = b * b - a * cc
            Zm = cc / (b + math.sqrt(max(disc, 0.0)))
            P0, P1, P2 = uc * Zm, vc * Zm, Zm
            e0, e1, e2 = P0 - A0, P1 - A1, P2 - A2
            ax = e0 * d0 + e1 * d1 + e2 * d2
            n0, n1, n2 = e0 - ax * d0, e1 - ax * d1, e2 - ax * d2
            X = R00 * P0 + R01 * P1 + R02 * P2 + t0
            Y = R10 * P0 + R11 * P1 + R12 * P2 + t1
            Z = R20 * P0 + R21 * P1 + R22 * P2 + t2
            Up = pfx * X / Z + pcx
            Vp = pfy * Y / Z + pcy
            seen = ((disc >= 0.0) & (abs(Zm) < np.inf)
                    & ((Cp0 - P0) * n0 + (Cp1 - P1) * n1 + (Cp2 - P2) * n2 > 0) & (Z > 0)
                    & (Up >= 1.0) & (Up <= pw - 2.0) & (Vp >= 1.0) & (Vp <= ph - 2.0))
            up_n = (np.float64(up_row[j]) - cxp) / fxp
            q = (up_n * (R20 * uc + c20) - (R00 * uc + c00)) / (t0 - up_n * t2)
            on = abs(1.0 / q - Zm) <= tol
            a_row[j] = ax
            code_row[j] = seen * (2 - on)
        acc, cnt, lo, hi = 0.0, 0, np.inf, -np.inf
        for j in range(nw):
            if code[i, j]:
                x = a_out[i, j]
                acc += x
                cnt += 1
                lo = min(lo, x)
                hi = max(hi, x)
        row_sum[i], row_cnt[i], row_lo[i], row_hi[i] = acc, cnt, lo, hi
    return a_out, code, row_sum, row_cnt, row_lo, row_hi


def seam_band(up, rows, ucol0, B, step, u_col, v_row, A, dvec, radius, tol, cxp, fxp, R, t,
              pfx, pfy, pcx, pcy, pw, ph):
    """Axial coordinate and on/off code of every pixel of the seam band (as NumpyBackend).

    `ucol0[i]` is the band's centre column in row rows[i], samples `step` px apart.
    Returns (a (n, 2B+1), code (n, 2B+1) int8: 0 the model point is not seen or not lit,
    1 on the surface, 2 off; and per band row the sum, count, min and max of a over its
    seen pixels).
    """
    return _seam_band(up, rows, ucol0, B, step, u_col, v_row, A, dvec, radius, tol, cxp, fxp,
                      R, t, pfx, pfy, pcx, pcy, pw, ph)


@nb.njit(**_NB)
def seam_bins(a, code, lo, bin_w, nb_):
    """Per-bin pixel count, off count, sum of a and sum of a over off pixels.

    `a`, `code`: as returned by `seam_band` (pixels with code 0 are not counted).
    """
    tot = np.zeros(nb_)
    offc = np.zeros(nb_)
    tota = np.zeros(nb_)
    offa = np.zeros(nb_)
    n, nw = a.shape
    for i in range(n):
        for j in range(nw):
            cd = code[i, j]
            if cd == 0:
                continue
            x = a[i, j]
            b = int((x - lo) / bin_w)
            tot[b] += 1.0
            tota[b] += x
            if cd == 2:
                offc[b] += 1.0
                offa[b] += x
    return tot, offc, tota, offa


@nb.njit(**_NBI)
def _surface_bin(tot, off, k, j):
    """Bin k of line j is seen and not high (as in `seam_lines`)."""
    return tot[k, j] > 0 and not off[k, j] > 0.5 * tot[k, j]


@nb.njit(**_NBI)
def _line_bin(a, code, i, j, lo, bin_w, nb_):
    """Axial bin of sample (i, j) of a seam band, -1 for a sample not counted."""
    x = a[i, j]
    if code[i, j] == 0 or not np.isfinite(x):
        return -1
    return min(max(int((x - lo) / bin_w), 0), nb_ - 1)


@nb.njit(**_NB)
def seam_lines(a, code, lo, bin_w, nb_):
    """Per line (band column) counts along the axis and the line's runs of high bins.

    As `extraction_backend.NumpyBackend.seam_lines`: (tot, off) (nb_, n_col) int32 and the
    runs (k0, k1, j, below, above), in one pass over the samples and one over the bins,
    both in memory order (all lines' bin k at once: a walk line by line would stride
    through the grid). No image-sized temporaries besides the two count grids.
    """
    n, n_col = a.shape
    tot = np.zeros((nb_, n_col), np.int32)
    off = np.zeros((nb_, n_col), np.int32)
    for i in range(n):
        for j in range(n_col):
            b = _line_bin(a, code, i, j, lo, bin_w, nb_)
            if b >= 0:
                tot[b, j] += 1
                off[b, j] += code[i, j] == 2
    cap = n_col * (nb_ // 2 + 1)
    k0 = np.empty(cap, np.int64)
    k1 = np.empty(cap, np.int64)
    jj = np.empty(cap, np.int64)
    start = np.full(n_col, -1, np.int64)
    m = 0
    for k in range(nb_ + 1):
        for j in range(n_col):
            if k == nb_:
                h = False
            else:
                h = tot[k, j] > 0 and off[k, j] > 0.5 * tot[k, j]
                if not h and tot[k, j] == 0 and 0 < k < nb_ - 1:    # a single unseen bin
                    h = (off[k - 1, j] > 0.5 * tot[k - 1, j] and tot[k - 1, j] > 0
                         and off[k + 1, j] > 0.5 * tot[k + 1, j] and tot[k + 1, j] > 0)
            if h and start[j] < 0:
                start[j] = k
            elif not h and start[j] >= 0:
                k0[m], k1[m], jj[m] = start[j], k, j
                m += 1
                start[j] = -1
    below = np.zeros(m, np.int64)
    above = np.zeros(m, np.int64)
    for r in range(m):
        s0, s1, j = k0[r], k1[r], jj[r]
        for k in range(max(s0 - 3, 0), s0):
            below[r] += _surface_bin(tot, off, k, j)
        for k in range(s1, min(s1 + 3, nb_)):
            above[r] += _surface_bin(tot, off, k, j)
    return tot, off, k0[:m].copy(), k1[:m].copy(), jj[:m].copy(), below, above


@nb.njit(**_NB)
def seam_line_sums(a, code, lo, bin_w, tot, off, k_lo, k_hi, jv, lines):
    """As `extraction_backend.NumpyBackend.seam_line_sums`."""
    nb_, n_col = tot.shape
    mask = np.zeros((nb_, n_col), np.bool_)
    o_s = t_s = 0.0
    cells = 0
    for r in range(k_lo.size):
        j = jv[r]
        for k in range(k_lo[r], k_hi[r]):
            if not mask[k, j]:
                mask[k, j] = True
                cells += 1
                o_s += off[k, j]
                t_s += tot[k, j]
    oa_s = ta_s = 0.0
    n = a.shape[0]
    for i in range(n):
        for j in range(n_col):
            b = _line_bin(a, code, i, j, lo, bin_w, nb_)
            if b >= 0 and mask[b, j]:
                ta_s += a[i, j]
                if code[i, j] == 2:
                    oa_s += a[i, j]
    use = np.zeros(n_col, np.bool_)
    for j in lines:
        use[j] = True
    t_lines = np.zeros(nb_)
    o_lines = np.zeros(nb_)
    for k in range(nb_):
        t = 0
        o = 0
        for j in range(n_col):
            if use[j]:
                t += tot[k, j]
                o += off[k, j]
        t_lines[k] = t
        o_lines[k] = o
    return o_s, t_s, oa_s, ta_s, cells, t_lines, o_lines


@nb.njit(**_NB)
def _ls_line(Y, X, Z, inl):
    """Least squares x = u y + x_d, z = w y + z_d over the inlier rows (centred sums)."""
    n = 0
    ys = xs = zs = 0.0
    for i in range(Y.size):
        if inl[i]:
            n += 1
            ys += Y[i]
            xs += X[i]
            zs += Z[i]
    ym, xm, zm = ys / n, xs / n, zs / n
    syy = syx = syz = 0.0
    for i in range(Y.size):
        if inl[i]:
            dy = Y[i] - ym
            syy += dy * dy
            syx += dy * (X[i] - xm)
            syz += dy * (Z[i] - zm)
    u = syx / syy
    w = syz / syy
    return u, xm - u * ym, w, zm - w * ym


@nb.njit(**_NB)
def fit_line(D, robust, k_sigma, max_iter, inliers):
    """As `extraction_backend.NumpyBackend.fit_line`: returns (u, x_d, w, z_d, inliers, rms).

    `inliers` (n,) bool: the rows the first fit uses.
    """
    n = D.shape[0]
    Y = D[:, 1].copy()
    X = D[:, 0].copy()
    Z = D[:, 2].copy()
    inl = inliers.copy()
    rx = np.zeros(n)
    rz = np.zeros(n)
    u = x_d = w = z_d = np.nan
    for _ in range(max_iter if robust else 1):
        u, x_d, w, z_d = _ls_line(Y, X, Z, inl)
        for i in range(n):
            rx[i] = X[i] - (u * Y[i] + x_d)
            rz[i] = Z[i] - (w * Y[i] + z_d)
        if not robust:
            break
        ix = rx[inl]
        iz = rz[inl]
        mx = np.median(ix)
        mz = np.median(iz)
        sx = max(1.4826 * np.median(np.abs(ix - mx)), 1e-9)
        sz = max(1.4826 * np.median(np.abs(iz - mz)), 1e-9)
        new = (np.abs(rx - mx) <= k_sigma * sx) & (np.abs(rz - mz) <= k_sigma * sz)
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    m = 0
    acc = 0.0
    for i in range(n):
        if inl[i]:
            m += 1
            acc += rx[i] * rx[i] + rz[i] * rz[i]
    rms = math.sqrt(acc / m) if m > 0 else np.nan
    return u, x_d, w, z_d, inl, rms


@nb.njit(**_NB)
def cylinder_residuals(P, x_o, z_o, u, w, radius):
    """Radial residuals dist(P_i, axis) - radius (m) of points P (n, 3), as NumpyBackend."""
    n = P.shape[0]
    r = np.empty(n)
    nrm = math.sqrt(u * u + 1.0 + w * w)
    for i in range(n):
        e0, e1, e2 = P[i, 0] - x_o, P[i, 1], P[i, 2] - z_o
        c0 = e1 * w - e2
        c1 = e2 * u - e0 * w
        c2 = e0 - e1 * u
        r[i] = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) / nrm - radius
    return r


@nb.njit(**_NB)
def cylinder_normal_equations(P, x_o, z_o, u, w, radius, k, with_radius):
    """Huber-weighted Gauss-Newton normal equations (H, g) of the cylinder fit.

    As `extraction_backend.NumpyBackend.cylinder_normal_equations` (Huber threshold
    k, m): H = J^T W J, g = J^T W r, over the features (x_o, z_o, u, w) and,
    with `with_radius`, the radius.
    """
    m = 5 if with_radius else 4
    H = np.zeros((m, m))
    g = np.zeros(m)
    J = np.zeros(m)
    n2 = u * u + 1.0 + w * w
    nrm = math.sqrt(n2)
    for i in range(P.shape[0]):
        e0, e1, e2 = P[i, 0] - x_o, P[i, 1], P[i, 2] - z_o
        c0 = e1 * w - e2
        c1 = e2 * u - e0 * w
        c2 = e0 - e1 * u
        cn = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        dist = cn / nrm
        r = dist - radius
        inv = 1.0 / max(cn * nrm, 1e-300)
        J[0] = (c1 * w - c2) * inv
        J[1] = (c0 - c1 * u) * inv
        J[2] = (c1 * e2 - c2 * e1) * inv - dist * u / n2
        J[3] = (c0 * e1 - c1 * e0) * inv - dist * w / n2
        if with_radius:
            J[4] = -1.0
        a = abs(r)
        wt = 1.0 if a <= k else k / max(a, 1e-300)
        for p in range(m):
            wj = wt * J[p]
            g[p] += wj * r
            for q in range(p, m):
                H[p, q] += wj * J[q]
    for p in range(m):
        for q in range(p):
            H[p, q] = H[q, p]
    return H, g


def _warm_up_inputs(dtype):
    """Small inputs of the types extraction passes: a parabolic q bump on a 48 x 96 map."""
    H, W, k = 48, 96, 8
    cols = np.arange(W, dtype=np.float64)
    up = np.empty((H, W), dtype)
    up[:, :] = 40.0 + 0.2 * cols - 1e-3 * (cols - W / 2) ** 2
    up[:, :10] = np.nan
    rows = np.arange(4, H - 4, dtype=np.int64)
    centre = np.full(rows.size, W // 2, np.int64)
    v_row = (np.arange(H) - H / 2) / 500.0
    u_col = (np.arange(W) - W / 2) / 500.0
    R = np.eye(3)
    t = np.array([0.1, 0.0, 0.0])
    return up, rows, centre, k, v_row, u_col, R, t


def warm_up(parallel=False):
    """Compile (or load from numba's cache) every kernel for the types extraction passes.

    Those are float32 and float64 maps, int64 index arrays, float64 scalars. The serial
    builds (what `extract` runs by default, threads=1), and with `parallel`
    the parallel builds too. Self-contained: it builds its own small inputs.
    """
    A = np.array([0.0, 0.0, 0.45])
    dvec = np.array([0.0, 1.0, 0.0])
    P = np.array([[0.05, 0.01 * i, 0.45] for i in range(8)])
    inl = np.ones(P.shape[0], np.bool_)
    with threads(1):
        fit_line(P, True, 3.5, 10, inl)
        cylinder_residuals(P, 0.0, 0.45, 0.0, 0.0, 0.051)
        cylinder_normal_equations(P, 0.0, 0.45, 0.0, 0.0, 0.051, 1e-4, False)
        cylinder_normal_equations(P, 0.0, 0.45, 0.0, 0.0, 0.051, 1e-4, True)
    for n in (1, 0) if parallel else (1,):
        with threads(n):
            for dtype in (np.float32, np.float64):
                up, rows, centre, k, v_row, u_col, R, t = _warm_up_inputs(dtype)
                pipe_runs_rows(up, 1, 1, 4, 3)
                tv, qv, ok, masks = row_vertices_fit(up, rows, centre.copy(), 2, k, 1, 2, 0.7,
                                                     48.0, 500.0, v_row, True, 400.0, 1000.0,
                                                     R, t)
                model_bias_rows(rows, centre, masks, k, 1, 2, 48.0, 500.0, v_row, A, dvec,
                                0.051, 0.0, 0.45, 0.0, 0.0)
                a, code, *_ = seam_band(up, rows, centre, k, 1, u_col, v_row, A, dvec, 0.051,
                                        0.002, 400.0, 1000.0, R, t, 1000.0, 1000.0, 400.0,
                                        300.0, 800.0, 600.0)
            seam_bins(a, code, -1.0, 0.01, 400)
            tot, off, k0, k1, jv, _, _ = seam_lines(a, code, -1.0, 0.01, 400)
            seam_line_sums(a, code, -1.0, 0.01, tot, off, k0, k1, jv, np.unique(jv))
