"""The per-pixel stages of the feature extraction behind one interface: numpy or numba.

`backend(name)` returns the object that `generatrix`, `seam` and `cylinder_fit` call for
their per-pixel work; it is chosen once per extraction (`extraction.extract`) and passed
down, so no stage branches on the implementation. Two implementations with the same
definitions:

- `NumpyBackend`: the reference, whole-array numpy (the tests compare against it);
- `NumbaBackend`: `slvs_phase.extraction_kernels`, one fused pass per row, serial or
  parallel builds, GIL-free (several times faster; same results to rounding).

Both return the same arrays from the same arguments. The stages:

- `pipe_runs`: the longest bridged lit run of every sampled row, on a coarse column grid;
- `row_vertices_fit`: the polynomial vertex of the inverse depth q = 1 / Z in each row's
  window, re-centred on the vertex between fits;
- `model_bias`: the same fit on the model cylinder's q over each row's own window and mask,
  minus the model's true vertex (the debiasing of docs/feature_extraction.md section 4);
- `fit_line`: the robust generatrix line fit;
- `seam_band`, `seam_bins`: the seam band's axial coordinates and on/off codes, and their
  histogram along the axis;
- `seam_lines`, `seam_line_sums`: the same histogram per line (band column) with each
  line's runs of off bins, and its sums over chosen cells and lines (the per-line
  consensus of `seam`);
- `cylinder_residuals`, `cylinder_normal_equations`: the cylinder fit's radial residuals
  and Huber-weighted Gauss-Newton normal equations.

Arrays: phase maps (H, W) float32 or float64 projector columns (px), NaN invalid; rows and
columns int64 pixel indices; points camera-frame metres, float64. `geom` is a
`triangulation.RigGeometry`, `axis` a `cylinder.Axis`.

This module imports the kernels; the kernels import nothing of the extraction.
"""

import contextlib
import functools
import math

import numpy as np

from slvs_phase.cylinder import ray_cylinder_depth

BACKENDS = ('auto', 'numba', 'numpy')


def _poly_vertex(qw, mask, k, degree):
    """Vertex (t px, q, ok) of a least-squares polynomial in each row of qw (n, 2k+1).

    t is in window samples from the centre; ok False where the fit has no maximum.
    """
    n = qw.shape[0]
    tt = np.arange(-k, k + 1) / k
    V = tt[:, None] ** np.arange(degree + 1)[None, :]
    d = degree + 1
    m = mask.astype(np.float64)
    cnt = m.sum(axis=1)
    qmean = np.where(mask, qw, 0.0).sum(axis=1) / np.maximum(cnt, 1)
    y = np.where(mask, qw - qmean[:, None], 0.0)
    G = (m @ (V[:, :, None] * V[:, None, :]).reshape(-1, d * d)).reshape(n, d, d)
    b = y @ V
    c = np.linalg.solve(G, b[..., None])[..., 0]
    t = -c[:, 1] / (2.0 * c[:, 2])
    if degree > 2:
        for _ in range(4):
            d1 = c[:, 1] + 2 * c[:, 2] * t + 3 * c[:, 3] * t ** 2
            d2 = 2 * c[:, 2] + 6 * c[:, 3] * t
            if degree == 4:
                d1 = d1 + 4 * c[:, 4] * t ** 3
                d2 = d2 + 12 * c[:, 4] * t ** 2
            t = t - d1 / d2
    else:
        d2 = 2 * c[:, 2]
    qv = qmean + (c * t[:, None] ** np.arange(d)[None, :]).sum(axis=1)
    ok = np.isfinite(t) & (d2 < 0)
    t = np.where(ok, t, 0.0)
    return t * k, qv, ok


def gather_windows(up, rows, cols):
    """up[rows[:, None], cols] for windows that may leave the image (NaN outside)."""
    H, W = up.shape
    inside = (cols >= 0) & (cols < W)
    vals = up[rows[:, None], np.clip(cols, 0, W - 1)].astype(np.float64)
    vals[~inside] = np.nan
    return vals


def _true_vertex(geom, rows, centre, axis, radius):
    """The model's generatrix point in each row plane y = v z: (t px from centre, q 1/m).

    docs/feature_extraction.md section 3.
    """
    s = math.sqrt(1.0 + axis.w ** 2)
    v = geom.v_row[rows]
    y = (v * axis.z_o - v * radius / s - radius * axis.w / s) / (1.0 - v * axis.w)
    Gx = axis.x_o + axis.u * y
    Gz = axis.z_o + axis.w * y - radius / s
    return Gx / Gz * geom.fx + geom.cx - centre, 1.0 / Gz


