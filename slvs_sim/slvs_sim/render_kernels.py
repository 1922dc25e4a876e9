"""Numba kernels of the renderer's per-frame work: pattern light, defocus, exposure.

The same arithmetic as the numpy forms they replace in `slvs_sim.render` (float32, the
same operations in the same order, no fast-math), so that a frame is bit for bit what the
numpy route gave wherever that route had no reordering (the ideal world and every effect
at its neutral value: see slvs_sim/test/test_world_neutral.py); the defocus blur is a
separable Gaussian with OpenCV's own float kernel taps, equal to cv2.GaussianBlur up to
float32 summation order (1e-5 DN).

Kernels write into arrays the caller allocates (no image-size temporaries), run serial
(one core: the simulated camera is one process among the cell's nodes) and release the
GIL. Compiled with cache=True; `warm_up()` compiles (or loads from numba's cache) every
kernel for the types the renderer passes (slvs_phase.warmup calls it at bootstrap).
Arrays are flat or (H, W) float32 images in DN on the 8-bit scale unless stated.
"""

import math

import numba as nb
import numpy as np

# no fastmath: the float32 operations stay those of numpy's, in numpy's order (bit-exact);
# error_model 'numpy': no per-division checks
_NB = {'nogil': True, 'cache': True, 'error_model': 'numpy'}

#: emit modes: A + B cos(theta - shift) as is; through the inverse-gamma table; given (the
#: caller computed the emitted light, passed as `c`: numba's float32 power differs from
#: numpy's in the last bit, so a projector gamma without its table stays in numpy)
EMIT_LINEAR, EMIT_TABLE, EMIT_GIVEN = 0, 1, 2
#: bins of [0, 1] of `level_starts`
BINS = 1 << 16


@nb.njit(inline='always', **_NB)
def _emit(c, s, kc, ks, ka, q, mode, thresholds, start, table):
    """Emitted light (0 .. 1, float32) of one point from cos / sin of its pattern phase.

    EMIT_TABLE: the level k = round((v ** (1 / gamma)) * levels) of the compensation table
    is the number of `thresholds` <= v (`compensation_thresholds`; start: `level_starts`),
    its light table[k].
    """
    if mode == EMIT_GIVEN:
        return c
    v = c * kc
    v += s * ks
    v += ka
    if q > 0:
        v = np.float32(np.rint(v * q)) / q
    if mode == EMIT_TABLE:
        v = min(max(v, np.float32(0.0)), np.float32(1.0))
        # the level at the start of v's bin of width 1 / BINS (exact: a power of two),
        # then the thresholds inside the bin (0 .. 2 of them for 8 bits)
        k = np.intp(start[min(np.intp(v * np.float32(BINS)), BINS - 1)])
        while k < thresholds.size and thresholds[k] <= v:
            k += 1
        return table[k]
    return v


def compensation_thresholds(gamma, bits):
    """The float32 inputs at which the inverse-gamma table steps to its next level.

    Level k of v (float32, 0 .. 1) is round(v ** float32(1 / gamma) * (2^bits - 1)) with
    numpy's float32 power; threshold j - 1 is the smallest float32 v of level >= j
    (j = 1 .. 2^bits - 1), found by bisection over the float32 bit patterns of [0, 1]. The
    power is monotonic, so the count of thresholds <= v is v's level, bit for bit
    (slvs_sim/test/test_world_render_fast.py checks it around every threshold).

    Returns
    -------
    ndarray float32 (2^bits - 1,)
    """
    n = (1 << bits) - 1
    q = np.float32(n)
    inv = np.float32(1.0 / gamma)

    def level(bits_u32):
        v = bits_u32.astype(np.uint32).view(np.float32)
        return np.round(np.power(v, inv) * q)

    j = np.arange(1, n + 1, dtype=np.float32)
    lo = np.zeros(n, np.int64)                              # level(lo) < j
    hi = np.full(n, np.float32(1.0).view(np.uint32), np.int64)   # level(hi) >= j
    while np.any(hi - lo > 1):
        mid = (lo + hi) // 2
        up = level(mid) >= j
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    return hi.astype(np.uint32).view(np.float32)


