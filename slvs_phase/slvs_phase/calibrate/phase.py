"""Projector coordinates of board corners from the two unwrapped phase maps.

At a corner the printed pattern changes (black, white, markers), so the phase map is
noisy or missing in the black squares and the corner itself falls between pixels. Each
corner's (U_p, V_p) is therefore a weighted least-squares quadratic fit
f(dx, dy) = a0 + a1 dx + a2 dy + a3 dx^2 + a4 dx dy + a5 dy^2 of the map over the valid
pixels of a square window around the corner, evaluated at the corner (dx = dy = 0),
with weights B'^2 (the decoder's modulation: the phase noise variance is proportional
to 1 / B'^2), not the value of the nearest pixel.
"""

import numpy as np


def corner_projector_coords(points, up, vp, mod_u, mod_v, half_window, min_pixels=12):
    """(U_p, V_p) at sub-pixel camera points by local weighted quadratic fits.

    Parameters
    ----------
    points : ndarray (N, 2) float64
        Camera pixel coordinates (pixel centres at integers).
    up, vp : ndarray (H, W) float32
        Projector column and row maps, projector px, NaN where invalid.
    mod_u, mod_v : ndarray (H, W)
        Modulation B' of the two decodes (weights), DN.
    half_window : int
        The window is (2 half_window + 1)^2 pixels.
    min_pixels : int
        A corner needs this many valid pixels, spread over all four quadrants of the window.

    Returns
    -------
    coords : ndarray (N, 2) float64
        (U_p, V_p); NaN where the fit was not possible.
    reason : list of str
        '' for a good corner, else why it has no projector coordinates.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    H, W = up.shape
    h = int(half_window)
    out = np.full((pts.shape[0], 2), np.nan)
    reasons = []
    for k, (x, y) in enumerate(pts):
        x0, y0 = int(round(x)), int(round(y))
        if x0 - h < 0 or y0 - h < 0 or x0 + h >= W or y0 + h >= H:
            reasons.append('window leaves the image')
            continue
        sl = np.s_[y0 - h:y0 + h + 1, x0 - h:x0 + h + 1]
        u, v = up[sl].astype(np.float64), vp[sl].astype(np.float64)
        valid = np.isfinite(u) & np.isfinite(v)
        if valid.sum() < min_pixels:
            reasons.append('not lit by the projector')
            continue
        yy, xx = np.mgrid[y0 - h:y0 + h + 1, x0 - h:x0 + h + 1]
        dx, dy = (xx - x)[valid], (yy - y)[valid]
        if not (np.any((dx > 0) & (dy > 0)) and np.any((dx < 0) & (dy > 0))
                and np.any((dx > 0) & (dy < 0)) and np.any((dx < 0) & (dy < 0))):
            reasons.append('projector light covers part of the window only')
            continue
        A = np.stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy], axis=1)
        res = []
        for f, m in ((u, mod_u), (v, mod_v)):
            w = np.nan_to_num(np.asarray(m[sl], np.float64)[valid], nan=0.0)
            sw = np.maximum(w, 0.0)   # sqrt of the weight B^2
            coef, *_ = np.linalg.lstsq(A * sw[:, None], f[valid] * sw, rcond=None)
            res.append(coef[0])
        out[k] = res
        reasons.append('')
    return out, reasons
