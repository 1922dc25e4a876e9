"""Projector coordinates of board corners from the two unwrapped phase maps.

At a corner the printed pattern changes (black, white, markers), so the phase map is
noisy or missing in the black squares and the corner itself falls between pixels. Each
corner's (U_p, V_p) is therefore a weighted least-squares quadratic fit
f(dx, dy) = a0 + a1 dx + a2 dy + a3 dx^2 + a4 dx dy + a5 dy^2 of the map over the pixels
of a window around the corner, evaluated at the corner (dx = dy = 0), not the value of
the nearest pixel:

- the window is a square of +-`extent` squares in the board's own coordinates (the
  corner's neighbourhood rectified by the local affine map from camera pixels to board
  squares, `board_windows`), clipped to the printed squares plus a quarter square, so it
  scales with the board's size and tilt in the image and never reaches the background;
- only the white paper counts: pixels whose modulation B' is below
  `min_relative_modulation` of the window's 95th percentile are dropped (in the black
  squares and markers the phase is 15 times noisier and has unwrapping errors);
- weights B'^2 (the decoder's modulation: the phase noise variance is proportional to
  1 / B'^2);
- one robust round: pixels beyond `reject_sigma` weighted RMS of the first fit are
  dropped and the fit repeated (stray unwrapping errors on white pixels).

The phase map is smooth across the printed edges (the projector does not see the print),
so the window may be much larger than the corner-refinement window of the white frame.
Simulated (640 x 512, realistic noise, 10-step dual-frequency sets, 20 views): 0.011 px
RMS at +-1.25 squares against 0.079 px for the old 13 x 13 px window (see
docs/calibration.md).
"""

import numpy as np

#: Board-square margin outside the printed squares a window may reach.
_BOARD_MARGIN_SQUARES = 0.25


def board_windows(board, ids, points, extent=1.25, reach=2):
    """Board-aligned fit windows of the corners: local affine maps and their bounds.

    The map A_k (2 x 2) takes a camera-pixel offset from corner k to a board offset in
    squares; it is the least-squares fit over the detected neighbours within +-`reach`
    corners. The window is A_k d in [lo_k, hi_k] per axis: +-`extent` squares, clipped
    to the printed squares plus a quarter square.

    Parameters
    ----------
    board : slvs_phase.calibrate.board.Board
    ids : ndarray (N,) int
        Corner ids (board.py numbering).
    points : ndarray (N, 2) float64
        Their camera pixels.
    extent : float
        Window half size, board squares.
    reach : int
        Neighbours within this many corners along each axis define the local map.

    Returns
    -------
    axes : ndarray (N, 2, 2) float64
        Pixel offset -> board offset (squares); NaN where fewer than three non-collinear
        neighbours were detected.
    bounds : ndarray (N, 2, 2) float64
        bounds[k, axis] = (lo, hi), squares.
    """
    ids = np.asarray(ids, np.int64).ravel()
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if ids.size != pts.shape[0]:
        raise ValueError(f'board_windows: {ids.size} ids for {pts.shape[0]} points')
    if not (np.isfinite(extent) and extent > 0):
        raise ValueError(f'board_windows: extent must be a positive number of squares, '
                         f'got {extent!r}')
    n, m = board.squares_x - 1, board.squares_y - 1
    lut = {int(i): k for k, i in enumerate(ids)}
    axes = np.full((ids.size, 2, 2), np.nan)
    bounds = np.zeros((ids.size, 2, 2))
    g = _BOARD_MARGIN_SQUARES
    for k, i in enumerate(ids):
        ci, cj = int(i) % n, int(i) // n
        d_pix, d_sq = [], []
        for dj in range(-reach, reach + 1):
            for di in range(-reach, reach + 1):
                ii, jj = ci + di, cj + dj
                if (di or dj) and 0 <= ii < n and 0 <= jj < m and jj * n + ii in lut:
                    d_pix.append(pts[lut[jj * n + ii]] - pts[k])
                    d_sq.append((di, dj))
        # neighbours off one board line (else the map is singular)
        if len(d_pix) >= 3 and np.linalg.matrix_rank(np.array(d_sq, np.float64)) == 2:
            X, *_ = np.linalg.lstsq(np.array(d_pix), np.array(d_sq, np.float64), rcond=None)
            axes[k] = X.T
        # corner (ci, cj) sits 1 + ci squares from the left edge of the squares
        bounds[k, 0] = (max(-extent, -(ci + 1) - g), min(extent, n - ci + g))
        bounds[k, 1] = (max(-extent, -(cj + 1) - g), min(extent, m - cj + g))
    return axes, bounds