def _litable(geom, P, A, d):
    """Model surface points (..., 3) that face the projector inside its image."""
    R, t = geom.R, geom.t
    C_p = -R.T @ t
    e = P - A
    n = e - (e @ d)[..., None] * d
    Pp = P @ R.T + t
    proj = geom.rig.projector
    with np.errstate(invalid='ignore', divide='ignore'):
        Up = proj.fx * Pp[..., 0] / Pp[..., 2] + proj.cx
        Vp = proj.fy * Pp[..., 1] / Pp[..., 2] + proj.cy
        return (np.sum((C_p - P) * n, axis=-1) > 0) & (Pp[..., 2] > 0) \
            & (Up >= 1.0) & (Up <= proj.width - 2.0) & (Vp >= 1.0) & (Vp <= proj.height - 2.0)


def _cylinder_residuals_jacobian(P, x_o, z_o, u, w, radius, with_radius):
    """Radial residuals r (n,) and their Jacobian (n, 4 or 5) in (x_o, z_o, u, w[, R])."""
    e = P - np.array([x_o, 0.0, z_o])
    d = np.array([u, 1.0, w])
    n = math.sqrt(u * u + 1.0 + w * w)
    c = np.cross(e, d)
    cn = np.sqrt(np.sum(c * c, axis=1))
    dist = cn / n
    r = dist - radius
    inv = 1.0 / np.maximum(cn * n, 1e-300)
    J = np.empty((P.shape[0], 5 if with_radius else 4))
    J[:, 0] = (c[:, 1] * w - c[:, 2]) * inv                       # d c / d x_o = (0, w, -1)
    J[:, 1] = (c[:, 0] - c[:, 1] * u) * inv                       # d c / d z_o = (1, -u, 0)
    J[:, 2] = (c[:, 1] * e[:, 2] - c[:, 2] * e[:, 1]) * inv - dist * u / n ** 2
    J[:, 3] = (c[:, 0] * e[:, 1] - c[:, 1] * e[:, 0]) * inv - dist * w / n ** 2
    if with_radius:
        J[:, 4] = -1.0
    return r, J


def _line_samples(a, code, lo, bin_w, n_bins):
    """The counted samples of a seam band: (mask (n, n_col), their line, their bin)."""
    sel = (code > 0) & np.isfinite(a)
    jj = np.broadcast_to(np.arange(a.shape[1])[None, :], a.shape)[sel]
    idx = np.clip(((a[sel] - lo) / bin_w).astype(np.intp), 0, n_bins - 1)
    return sel, jj, idx