def level_starts(thresholds):
    """Level of the compensation table at b / BINS, b = 0 .. BINS - 1 (int32 (BINS,))."""
    edges = np.arange(BINS, dtype=np.float32) / np.float32(BINS)
    return np.searchsorted(thresholds, edges, side='right').astype(np.int32)


@nb.njit(**_NB)
def add_lit(sig, lit_index, shade, c, s, kc, ks, ka, q, mode, thresholds, start,
            table):
    """sig[lit_index] += shade * emit(c, s): the projector's light at the lit pixels.

    Parameters
    ----------
    sig : ndarray float32 (H * W,)
        The image so far (ambient), updated in place.
    lit_index : ndarray int64 (n,)
        Flat pixel indices of the lit pixels.
    shade, c, s : ndarray float32 (n,)
        Signal per unit pattern value (DN); cos and sin of the pattern phase (EMIT_GIVEN:
        c is the emitted light, s unused).
    kc, ks, ka : float32
        B cos(shift), B sin(shift), A of the pattern (A + B cos(theta - shift)).
    q : float32
        2^projector_bits - 1 (0: no quantisation of the pattern value).
    mode : int
        EMIT_LINEAR, EMIT_TABLE or EMIT_GIVEN.
    thresholds, start, table : ndarray
        `compensation_thresholds`, `level_starts` of them and the emitted light per level,
        float32, int32, float32 (EMIT_TABLE only).
    """
    for k in range(lit_index.size):
        i = lit_index[k]
        e = _emit(c[k], s[k], kc, ks, ka, q, mode, thresholds, start, table)
        sig[i] = sig[i] + shade[k] * e


@nb.njit(**_NB)
def set_edges(sig, flat, sub_pixel, shade, c, s, amb_px, amb_k, S, kc, ks, ka, q, mode,
              thresholds, start, table):
    """Supersampled pixels: sig[flat] = mean of their S sub-rays' light + ambient.

    flat (m,) int64: pixel indices; sub_pixel (n,) int64: the lit sub-rays' indices in
    0 .. m * S - 1 (pixel k's rays are k * S .. k * S + S - 1), with shade, c, s (n,)
    float32; amb_px (m,) float32: the pixels' mean ambient at factor 1; amb_k float32.
    """
    m = flat.size
    acc = np.zeros(m * S, dtype=np.float32)
    for k in range(sub_pixel.size):
        acc[sub_pixel[k]] = shade[k] * _emit(c[k], s[k], kc, ks, ka, q, mode, thresholds,
                                             start, table)
    inv = np.float32(S)
    for p in range(m):
        t = np.float32(0.0)
        for j in range(S):
            t += acc[p * S + j]
        sig[flat[p]] = t / inv + amb_px[p] * amb_k