def corner_projector_coords(points, up, vp, mod_u, mod_v, half_window=None, min_pixels=12,
                            axes=None, bounds=None, min_relative_modulation=0.0,
                            reject_sigma=None, gradients=False):
    """(U_p, V_p) at sub-pixel camera points by local weighted quadratic fits.

    Parameters
    ----------
    points : ndarray (N, 2) float64
        Camera pixel coordinates (pixel centres at integers).
    up, vp : ndarray (H, W) float32
        Projector column and row maps, projector px, NaN where invalid.
    mod_u, mod_v : ndarray (H, W)
        Modulation B' of the two decodes (weights), DN.
    half_window : int, optional
        A square window of (2 half_window + 1)^2 pixels (when `axes` is None).
    min_pixels : int
        A corner needs this many valid pixels, spread over all four quadrants of the window.
    axes, bounds : ndarray (N, 2, 2), optional
        Board-aligned windows from `board_windows` (instead of `half_window`).
    min_relative_modulation : float
        Pixels with B' below this fraction of the window's 95th percentile are dropped
        (0: all valid pixels count).
    reject_sigma : float, optional
        One robust round: pixels beyond this many weighted RMS are dropped and the fit
        repeated (None: no rejection).
    gradients : bool
        Also return the fits' gradients.

    Returns
    -------
    coords : ndarray (N, 2) float64
        (U_p, V_p); NaN where the fit was not possible.
    grads : ndarray (N, 2, 2) float64
        Only with `gradients`: d(U_p, V_p) / d(x, y) at the points, projector px per
        camera px (row 0: U_p), NaN where the fit was not possible.
    reason : list of str
        '' for a good corner, else why it has no projector coordinates.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if up.shape != vp.shape or up.shape != mod_u.shape or up.shape != mod_v.shape:
        raise ValueError(f'corner_projector_coords: maps of shapes {up.shape}, {vp.shape}, '
                         f'{mod_u.shape}, {mod_v.shape} differ')
    if axes is None:
        if half_window is None or int(half_window) < 1:
            raise ValueError('corner_projector_coords needs half_window >= 1 or the '
                             'board_windows axes and bounds')
    elif bounds is None or np.shape(axes) != (pts.shape[0], 2, 2) \
            or np.shape(bounds) != (pts.shape[0], 2, 2):
        raise ValueError('corner_projector_coords: axes and bounds must both be '
                         f'({pts.shape[0]}, 2, 2) arrays (board_windows)')
    H, W = up.shape
    out = np.full((pts.shape[0], 2), np.nan)
    grads = np.full((pts.shape[0], 2, 2), np.nan)
    reasons = []
    for k, (x, y) in enumerate(pts):
        x0, y0 = int(round(x)), int(round(y))
        if axes is None:
            h = int(half_window)
            if x0 - h < 0 or y0 - h < 0 or x0 + h >= W or y0 + h >= H:
                reasons.append('window leaves the image')
                continue
            inside = None
        else:
            A = axes[k]
            if not np.all(np.isfinite(A)):
                reasons.append('too few neighbouring corners for a board-aligned window')
                continue
            # pixel half size of the window's bounding box
            corners_sq = np.array([[a, b] for a in bounds[k, 0] for b in bounds[k, 1]])
            h = int(np.ceil(np.abs(np.linalg.solve(A, corners_sq.T)).max()))
            if x0 - h < 0 or y0 - h < 0 or x0 + h >= W or y0 + h >= H:
                reasons.append('window leaves the image')
                continue
        sl = np.s_[y0 - h:y0 + h + 1, x0 - h:x0 + h + 1]
        yy, xx = np.mgrid[y0 - h:y0 + h + 1, x0 - h:x0 + h + 1]
        dx, dy = xx - x, yy - y
        if axes is not None:
            bx = A[0, 0] * dx + A[0, 1] * dy
            by = A[1, 0] * dx + A[1, 1] * dy
            inside = ((bx >= bounds[k, 0, 0]) & (bx <= bounds[k, 0, 1])
                      & (by >= bounds[k, 1, 0]) & (by <= bounds[k, 1, 1]))
        coords, why = [], ''
        for f, m in ((up, mod_u), (vp, mod_v)):
            fv, mv = f[sl].astype(np.float64), np.asarray(m[sl], np.float64)
            valid = np.isfinite(fv) & np.isfinite(mv) & (mv > 0)
            if inside is not None:
                valid &= inside
            if min_relative_modulation > 0 and valid.any():
                valid &= mv >= min_relative_modulation * np.percentile(mv[valid], 95)
            if valid.sum() < min_pixels:
                why = 'not lit by the projector'
                break
            ddx, ddy = dx[valid], dy[valid]
            if not (np.any((ddx > 0) & (ddy > 0)) and np.any((ddx < 0) & (ddy > 0))
                    and np.any((ddx > 0) & (ddy < 0)) and np.any((ddx < 0) & (ddy < 0))):
                why = 'projector light covers part of the window only'
                break
            coords.append(_fit_at_origin(ddx / h, ddy / h, fv[valid], mv[valid],
                                         reject_sigma))
        if why:
            reasons.append(why)
            continue
        out[k] = [c[0] for c in coords]
        grads[k] = [[c[1] / h, c[2] / h] for c in coords]
        reasons.append('')
    return (out, grads, reasons) if gradients else (out, reasons)


def _fit_at_origin(dx, dy, f, w, reject_sigma):
    """(a0, a1, a2) of the quadratic fit of f over (dx, dy), weights w^2 (sqrt weights w).

    Normal equations (6 x 6; dx, dy scaled to about +-1, so well conditioned): 20 times
    faster than lstsq on the window's thousands of rows.
    """
    A = np.stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy], axis=1)
    Aw, fw = A * w[:, None], f * w
    coef = _solve(Aw, fw)
    if reject_sigma is not None and dx.size > 12:
        e = Aw @ coef - fw
        s = np.sqrt(np.sum(e * e) / (dx.size - 6))
        keep = np.abs(e) <= reject_sigma * s
        if not keep.all() and keep.sum() > 12:
            coef = _solve(Aw[keep], fw[keep])
    return float(coef[0]), float(coef[1]), float(coef[2])


def _solve(Aw, fw):
    try:
        return np.linalg.solve(Aw.T @ Aw, Aw.T @ fw)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(Aw, fw, rcond=None)[0]
