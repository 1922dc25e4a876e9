"""Numba kernels of the feature extraction: one fused pass per row, no image-size temporaries.

Same definitions as the numpy reference paths in `generatrix` and `seam` (which the tests
compare against, `backend='numpy'`): the pipe's lit run per row, the per-row polynomial
vertex of the inverse depth (with re-centring), the model-cylinder vertex bias on each
row's own window and mask, and the seam band's per-pixel axial coordinates and off flags,
binned along the axis.

Serial kernels (no parallel=True): they are called from worker threads of nodes that may
share a process with the decoder's parallel kernels, and numba's default threading layer
is not safe for concurrent parallel launches. They release the GIL (nogil) so an executor
thread keeps running while one works. Compiled with cache=True; `warm_up()` compiles (or
loads from the cache) every kernel, so the first phase map is not slowed by compilation.
"""

import math

import numba as nb
import numpy as np

_NB = {'nogil': True, 'cache': True, 'fastmath': {'nsz', 'arcp', 'contract', 'reassoc'}}


@nb.njit(**_NB)
def pipe_runs_rows(up, row_step, cs, g, min_run):
    """Longest bridged lit run per sampled row, on the column grid j * cs.

    Returns (start, end, keep, n_valid): the run's first and last coarse column (int64,
    inclusive), whether the row keeps it (long enough, at least half lit), and the number
    of valid samples in the subsampled map (for its valid fraction).
    """
    H, W = up.shape
    n = (H + row_step - 1) // row_step
    Wc = (W + cs - 1) // cs
    start = np.zeros(n, np.int64)
    end = np.zeros(n, np.int64)
    keep = np.zeros(n, np.bool_)
    M = np.zeros(Wc, np.bool_)
    nxt = np.zeros(Wc, np.int64)
    n_valid = 0
    far = Wc + g + 10
    for i in range(n):
        r = i * row_step
        for j in range(Wc):
            x = up[r, j * cs]
            M[j] = math.isfinite(x)
            n_valid += M[j]
        nx = far + Wc
        for j in range(Wc - 1, -1, -1):
            nxt[j] = nx
            if M[j]:
                nx = j
        last = -far
        best_s, best_len, best_fill = -1, 0, 0
        in_run = False
        s = 0
        fill = 0
        for j in range(Wc):
            m = M[j]
            if not m and g > 0:
                m = (j - last <= g) and (nxt[j] - j <= g)
            if m:
                if not in_run:
                    in_run, s, fill = True, j, 0
                fill += M[j]
            elif in_run:
                in_run = False
                if j - s > best_len:
                    best_s, best_len, best_fill = s, j - s, fill
            if M[j]:
                last = j
        if in_run and Wc - s > best_len:
            best_s, best_len, best_fill = s, Wc - s, fill
        if best_s >= 0:
            start[i] = best_s
            end[i] = best_s + best_len - 1
            keep[i] = best_len >= min_run and best_fill >= 0.5 * best_len
    return start, end, keep, n_valid


@nb.njit(**_NB)
def _solve(G, b, d):
    """Solve G x = b (d x d, Gaussian elimination with partial pivoting); NaN if singular."""
    A = G.copy()
    x = b.copy()
    for c in range(d):
        p = c
        for r in range(c + 1, d):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if A[p, c] == 0.0:
            x[:] = np.nan
            return x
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
    return x


