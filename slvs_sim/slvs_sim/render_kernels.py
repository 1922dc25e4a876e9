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
            out[p] = math.floor(v)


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
        out[i] = math.floor(v)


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