@nb.njit(**_NB)
def mix_levels(sig, W, lo, wl, wh, buf, off, i0, j0, cw, out):
    """The defocused image (flat float32 images of width W), pixel p = (row i, column c).

    out[p] = wl[p] * level lo[p] + wh[p] * level lo[p] + 1, in the reference's order
    (levels of zero weight add nothing). Level 0 is sig; level j >= 1 is the blurred crop
    stored in buf from off[j], row stride cw[j], its origin at (i0[j], j0[j]). (Written out
    in both kernels: as a called helper, even inlined, the loop ran 25 x slower.)
    """
    for i in range(sig.size // W):
        for c in range(W):
            p = i * W + c
            v = np.float32(0.0)
            a, b = wl[p], wh[p]
            L = np.intp(lo[p])
            if a != 0.0:
                if L == 0:
                    v = a * sig[p]
                else:
                    v = a * buf[off[L] + (i - i0[L]) * cw[L] + (c - j0[L])]
            if b != 0.0:
                L += 1
                v += b * buf[off[L] + (i - i0[L]) * cw[L] + (c - j0[L])]
            out[p] = v


@nb.njit(**_NB)
def mix_expose(sig, W, lo, wl, wh, buf, off, i0, j0, cw, light, scale_light, noise_on,
               raw16, normal, shot_k, read2, offset, scale, full, out):
    """`mix_levels` then `expose` in one pass (no float image in between)."""
    zero = np.float32(0.0)
    for i in range(sig.size // W):
        for c in range(W):
            p = i * W + c
            v = np.float32(0.0)
            a, b = wl[p], wh[p]
            L = np.intp(lo[p])
            if a != 0.0:
                if L == 0:
                    v = a * sig[p]
                else:
                    v = a * buf[off[L] + (i - i0[L]) * cw[L] + (c - j0[L])]
            if b != 0.0:
                L += 1
                v += b * buf[off[L] + (i - i0[L]) * cw[L] + (c - j0[L])]
            if scale_light:
                v = v * light
            if noise_on:
                var = v * shot_k
                var = var + read2
                var = np.sqrt(var)
                var = var * normal[raw16[p]]
                v = v + var
            v = v + offset
            v = v * scale
            v = min(max(v, zero), full)
            out[p] = np.int32(v)        # v >= 0: truncation is the floor


@nb.njit(**_NB)
def expose(sig, light, scale_light, noise_on, raw16, normal, shot_k, read2, offset, scale,
           full, out):
    """The camera: light scale, read + shot noise, black level, rounding, saturation.

    Per pixel, as the numpy form: v = sig * light (when scale_light);
    v += sqrt(v * shot_k + read2) * normal[raw16] (when noise_on);
    out = floor(clip((v + offset) * scale, 0, full)).

    sig (n,) float32, raw16 (>= n,) uint16 random bits, normal (65536,) float32 table,
    the scalars float32, out (n,) uint8 or uint16.
    """
    zero = np.float32(0.0)
    for i in range(sig.size):
        v = sig[i]
        if scale_light:
            v = v * light
        if noise_on:
            var = v * shot_k
            var = var + read2
            var = np.sqrt(var)
            var = var * normal[raw16[i]]
            v = v + var
        v = v + offset
        v = v * scale
        v = min(max(v, zero), full)
        out[i] = np.int32(v)            # v >= 0: truncation is the floor (and 3 x
        # faster than math.floor's int64)


@nb.njit(inline='always', **_NB)
def _surface_deviation(theta, z, R, waves, phase, amp):
    """PipeScene.surface_deviation at one point (h, dh_ds, dh_dz), the same sums in order."""
    s = R * theta
    h = 0.0
    dh_ds = 0.0
    dh_dz = 0.0
    for w in range(phase.size):
        ks, kz = waves[w, 0], waves[w, 1]
        arg = ks * s + kz * z + phase[w]
        h += math.cos(arg)
        sn = math.sin(arg)
        dh_ds -= ks * sn
        dh_dz -= kz * sn
    return amp * h, amp * dh_ds, amp * dh_dz


@nb.njit(inline='always', **_NB)
def _tack_bump(theta, z, R, centres, half_s, half_z, height):
    """PipeScene.tack_bump at one point (h, dh_ds, dh_dz); the last covering tack wins."""
    h = 0.0
    hs = 0.0
    hz = 0.0
    k_s = 0.5 * np.pi / half_s
    k_z = 0.5 * np.pi / half_z
    for c in centres:
        s = R * (np.mod(theta - c + np.pi, 2.0 * np.pi) - np.pi)
        if abs(s) < half_s and abs(z) < half_z:
            a = 0.5 * np.pi * s / half_s
            b = 0.5 * np.pi * z / half_z
            ca, cb = math.cos(a), math.cos(b)
            h = height * ca * ca * cb * cb
            hs = -height * cb * cb * 2.0 * ca * math.sin(a) * k_s
            hz = -height * ca * ca * 2.0 * cb * math.sin(b) * k_z
    return h, hs, hz


@nb.njit(**_NB)
def hit_imperfect(o, d, bound_c, M, oe, Rj, cphi, sphi, ae, be, rough, waves, phase, amp, R,
                  gap, gap_var, gap_ca, gap_sa, length, centres, tack_c, tack_near_z,
                  tack_close, tack_half_s, tack_half_z, tack_height, idx, flag, T, X, Nrm):
    """Nearest valid hits of camera rays on the imperfect joint (Renderer._hit_imperfect).

    Per ray, the same formulas in the same order as the numpy form: the bounding-cylinder
    test, each pipe's elliptic cylinder (roughness and the gap's variation included), the
    tack beads, the winner and its outward normal; rays into either pipe's gap that hit
    nothing are the groove.

    Parameters
    ----------
    o : ndarray float64 (3,)
        Camera centre, pipe frame, m.
    d : ndarray float64 (3, N)
        Ray directions, pipe frame.
    bound_c : float
        o_x^2 + o_y^2 - bound^2 of the bounding cylinder.
    M, oe, Rj : ndarray float64 (2, 3, 3), (2, 3), (2, 3, 3)
        Per pipe (A, B): the ellipse-normalising map, the camera centre through it, the
        part's rotation; cphi, sphi (2,): cos / sin of its ovality angle; ae, be: the
        ellipse's semi-axes, m.
    rough : bool
        Roughness on (waves (n, 2) rad/m, phase (n,), amp m: PipeScene._wave_table).
    R, gap, gap_var, gap_ca, gap_sa, length : float
        Radius, gap, its variation, cos / sin of gap_angle, pipe length, m.
    centres : ndarray float64 (n_tacks,)
        Tack angles (empty: none); tack_c = o_x^2 + o_y^2 - R^2, tack_near_z the |z| band
        of the rays tried, tack_close the angular window (rad), tack_half_s, tack_half_z,
        tack_height the bead's half length, half width, height (m).
    idx, flag, T, X, Nrm : outputs (>= N,) int64, (>= N,) int8, (>= N,), (3, >= N),
        (3, >= N) float64
        The rays that hit the pipe (flag 1) or enter the groove (flag 2), in ray order:
        ray index, depth parameter, point, normal (NaN in the groove).

    Returns
    -------
    int
        The number of such rays (the outputs' valid prefix).
    """
    o0, o1, o2 = o[0], o[1], o[2]
    n_out = 0
    n_side = (-1.0, 1.0)
    for r in range(d.shape[1]):
        dx, dy, dz = d[0, r], d[1, r], d[2, r]
        b = o0 * dx + o1 * dy
        if not (b * b - (dx * dx + dy * dy) * bound_c > 0.0 and b < 0.0):
            continue
        best = np.inf
        owner = 0
        P0 = P1 = P2 = 0.0
        groove = False
        g0 = g1 = g2 = gt = 0.0
        w0 = w1 = w2 = 0.0            # the winner's normal
        for j in range(2):
            side = n_side[j]
            Dx = M[j, 0, 0] * dx + M[j, 0, 1] * dy + M[j, 0, 2] * dz
            Dy = M[j, 1, 0] * dx + M[j, 1, 1] * dy + M[j, 1, 2] * dz
            qa = Dx * Dx + Dy * Dy
            qb = oe[j, 0] * Dx + oe[j, 1] * Dy
            disc = qb * qb - qa * (oe[j, 0] ** 2 + oe[j, 1] ** 2 - 1.0)
            if not (disc > 0.0 and qb < 0.0):
                continue
            t = (-qb - math.sqrt(disc)) / qa
            x0, x1, x2 = o0 + t * dx, o1 + t * dy, o2 + t * dz
            # the outward normal of the ellipse at t (the rough case: before the steps)
            ex, ey = (oe[j, 0] + t * Dx) / ae, (oe[j, 1] + t * Dy) / be
            c, s = cphi[j], sphi[j]
            v0, v1 = c * ex - s * ey, s * ex + c * ey
            m0 = Rj[j, 0, 0] * v0 + Rj[j, 0, 1] * v1 + Rj[j, 0, 2] * 0.0
            m1 = Rj[j, 1, 0] * v0 + Rj[j, 1, 1] * v1 + Rj[j, 1, 2] * 0.0
            m2 = Rj[j, 2, 0] * v0 + Rj[j, 2, 1] * v1 + Rj[j, 2, 2] * 0.0
            nn = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            m0, m1, m2 = m0 / nn, m1 / nn, m2 / nn
            if rough:
                rate = min(dx * m0 + dy * m1 + dz * m2, -1e-6)
                t0 = t
                h_s = h_z = 0.0
                for _ in range(2):
                    h, h_s, h_z = _surface_deviation(math.atan2(x1, x0), x2, R, waves, phase,
                                                     amp)
                    t = t0 + h / rate
                    x0, x1, x2 = o0 + t * dx, o1 + t * dy, o2 + t * dz
                m0, m1, m2 = m0 + h_s * m1, m1 - h_s * m0, m2 - h_z
                nn = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
                m0, m1, m2 = m0 / nn, m1 / nn, m2 / nn
            half = 0.5 * gap
            if gap_var > 0 and abs(x2) < 0.5 * (gap + gap_var):
                half = 0.5 * (gap + gap_var * (x0 * gap_ca + x1 * gap_sa) / math.hypot(x0, x1))
            zs = side * x2
            if abs(x2) < half:
                g0, g1, g2, gt = x0, x1, x2, t
                groove = True
            if zs >= half and zs <= half + length and t < best:
                best, P0, P1, P2, owner = t, x0, x1, x2, j + 1
                w0, w1, w2 = m0, m1, m2
        if centres.size:
            a = dx * dx + dy * dy
            disc = b * b - a * tack_c
            if disc > 0.0 and b < 0.0:
                t0 = (-b - math.sqrt(disc)) / a
                x0, x1, x2 = o0 + t0 * dx, o1 + t0 * dy, o2 + t0 * dz
                if abs(x2) < tack_near_z:
                    th = math.atan2(x1, x0)
                    close = False
                    for c in centres:
                        if abs(np.mod(th - c + np.pi, 2.0 * np.pi) - np.pi) < tack_close:
                            close = True
                    if close:
                        rate = min((dx * x0 + dy * x1) / R, -1e-6)
                        t = t0
                        for _ in range(3):
                            h, h_s, h_z = _tack_bump(math.atan2(x1, x0), x2, R, centres,
                                                     tack_half_s, tack_half_z, tack_height)
                            t = t0 + h / rate
                            x0, x1, x2 = o0 + t * dx, o1 + t * dy, o2 + t * dz
                        h, h_s, h_z = _tack_bump(math.atan2(x1, x0), x2, R, centres,
                                                 tack_half_s, tack_half_z, tack_height)
                        rho = math.hypot(x0, x1)
                        nx, ny = x0 / rho, x1 / rho
                        m0, m1, m2 = nx + h_s * ny, ny - h_s * nx, -h_z
                        nn = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
                        if h > 0.0 and t < best:
                            best, P0, P1, P2, owner = t, x0, x1, x2, 3
                            w0, w1, w2 = m0 / nn, m1 / nn, m2 / nn
        if owner == 0 and not groove:
            continue
        idx[n_out] = r
        if owner != 0:
            flag[n_out] = 1
            T[n_out] = best
            X[0, n_out], X[1, n_out], X[2, n_out] = P0, P1, P2
            Nrm[0, n_out], Nrm[1, n_out], Nrm[2, n_out] = w0, w1, w2
        else:
            flag[n_out] = 2
            T[n_out] = gt
            X[0, n_out], X[1, n_out], X[2, n_out] = g0, g1, g2
            Nrm[0, n_out] = Nrm[1, n_out] = Nrm[2, n_out] = np.nan
        n_out += 1
    return n_out


@nb.njit(inline='always', **_NB)
def _g1(c, a2):
    c = min(max(c, 1e-6), 1.0)
    return 2.0 * c / (c + math.sqrt(a2 + (1.0 - a2) * c * c))


@nb.njit(**_NB)
def shade_hits(x, y, z, nx, ny, nz, on_pipe, o, cp, Pr, Pt, proj, kdist, has_dist, k, pdn,
               adn, ref_dist, alb_on, alb_grid, alb_n_s, alb_z_max, alb_step, marks, R,
               ink_width, ink_albedo, spec_w, alpha, f0, lit, Up, Vp, shade, amb):
    """Projector visibility, projection and shading of surface hits (Renderer._trace).

    The same formulas in the same order as the numpy form, per hit: the projector column
    and row through its plumb_bob distortion, facing and field of view, Lambertian shading
    with the inverse-square fall-off, the surface albedo (tabulated field, ink marks) and
    the GGX lobe.

    Parameters
    ----------
    x, y, z, nx, ny, nz : ndarray float64 (n,)
        Hit points and unit normals, pipe frame (normals NaN in the groove).
    on_pipe : ndarray bool (n,)
    o, cp : ndarray float64 (3,)
        Camera and projector centres, pipe frame, m.
    Pr, Pt : ndarray float64 (3, 3), (3,)
        p_T_pipe's rotation and translation.
    proj : ndarray float64 (6,)
        fx, fy, cx, cy, width, height of the projector (px); kdist (5,) its k1, k2, p1,
        p2, k3; has_dist: apply them.
    k, pdn, adn, ref_dist : float
        gain * albedo, projector_dn, ambient_dn (DN), reference_distance (m, 0: none).
    alb_on : int
        0: uniform albedo; 1: ink marks only; 2: the field and the marks. alb_grid
        (n_s + 1, n_z), alb_n_s, alb_z_max, alb_step: the field's table
        (PipeScene._albedo_field); marks (m, 2): ink mark (theta, z); R, ink_width,
        ink_albedo: radius (m), mark width (m), mark albedo.
    spec_w, alpha, f0 : float
        Specular weight (0: none), GGX alpha, Fresnel F0.
    lit, Up, Vp, shade, amb : outputs (n,) bool, float64 x 4
    """
    W, H = proj[4], proj[5]
    k1, k2, p1, p2, k3 = kdist[0], kdist[1], kdist[2], kdist[3], kdist[4]
    a2 = alpha * alpha
    for i in range(x.size):
        xi, yi, zi = x[i], y[i], z[i]
        lx, ly, lz = cp[0] - xi, cp[1] - yi, cp[2] - zi
        dist = math.sqrt(lx * lx + ly * ly + lz * lz)
        cos_i = (nx[i] * lx + ny[i] * ly + nz[i] * lz) / dist
        X = Pr[0, 0] * xi + Pr[0, 1] * yi + Pr[0, 2] * zi + Pt[0]
        Y = Pr[1, 0] * xi + Pr[1, 1] * yi + Pr[1, 2] * zi + Pt[1]
        Z = Pr[2, 0] * xi + Pr[2, 1] * yi + Pr[2, 2] * zi + Pt[2]
        xp, yp = X / Z, Y / Z
        if has_dist:
            r2 = xp * xp + yp * yp
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = xp * radial + 2.0 * p1 * xp * yp + p2 * (r2 + 2.0 * xp * xp)
            yd = yp * radial + p1 * (r2 + 2.0 * yp * yp) + 2.0 * p2 * xp * yp
            xp, yp = xd, yd
        u = proj[0] * xp + proj[2]
        v = proj[1] * yp + proj[3]
        Up[i], Vp[i] = u, v
        in_fov = Z > 0 and u >= -0.5 and u <= W - 0.5 and v >= -0.5 and v <= H - 0.5
        li = on_pipe[i] and cos_i > 0.0 and in_fov
        lit[i] = li
        falloff = (ref_dist / dist) ** 2 if ref_dist > 0 else 1.0
        sh = k * pdn * max(cos_i, 0.0) * falloff
        am = k * adn
        if alb_on and on_pipe[i]:
            th = math.atan2(yi, xi)
            a = 1.0
            if alb_on == 2:
                uu = np.mod(th, 2.0 * np.pi) * (alb_n_s / (2.0 * np.pi))
                vv = min(max((zi + alb_z_max) / alb_step, 0.0), alb_grid.shape[1] - 1.000001)
                gi = min(np.intp(uu), alb_n_s - 1)
                gj = np.intp(vv)
                fu, fv = uu - gi, vv - gj
                a = (alb_grid[gi, gj] * (1 - fu) * (1 - fv) + alb_grid[gi + 1, gj] * fu
                     * (1 - fv) + alb_grid[gi, gj + 1] * (1 - fu) * fv
                     + alb_grid[gi + 1, gj + 1] * fu * fv)
            for m in range(marks.shape[0]):
                th0, z0 = marks[m, 0], marks[m, 1]
                if abs(zi - z0) < 1.5 * ink_width:
                    ds = R * (np.mod(th - th0 + np.pi, 2.0 * np.pi) - np.pi)
                    rr = (ds / (0.5 * ink_width)) ** 2 + ((zi - z0) / (1.5 * ink_width)) ** 2
                    if rr < 1.0:
                        a = a * ink_albedo
            sh = sh * a
            am = am * a
        if spec_w > 0.0 and li:
            n0, n1, n2 = nx[i], ny[i], nz[i]
            l0, l1, l2 = lx / dist, ly / dist, lz / dist
            v0, v1, v2 = o[0] - xi, o[1] - yi, o[2] - zi
            vn = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            v0, v1, v2 = v0 / vn, v1 / vn, v2 / vn
            h0, h1, h2 = l0 + v0, l1 + v1, l2 + v2
            hn = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
            h0, h1, h2 = h0 / hn, h1 / hn, h2 / hn
            ci = n0 * l0 + n1 * l1 + n2 * l2
            co = n0 * v0 + n1 * v1 + n2 * v2
            ch = n0 * h0 + n1 * h1 + n2 * h2
            cd = l0 * h0 + l1 * h1 + l2 * h2
            den = ch * ch * (a2 - 1.0) + 1.0
            D = a2 / (np.pi * den * den)
            F = f0 + (1.0 - f0) * math.pow(1.0 - min(max(cd, 0.0), 1.0), 5.0)
            lobe = 0.0
            if ci > 0.0 and co > 0.0:
                lobe = np.pi * D * _g1(ci, a2) * _g1(co, a2) * F / (4.0 * max(co, 1e-3))
            sh = sh + k * spec_w * pdn * falloff * lobe
        shade[i] = sh
        amb[i] = am


@nb.njit(**_NB)
def scatter_maps(idx, lit, on_pipe, in_groove, Up, Vp, t, z, shade, amb, U_map, V_map,
                 depth, z_map, shading, ambient, pipe_mask, lit_mask, groove_mask):
    """The geometry's per-pixel maps from the per-hit values (flat outputs, H * W).

    U_map, V_map, shading: the hit's value where lit (else NaN, NaN, 0); depth, z_map,
    ambient: where on the pipe (else NaN, NaN, 0); the three masks. idx (n,) int64: the hit
    pixels; the rest (n,). amb may be a broadcast scalar (stride 0).
    """
    nan = np.nan
    for p in range(U_map.size):
        U_map[p] = nan
        V_map[p] = nan
        depth[p] = nan
        z_map[p] = nan
        shading[p] = 0.0
        ambient[p] = 0.0
        pipe_mask[p] = False
        lit_mask[p] = False
        groove_mask[p] = False
    for k in range(idx.size):
        p = idx[k]
        if lit[k]:
            U_map[p], V_map[p], shading[p] = Up[k], Vp[k], shade[k]
            lit_mask[p] = True
        if on_pipe[k]:
            depth[p], z_map[p], ambient[p] = t[k], z[k], amb[k]
            pipe_mask[p] = True
        if in_groove[k]:
            groove_mask[p] = True


def warm_up():
    """Compile (or load from numba's cache) every kernel for the renderer's types."""
    f32 = np.float32
    n, H, W = 16, 8, 8
    sig = np.zeros(H * W, f32)
    idx = np.arange(n, dtype=np.int64)
    v = np.full(n, 0.5, f32)
    table = np.linspace(0.0, 1.0, 256).astype(f32)
    thr = table[1:].copy()
    start = level_starts(thr)
    for mode in (EMIT_LINEAR, EMIT_TABLE, EMIT_GIVEN):
        add_lit(sig, idx, v, v, v, f32(0.5), f32(0.0), f32(0.5), f32(255.0), mode, thr, start,
                table)
        set_edges(sig, np.arange(4, dtype=np.int64), idx, v, v, v, np.zeros(4, f32), f32(1.0),
                  4, f32(0.5), f32(0.0), f32(0.5), f32(0.0), mode, thr, start, table)
    lo = np.zeros(H * W, np.int8)
    w = np.full(H * W, 0.5, f32)
    buf = np.zeros(2 * H * W, f32)
    meta = (np.array([0, 0], np.int64), np.zeros(2, np.int64), np.zeros(2, np.int64),
            np.full(2, W, np.int64))
    mix_levels(sig, W, lo, w, w, buf, *meta, np.zeros(H * W, f32))
    raw = np.zeros(H * W, np.uint16)
    normal = np.zeros(65536, f32)
    for dtype in (np.uint8, np.uint16):
        out = np.zeros(H * W, dtype)
        expose(sig, f32(1.0), True, True, raw, normal, f32(0.025), f32(4.0), f32(0.5),
               f32(1.0), f32(255.0), out)
        mix_expose(sig, W, lo, w, w, buf, *meta, f32(1.0), True, True, raw, normal,
                   f32(0.025), f32(4.0), f32(0.5), f32(1.0), f32(255.0), out)
    # a ray from (0, -0.2, 0) towards the pipe of radius 0.05 along y
    d = np.array([[0.0, 0.01], [1.0, 1.0], [0.0, 0.002]])
    N = d.shape[1]
    eye = np.stack([np.eye(3), np.eye(3)]) * np.array([20.0, 20.0, 1.0])[:, None]
    for rough in (False, True):
        for centres in (np.zeros(0), np.array([1.0, 3.0])):
            hit_imperfect(np.array([0.0, -0.2, 0.0]), d, 0.04 - 0.0026, eye,
                          np.array([[0.0, -4.0, 0.0], [0.0, -4.0, 0.0]]), eye / 20.0,
                          np.ones(2), np.zeros(2), 0.05, 0.05, rough, np.ones((2, 2)),
                          np.zeros(2), 1e-5, 0.05, 0.002, 0.0005, 1.0, 0.0, 0.5, centres,
                          0.04 - 0.0025, 0.01, 0.2, 0.003, 0.002, 0.001,
                          np.zeros(N, np.int64), np.zeros(N, np.int8), np.zeros(N),
                          np.zeros((3, N)), np.zeros((3, N)))
    f = np.full(N, 0.01)
    out = [np.zeros(N, np.bool_)] + [np.zeros(N) for _ in range(4)]
    for alb_on in (0, 1, 2):
        shade_hits(f, f, f, f, f, f, np.ones(N, np.bool_), np.zeros(3), np.ones(3), np.eye(3),
                   np.zeros(3), np.array([1.0, 1.0, 0.0, 0.0, 10.0, 10.0]), np.zeros(5), True,
                   1.0, 120.0, 15.0, 0.45, alb_on, np.ones((4, 4)), 3, 0.001, 0.0005,
                   np.zeros((1, 2)), 0.05, 0.004, 0.4, 0.35, 0.3, 0.56, *out)
    b = np.ones(N, np.bool_)
    for amb in (f, np.broadcast_to(1.0, (N,))):
        scatter_maps(np.arange(N, dtype=np.int64), b, b, b, f, f, f, f, f, amb,
                     *(np.zeros(4) for _ in range(6)), *(np.zeros(4, np.bool_) for _ in range(3)))