class NumpyBackend:
    """The reference implementation of the per-pixel stages (whole-array numpy)."""

    name = 'numpy'

    def threads(self, n):
        """Do nothing, as a context: numpy runs in the calling thread."""
        return contextlib.nullcontext()

    def warm_up(self, parallel=False):
        """Nothing to compile."""

    def pipe_runs(self, up, row_step, cs, g, min_run):
        """Longest lit run per sampled row (rows 0, row_step, ...) on the grid j * cs.

        Invalid runs of up to g coarse samples between valid ones are bridged. Returns
        (start, end, keep, n_valid): the run's first and last coarse column (int64,
        inclusive; 0 where the row has none), whether the row keeps it (at least `min_run`
        samples, at least half of them lit), and the number of valid samples in the
        subsampled map.
        """
        M = np.isfinite(up[::row_step, ::cs])
        n, Wc = M.shape
        n_valid = int(M.sum())
        C = np.zeros((n, Wc + 1), dtype=np.int32)
        np.cumsum(M, axis=1, out=C[:, 1:])
        if g > 0:
            j = np.arange(Wc)
            left_cnt = C[:, j] - C[:, np.maximum(j - g, 0)]
            right_cnt = C[:, np.minimum(j + g + 1, Wc)] - C[:, j + 1]
            M = M | ((left_cnt > 0) & (right_cnt > 0))
        P = np.zeros((n, Wc + 2), dtype=np.int8)
        P[:, 1:-1] = M
        d = np.diff(P, axis=1)
        rs, s = np.nonzero(d == 1)
        _, e = np.nonzero(d == -1)
        start = np.zeros(n, np.int64)
        end = np.zeros(n, np.int64)
        keep = np.zeros(n, bool)
        if rs.size:
            length = e - s
            order = np.lexsort((-length, rs))      # per row the longest, the first of ties
            first = np.ones(order.size, dtype=bool)
            first[1:] = rs[order][1:] != rs[order][:-1]
            pick = order[first]
            filled = C[rs[pick], e[pick]] - C[rs[pick], s[pick]]
            r = rs[pick]
            start[r], end[r] = s[pick], e[pick] - 1
            # a pipe's run is mostly lit; bridged speckle is not
            keep[r] = (length[pick] >= min_run) & (filled >= 0.5 * length[pick])
        return start, end, keep, n_valid

    def row_vertices_fit(self, up, geom, rows, centre, n_fits, k, step, degree,
                         min_window_valid):
        """Polynomial vertex of q in each row's window of 2k+1 samples `step` px apart.

        Up to `n_fits` fits per row, the window re-centred on the vertex between fits.
        Window pixels next to an invalid one are left out; a row needs `min_window_valid`
        of its window. Returns (t px from the final centre, q 1/m, ok, mask (n, 2k+1) the
        samples of the last fit, centre (n,) int64 the final window centres).
        """
        centre = np.asarray(centre, np.int64).copy()
        ok = np.ones(rows.size, dtype=bool)
        for it in range(n_fits):
            cols = centre[:, None] + step * np.arange(-k, k + 1)[None, :]
            upw = gather_windows(up, rows, cols)
            qw = geom.inverse_depth(upw, np.clip(cols, 0, geom.width - 1), rows[:, None])
            mask = np.isfinite(qw)
            mask[:, 1:-1] &= mask[:, :-2] & mask[:, 2:]  # drop pixels beside a hole
            enough = mask.mean(axis=1) >= min_window_valid
            t = np.zeros(rows.size)
            qv = np.full(rows.size, np.nan)
            if np.any(enough):
                t[enough], qv[enough], ok_e = _poly_vertex(qw[enough], mask[enough], k, degree)
                t *= step
                ok = enough.copy()
                ok[enough] = ok_e
            else:
                ok = enough
            shift = np.where(ok, np.clip(np.round(t), -k * step, k * step), 0).astype(np.int64)
            if it == n_fits - 1 or not np.any(shift):
                break
            centre = centre + shift  # re-centre the window on the vertex and fit again
        return t, qv, ok, mask, centre

    def model_bias(self, geom, rows, centre, mask, k, step, degree, axis, radius):
        """Fitted-minus-true vertex (dt px, dq 1/m, good) of the model cylinder per row.

        The model's q is sampled on each row's window and `mask` and fitted as the data
        were (rows with less than half the window left are not `good`).
        """
        cols = centre[:, None] + step * np.arange(-k, k + 1)[None, :]
        uc = (cols - geom.cx) / geom.fx
        vc = geom.v_row[rows]
        qm = 1.0 / ray_cylinder_depth(uc, vc[:, None], axis, radius)
        mask = mask & np.isfinite(qm)
        good = mask.mean(axis=1) >= 0.5
        dt = np.zeros(rows.size)
        dq = np.zeros(rows.size)
        if not np.any(good):
            return dt, dq, good
        tf, qf, okf = _poly_vertex(qm[good], mask[good], k, degree)
        t_true, q_true = _true_vertex(geom, rows[good], centre[good], axis, radius)
        dt[good] = tf * step - t_true
        dq[good] = qf - q_true
        good[good] = okf
        return dt, dq, good

    def fit_line(self, D, robust, k_sigma, max_iter, inliers):
        """Fit x = u y + x_d, z = w y + z_d to points D (n, 3), rows beyond k_sigma out.

        Robust sigmas are 1.4826 MAD per coordinate; the fit is repeated (at most
        `max_iter` times) until the inlier set is stable, starting from `inliers`.
        Returns (u, x_d, w, z_d, inliers (n,) bool, rms m).
        """
        Y = D[:, 1]
        A = np.stack([Y, np.ones_like(Y)], axis=1)
        inl = np.array(inliers, dtype=bool)
        for _ in range(max_iter if robust else 1):
            sol, *_ = np.linalg.lstsq(A[inl], D[inl][:, [0, 2]], rcond=None)
            r = D[:, [0, 2]] - A @ sol
            if not robust:
                break
            med = np.median(r[inl], axis=0)
            mad = np.maximum(1.4826 * np.median(np.abs(r[inl] - med), axis=0), 1e-9)
            new = np.all(np.abs(r - med) <= k_sigma * mad, axis=1)
            if new.sum() < 3 or np.array_equal(new, inl):
                break
            inl = new
        (u, w), (x_d, z_d) = sol[0], sol[1]
        rms = float(np.sqrt(np.mean(np.sum(r[inl] ** 2, axis=1)))) if np.any(inl) else math.nan
        return float(u), float(x_d), float(w), float(z_d), inl, rms

    def seam_band(self, up, geom, axis, radius, rows, centre_col, B, step, tol):
        """Axial coordinate and on/off code of every sample of the seam band.

        Row rows[i]'s samples are the columns centre_col[i] + step * (-B .. B). Returns
        (a (n, 2B+1) m along the axis from its point on y = 0, code (n, 2B+1) int8: 0 the
        model point is not seen or not lit, 1 on the surface, 2 off (phase invalid or
        depth off the model by more than `tol` m); and per row the sum, count, min and
        max of a over its coded samples).
        """
        A, d = axis.point, axis.direction
        cols = centre_col[:, None] + step * np.arange(-B, B + 1)[None, :]
        uc = geom.u_col[cols]
        vc = geom.v_row[rows][:, None]
        Zm = ray_cylinder_depth(uc, vc, axis, radius)
        upw = up[rows[:, None], cols].astype(np.float64)
        q = geom.inverse_depth_uv(upw, uc, vc)
        with np.errstate(invalid='ignore', divide='ignore'):
            on = np.isfinite(q) & (np.abs(1.0 / q - Zm) <= tol)
        Pm = np.stack(np.broadcast_arrays(uc * Zm, vc * Zm, Zm), axis=-1)
        seen = np.isfinite(Zm) & _litable(geom, Pm, A, d)
        a = (Pm - A) @ d
        code = np.where(seen, np.where(on, 1, 2), 0).astype(np.int8)
        a_seen = np.where(seen, a, 0.0)
        with np.errstate(invalid='ignore'):
            row_lo = np.where(seen, a, np.inf).min(axis=1)
            row_hi = np.where(seen, a, -np.inf).max(axis=1)
        return a, code, a_seen.sum(axis=1), seen.sum(axis=1).astype(np.int64), row_lo, row_hi

    def seam_bins(self, a, code, lo, bin_w, n_bins):
        """Per axial bin: sample count, off count, sum of a, sum of a over off samples.

        Bin b holds lo + b bin_w <= a < lo + (b + 1) bin_w; samples with code 0 are left
        out.
        """
        sel = code > 0
        x = a[sel]
        off = (code[sel] == 2).astype(np.float64)
        idx = ((x - lo) / bin_w).astype(np.intp)
        return (np.bincount(idx, minlength=n_bins).astype(np.float64),
                np.bincount(idx, weights=off, minlength=n_bins),
                np.bincount(idx, weights=x, minlength=n_bins),
                np.bincount(idx, weights=x * off, minlength=n_bins))

    def seam_lines(self, a, code, lo, bin_w, n_bins):
        """Per line (band column j) and axial bin k: the counts, and the line's high runs.

        Bin k holds lo + k bin_w <= a < lo + (k + 1) bin_w (clipped to 0 .. n_bins - 1);
        code-0 and non-finite samples are left out. Returns (tot, off), each (n_bins,
        n_col) int32: the samples and the off samples of each line's bins; and the runs of
        high bins (more than half the samples off; a single unseen bin between two high
        ones bridged) as int64 arrays (k0, k1, j, below, above): first bin, one past the
        last, line, and the count of surface bins (seen, not high) among the 3 bins before
        and the 3 after the run, in its line. The runs come in no particular order.
        """
        n_col = a.shape[1]
        sel, jj, idx = _line_samples(a, code, lo, bin_w, n_bins)
        flat = idx * n_col + jj
        size = n_bins * n_col
        tot = np.bincount(flat, minlength=size).reshape(n_bins, n_col).astype(np.int32)
        off = np.bincount(flat[code[sel] == 2], minlength=size).reshape(
            n_bins, n_col).astype(np.int32)
        seen = tot > 0
        hi = seen & (off > 0.5 * tot)
        surf = seen & ~hi
        hi[1:-1] |= ~seen[1:-1] & hi[:-2] & hi[2:]
        pad = np.zeros((1, n_col), bool)
        e = np.diff(np.vstack([pad, hi, pad]).astype(np.int8), axis=0)
        starts_k, starts_j = np.nonzero(e == 1)
        ends_k, ends_j = np.nonzero(e == -1)
        o1, o2 = np.lexsort((starts_k, starts_j)), np.lexsort((ends_k, ends_j))
        k0, j0, k1 = starts_k[o1], starts_j[o1], ends_k[o2]
        cs = np.vstack([np.zeros((1, n_col), np.int64), np.cumsum(surf, axis=0)])
        below = cs[k0, j0] - cs[np.clip(k0 - 3, 0, n_bins), j0]
        above = cs[np.clip(k1 + 3, 0, n_bins), j0] - cs[k1, j0]
        return (tot, off, k0.astype(np.int64), k1.astype(np.int64), j0.astype(np.int64),
                below.astype(np.int64), above.astype(np.int64))

    def seam_line_sums(self, a, code, lo, bin_w, tot, off, k_lo, k_hi, j, lines):
        """Sums over chosen cells of the `seam_lines` grids, and per bin over lines.

        The cells: the union over r of bins k_lo[r] .. k_hi[r] - 1 of line j[r]. Returns
        (off, tot, sum of a over the off samples and sum of a over all samples of those
        cells, the number of cells, and per bin (n_bins,) float64 the samples and the off
        samples of the lines `lines`).
        """
        mask = np.zeros(tot.shape, bool)
        for r_lo, r_hi, jr in zip(k_lo, k_hi, j):
            mask[r_lo:r_hi, jr] = True
        sel, jj, idx = _line_samples(a, code, lo, bin_w, tot.shape[0])
        x = a[sel][mask[idx, jj]]
        x_off = a[sel][mask[idx, jj] & (code[sel] == 2)]
        return (float(off[mask].sum()), float(tot[mask].sum()), float(x_off.sum()),
                float(x.sum()), int(mask.sum()), tot[:, lines].sum(1).astype(np.float64),
                off[:, lines].sum(1).astype(np.float64))

    def cylinder_residuals(self, P, x_o, z_o, u, w, radius):
        """Radial residuals dist(P_i, axis) - radius (m) of points P (n, 3)."""
        return _cylinder_residuals_jacobian(P, x_o, z_o, u, w, radius, False)[0]

    def cylinder_normal_equations(self, P, x_o, z_o, u, w, radius, k, with_radius):
        """Huber-weighted (threshold k, m) Gauss-Newton normal equations (H, g).

        H = J^T W J, g = J^T W r over (x_o, z_o, u, w) and, with `with_radius`, the radius.
        """
        r, J = _cylinder_residuals_jacobian(P, x_o, z_o, u, w, radius, with_radius)
        a = np.abs(r)
        wt = np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
        JW = J * wt[:, None]
        return JW.T @ J, JW.T @ r