@nb.njit(**_NB)
def _moments(qw, mask, k, degree, S, bvec):
    """Mask moments S_e = sum t^e and data moments b_e = sum (q - q_mean) t^e of a window.

    t = (j - k) / k; returns q_mean. Sums are taken about a reference value (the centre
    pixel's q, when finite) so that the q_mean subtraction loses no digits.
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
    Y = np.zeros(d)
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


@nb.njit(**_NB)
def _poly_vertex_row(qw, mask, k, degree, G, bvec):
    """Vertex (t px, q, ok) of the least-squares polynomial of one window (as _poly_vertex)."""
    d = degree + 1
    S = np.empty(2 * d - 1)
    qmean = _moments(qw, mask, k, degree, S, bvec)
    for a in range(d):
        for b in range(d):
            G[a, b] = S[a + b]
    c = _solve(G, bvec, d)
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


@nb.njit(**_NB)
def _inverse_depth(up, uc, vc, parallel, cxp, fxp, R, t):
    """As RigGeometry.inverse_depth_uv for one pixel."""
    up_n = (up - cxp) / fxp
    if parallel:
        return (up_n - uc) / t[0]
    c0 = R[0, 0] * uc + R[0, 1] * vc + R[0, 2]
    c2 = R[2, 0] * uc + R[2, 1] * vc + R[2, 2]
    return (up_n * c2 - c0) / (t[0] - up_n * t[2])


@nb.njit(**_NB)
def row_vertices_fit(up, rows, centre, k, step, degree, min_window_valid, u_col_cx, fx,
                     v_row, parallel, cxp, fxp, R, t):
    """Per-row polynomial vertex of q around `centre` (updated in place), re-centred twice.

    As the numpy path of `generatrix.row_vertices`: returns (t px, q, ok, mask (n, 2k+1)).
    Window samples are `step` px apart; `u_col_cx` is the camera's c_x (normalised
    u = (col - c_x) / f_x).
    """
    H, W = up.shape
    n = rows.size
    nw = 2 * k + 1
    tv = np.zeros(n)
    qv = np.full(n, np.nan)
    okv = np.zeros(n, np.bool_)
    masks = np.zeros((n, nw), np.bool_)
    qw = np.zeros(nw)
    fin = np.zeros(nw, np.bool_)
    G = np.zeros((degree + 1, degree + 1))
    bvec = np.zeros(degree + 1)
    for i in range(n):
        r = rows[i]
        vc = v_row[r]
        for it in range(3):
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
            if parallel:
                inv_t0 = 1.0 / t[0]
                for j in range(j0, j1):
                    col = c + step * (j - k)
                    q = ((np.float64(up[r, col]) - cxp) / fxp - (col - u_col_cx) / fx) * inv_t0
                    qw[j] = q
                    fin[j] = math.isfinite(q)
            else:
                for j in range(j0, j1):
                    col = c + step * (j - k)
                    q = _inverse_depth(np.float64(up[r, col]), (col - u_col_cx) / fx, vc,
                                       False, cxp, fxp, R, t)
                    qw[j] = q
                    fin[j] = math.isfinite(q)
            cnt = 0
            for j in range(nw):
                m = fin[j]
                if 0 < j < nw - 1:
                    m = m and fin[j - 1] and fin[j + 1]
                masks[i, j] = m
                cnt += m
            if cnt / nw >= min_window_valid:
                tv[i], qv[i], okv[i] = _poly_vertex_row(qw, masks[i], k, degree, G, bvec)
                tv[i] *= step
            else:
                tv[i], qv[i], okv[i] = 0.0, np.nan, False
            shift = 0
            if okv[i]:
                shift = int(min(max(round(tv[i]), -k * step), k * step))
            if it == 2 or shift == 0:
                break
            centre[i] = c + shift
    return tv, qv, okv, masks


@nb.njit(**_NB)
def model_bias_rows(rows, centre, masks, k, step, degree, cx, fx, v_row, A, dvec, radius,
                    x_o, z_o, u, w):
    """Fitted-minus-true vertex (dt px, dq 1/m, good) of the model cylinder per row.

    As the numpy `generatrix.model_vertex_bias`: the model's q = 1 / Z on each row's window
    and mask, fitted the same way. `A`, `dvec`: the axis point (x_o, 0, z_o) and unit
    direction.
    """
    n = rows.size
    nw = 2 * k + 1
    dt = np.zeros(n)
    dq = np.zeros(n)
    good = np.zeros(n, np.bool_)
    qm = np.zeros(nw)
    mk = np.zeros(nw, np.bool_)
    G = np.zeros((degree + 1, degree + 1))
    bvec = np.zeros(degree + 1)
    Axd0 = A[1] * dvec[2] - A[2] * dvec[1]
    Axd1 = A[2] * dvec[0] - A[0] * dvec[2]
    Axd2 = A[0] * dvec[1] - A[1] * dvec[0]
    cc = Axd0 * Axd0 + Axd1 * Axd1 + Axd2 * Axd2 - radius * radius
    s = math.sqrt(1.0 + w * w)
    for i in range(n):
        vc = v_row[rows[i]]
        c = centre[i]
        rxd0 = vc * dvec[2] - dvec[1]
        inv_cc = 1.0 / cc
        for j in range(nw):
            uc = (c + step * (j - k) - cx) / fx
            rxd1 = dvec[0] - uc * dvec[2]
            rxd2 = uc * dvec[1] - vc * dvec[0]
            a = rxd0 * rxd0 + rxd1 * rxd1 + rxd2 * rxd2
            b = rxd0 * Axd0 + rxd1 * Axd1 + rxd2 * Axd2
            # 1 / Z with Z = c / (b + root); NaN where the ray misses (disc < 0)
            qm[j] = (b + math.sqrt(b * b - a * cc)) * inv_cc
        cnt = 0
        for j in range(nw):
            m = masks[i, j] and math.isfinite(qm[j])
            mk[j] = m
            cnt += m
        if not cnt / nw >= 0.5:
            continue
        tf, qf, okf = _poly_vertex_row(qm, mk, k, degree, G, bvec)
        tf *= step
        y = (vc * z_o - vc * radius / s - radius * w / s) / (1.0 - vc * w)
        Gx = x_o + u * y
        Gz = z_o + w * y - radius / s
        dt[i] = tf - (Gx / Gz * fx + cx - c)
        dq[i] = qf - 1.0 / Gz
        good[i] = okf
    return dt, dq, good


@nb.njit(**_NB)
def seam_band(up, rows, ucol0, B, step, u_col, v_row, A, dvec, radius, tol, parallel, cxp,
              fxp, R, t, pfx, pfy, pcx, pcy, pw, ph):
    """Axial coordinate and off flag of every seen pixel of the seam band (as seam.find_seam).

    `ucol0[i]` is the band's centre column in row rows[i], samples `step` px apart.
    Returns (a, off, row_of) for the pixels whose model point is seen and lit (row-major
    order), row_of the band row index.
    """
    n = rows.size
    nw = 2 * B + 1
    a_out = np.empty(n * nw)
    off_out = np.empty(n * nw, np.bool_)
    row_out = np.empty(n * nw, np.int64)
    Axd0 = A[1] * dvec[2] - A[2] * dvec[1]
    Axd1 = A[2] * dvec[0] - A[0] * dvec[2]
    Axd2 = A[0] * dvec[1] - A[1] * dvec[0]
    cc = Axd0 * Axd0 + Axd1 * Axd1 + Axd2 * Axd2 - radius * radius
    # projector centre in the camera frame, C_p = -R^T t
    Cp0 = -(R[0, 0] * t[0] + R[1, 0] * t[1] + R[2, 0] * t[2])
    Cp1 = -(R[0, 1] * t[0] + R[1, 1] * t[1] + R[2, 1] * t[2])
    Cp2 = -(R[0, 2] * t[0] + R[1, 2] * t[1] + R[2, 2] * t[2])
    m = 0
    for i in range(n):
        r = rows[i]
        vc = v_row[r]
        rxd0 = vc * dvec[2] - dvec[1]
        for j in range(nw):
            col = ucol0[i] + step * (j - B)
            uc = u_col[col]
            rxd1 = dvec[0] - uc * dvec[2]
            rxd2 = uc * dvec[1] - vc * dvec[0]
            a = rxd0 * rxd0 + rxd1 * rxd1 + rxd2 * rxd2
            b = rxd0 * Axd0 + rxd1 * Axd1 + rxd2 * Axd2
            disc = b * b - a * cc
            if not disc >= 0.0:
                continue
            Zm = cc / (b + math.sqrt(disc))
            if not math.isfinite(Zm):
                continue
            P0, P1, P2 = uc * Zm, vc * Zm, Zm
            e0, e1, e2 = P0 - A[0], P1 - A[1], P2 - A[2]
            ax = e0 * dvec[0] + e1 * dvec[1] + e2 * dvec[2]
            n0, n1, n2 = e0 - ax * dvec[0], e1 - ax * dvec[1], e2 - ax * dvec[2]
            if not ((Cp0 - P0) * n0 + (Cp1 - P1) * n1 + (Cp2 - P2) * n2 > 0):
                continue
            X = R[0, 0] * P0 + R[0, 1] * P1 + R[0, 2] * P2 + t[0]
            Y = R[1, 0] * P0 + R[1, 1] * P1 + R[1, 2] * P2 + t[1]
            Z = R[2, 0] * P0 + R[2, 1] * P1 + R[2, 2] * P2 + t[2]
            if not Z > 0:
                continue
            Up = pfx * X / Z + pcx
            Vp = pfy * Y / Z + pcy
            if not (Up >= 1.0 and Up <= pw - 2.0 and Vp >= 1.0 and Vp <= ph - 2.0):
                continue
            q = _inverse_depth(np.float64(up[r, col]), uc, vc, parallel, cxp, fxp, R, t)
            on = math.isfinite(q) and abs(1.0 / q - Zm) <= tol
            a_out[m] = ax
            off_out[m] = not on
            row_out[m] = i
            m += 1
    return a_out[:m], off_out[:m], row_out[:m]


@nb.njit(**_NB)
def seam_bins(a, off, lo, bin_w, nb_):
    """Per-bin pixel count, off count, sum of a and sum of a over off pixels."""
    tot = np.zeros(nb_)
    offc = np.zeros(nb_)
    tota = np.zeros(nb_)
    offa = np.zeros(nb_)
    for i in range(a.size):
        j = int((a[i] - lo) / bin_w)
        tot[j] += 1.0
        tota[j] += a[i]
        if off[i]:
            offc[j] += 1.0
            offa[j] += a[i]
    return tot, offc, tota, offa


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
def fit_line(D, robust, k_sigma, max_iter):
    """As `generatrix.fit_line` (numpy): returns (u, x_d, w, z_d, inliers, rms)."""
    n = D.shape[0]
    Y = D[:, 1].copy()
    X = D[:, 0].copy()
    Z = D[:, 2].copy()
    inl = np.ones(n, np.bool_)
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


def warm_up():
    """Compile (or load from the cache) every kernel with the argument types extraction uses."""
    from slvs_phase.calibration import default_rig
    from slvs_phase.cylinder import render_phase_map
    from slvs_phase.extraction import extract, ExtractionParams
    rig = default_rig(4)
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]   # pipe along camera y
    T[:3, 3] = [0.0, 0.0, 0.45]
    up = render_phase_map(rig, T)
    for dtype in (np.float32, np.float64):
        for method in ('generatrix', 'cylinder_fit'):
            extract(up.astype(dtype), rig, ExtractionParams(method=method, backend='numba'))