class NumbaBackend:
    """The per-pixel stages on the numba kernels (`slvs_phase.extraction_kernels`).

    Same arguments and results as `NumpyBackend` (see its methods); this class only
    unpacks the geometry and axis objects into the kernels' plain numbers and arrays.
    """

    name = 'numba'

    def __init__(self, kernels):
        self._k = kernels

    def threads(self, n):
        """Limit the parallel kernels this thread launches to n threads, 0 for all (a context)."""
        return self._k.threads(n)

    def warm_up(self, parallel=False):
        """Compile (or load from numba's cache) the kernels.

        With `parallel`, the parallel builds too.
        """
        self._k.warm_up(parallel)

    def pipe_runs(self, up, row_step, cs, g, min_run):
        return self._k.pipe_runs_rows(up, int(row_step), int(cs), int(g), int(min_run))

    def row_vertices_fit(self, up, geom, rows, centre, n_fits, k, step, degree,
                         min_window_valid):
        centre = np.array(centre, np.int64)       # a copy: the kernel moves the centres
        t, qv, ok, mask = self._k.row_vertices_fit(
            up, np.ascontiguousarray(rows, np.int64), centre, int(n_fits), int(k), int(step),
            int(degree), float(min_window_valid), geom.cx, geom.fx, geom.v_row, geom.parallel,
            geom.cxp, geom.fxp, geom.R, geom.t)
        return t, qv, ok, mask, centre

    def model_bias(self, geom, rows, centre, mask, k, step, degree, axis, radius):
        return self._k.model_bias_rows(
            np.ascontiguousarray(rows, np.int64), np.ascontiguousarray(centre, np.int64),
            np.ascontiguousarray(mask), int(k), int(step), int(degree), geom.cx, geom.fx,
            geom.v_row, axis.point, axis.direction, float(radius), float(axis.x_o),
            float(axis.z_o), float(axis.u), float(axis.w))

    def fit_line(self, D, robust, k_sigma, max_iter, inliers):
        if D.shape[0] < 2:
            return NUMPY.fit_line(D, robust, k_sigma, max_iter, inliers)
        u, x_d, w, z_d, inl, rms = self._k.fit_line(
            np.ascontiguousarray(D, np.float64), bool(robust), float(k_sigma), int(max_iter),
            np.ascontiguousarray(inliers, np.bool_))
        return float(u), float(x_d), float(w), float(z_d), inl, float(rms)

    def seam_band(self, up, geom, axis, radius, rows, centre_col, B, step, tol):
        proj = geom.rig.projector
        return self._k.seam_band(
            up, np.ascontiguousarray(rows, np.int64),
            np.ascontiguousarray(centre_col, np.int64), int(B), int(step), geom.u_col,
            geom.v_row, axis.point, axis.direction, float(radius), float(tol), geom.cxp,
            geom.fxp, geom.R, geom.t, float(proj.fx), float(proj.fy), float(proj.cx),
            float(proj.cy), float(proj.width), float(proj.height))

    def seam_bins(self, a, code, lo, bin_w, n_bins):
        return self._k.seam_bins(a, code, float(lo), float(bin_w), int(n_bins))

    def seam_lines(self, a, code, lo, bin_w, n_bins):
        return self._k.seam_lines(np.ascontiguousarray(a, np.float64),
                                  np.ascontiguousarray(code, np.int8), float(lo),
                                  float(bin_w), int(n_bins))

    def seam_line_sums(self, a, code, lo, bin_w, tot, off, k_lo, k_hi, j, lines):
        return self._k.seam_line_sums(
            np.ascontiguousarray(a, np.float64), np.ascontiguousarray(code, np.int8),
            float(lo), float(bin_w), tot, off, np.ascontiguousarray(k_lo, np.int64),
            np.ascontiguousarray(k_hi, np.int64), np.ascontiguousarray(j, np.int64),
            np.ascontiguousarray(lines, np.int64))

    def cylinder_residuals(self, P, x_o, z_o, u, w, radius):
        return self._k.cylinder_residuals(P, float(x_o), float(z_o), float(u), float(w),
                                          float(radius))

    def cylinder_normal_equations(self, P, x_o, z_o, u, w, radius, k, with_radius):
        return self._k.cylinder_normal_equations(P, float(x_o), float(z_o), float(u),
                                                 float(w), float(radius), float(k),
                                                 bool(with_radius))


NUMPY = NumpyBackend()


@functools.lru_cache(maxsize=None)
def _numba_backend():
    """The numba backend, or None when numba cannot be imported (looked up once)."""
    try:
        from slvs_phase import extraction_kernels
    except ImportError:
        return None
    return NumbaBackend(extraction_kernels)


def backend(choice='auto'):
    """Return the backend object for 'auto', 'numba', 'numpy' (a backend is returned as is).

    'auto' is the numba backend when numba imports, else numpy.

    Raises
    ------
    ValueError
        An unknown name, or 'numba' when numba cannot be imported.
    """
    if isinstance(choice, (NumpyBackend, NumbaBackend)):
        return choice
    if choice not in BACKENDS:
        raise ValueError(f'extraction backend must be one of {", ".join(BACKENDS)}, '
                         f'got {choice!r}')
    if choice == 'numpy':
        return NUMPY
    found = _numba_backend()
    if found is None:
        if choice == 'numba':
            raise ValueError('extraction backend "numba" was asked for but numba cannot be '
                             'imported')
        return NUMPY
    return found
