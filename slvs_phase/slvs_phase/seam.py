"""The seam centre: the I-groove gap found along the pipe, given the fitted axis.

The gap is a band of the surface (all points with axial coordinate within half a gap of
the seam centre) that returns no light or no consistent phase. A band of pixels around
the camera-facing generatrix is taken in every row; each pixel's ray meets the model
cylinder at an axial coordinate a = (P - A) . d (A the axis point on y = 0, d the unit
direction), and the pixel is "off" when its phase is invalid or its triangulated depth
differs from the model's by more than a tolerance. The fraction of off pixels per axial
bin is a profile along the pipe; runs where it exceeds one half are gap candidates. The
chosen gap's centre is the centroid of its excess off fraction, its width the integral
of that excess. Candidates narrower than `min_width`, wider than `max_width`, or without
observed surface on both sides are rejected with a reason.

The band-wide profile cannot tell the gap from a false band: a tack weld bridging part of
the gap lowers its peak below `min_peak`, and a region of invalid phase beside it (a
highlight, a shadow, an ink mark) covering part of the band's columns is wider and wins,
or merges with the gap into one run (realistic world, issue 13). What is known of a butt
joint decides first (`_line_consensus`): the gap crosses every line (column of the band)
at the same axial position as a run of invalid samples about the nominal gap wide
(`expected_width`) with surface on both sides. Each line's runs of plausible width vote
for their centre; the densest vote wins if at least `min_support` of the lines crossing it
agree. Tack-bridged lines do not vote, nor do lines where a blob makes the run far wider
than the gap; a blob narrow enough to vote covers only some lines. No position prior is
used (there is none at the teach point). The centre and width are then the excess off
samples' centroid and area in the agreeing lines' own runs. Without a consensus the
band-wide choice above stands.

That binary profile snaps to image rows when the seam runs along them (u = w = 0): every
row flips on or off as a whole, so a_c moves in steps of a row pitch (issue 13). Given the
decoder's modulation map B' (DN, same pixels) the binary result is only the detector:
`edge_seam` then locates the gap's two edges to sub-pixel precision in every image column
(or row, whichever crosses the gap more steeply) of the band near the coarse gap, from the
modulation profile across it. With pixel-area integration a pixel a fraction f over the
surface has about f of the surface's modulation, so the edge sits where the integral of the
normalised profile (surface level from the side, gap floor from its middle) says:
e = k_first - 1/2 + sum over the edge window of (B' - floor) / (side - floor) (exact for a
box-filtered straight edge of any slant, unbiased under any symmetric blur, as long as the
window holds the whole transition; docs/feature_extraction.md section 6). Each edge's
fractional pixel is turned into an axial coordinate by the same ray-cylinder intersection
as the band's pixels, the line's centre is the mean of its two edges, and the centres of
the lines are combined robustly (lines with a tack weld bridging the gap, invalid sides or
an edge outside its window are left out, then a median / MAD-trimmed mean). When that fails
the binary centroid stands, with the reason (`SeamResult.fallback_reason`).

The seam centre S = A + a_c d is a point of the axis; its camera y is the feature y_s.
"""

from dataclasses import dataclass, field
import math

import numpy as np

from slvs_phase.cylinder import ray_cylinder_depth
from slvs_phase.extraction_backend import backend as get_backend

METHODS = ('edges', 'binary')


@dataclass(frozen=True)
class SeamParams:
    """Parameters of the seam finder.

    Attributes
    ----------
    band : float
        Half-width of the pixel band around the generatrix, fraction of the pipe's
        apparent half-width.
    depth_tolerance : float
        A valid pixel whose depth differs from the model cylinder's by more is off, m.
    min_width, max_width : float
        Accepted gap widths along the axis, m.
    min_peak : float
        Least off fraction at the gap's deepest bin (0.5 .. 1).
    min_side : float
        Observed surface needed on each side of the gap, m along the axis.
    bin_px : float
        Axial bin size, in axial extents of one pixel.
    col_step : int
        Column stride of the band's samples; 0 = max(1, W // 1280) (every other column of
        a 2560 px wide map, so each row has as many samples as at 1280 px).
    subpixel : bool
        Locate the gap's edges in the modulation map when one is given (`edge_seam`);
        False keeps the binary centroid.
    edge_px : int
        Half-width of each edge's integration window, px along the profile: it must hold
        the whole edge transition (the coarse edge's error, about a pixel, plus the blur).
    side_px : int
        Pixels beside each edge window that give the surface level.
    min_contrast : float
        Least depth of the gap in a line: (side - floor) / side (0 .. 1); lines where the
        gap is shallower (a tack weld bridging it) are left out.
    min_lines : int
        Least number of lines (image columns or rows) with both edges found.
    expected_width : float
        The nominal gap, m (0 = unknown): the per-line detector accepts a line's invalid
        run of width within [expected_width / 3, 2 expected_width + 4 axial pixels]
        (with 0, within [min_width, max_width]).
    min_support : float
        Least fraction of the band's lines whose invalid run agrees with the gap (0 .. 1).
    """

    band: float = 0.3
    depth_tolerance: float = 0.002
    min_width: float = 0.0004
    max_width: float = 0.012
    min_peak: float = 0.8
    min_side: float = 0.002
    bin_px: float = 1.0
    col_step: int = 0
    subpixel: bool = True
    edge_px: int = 3
    side_px: int = 4
    min_contrast: float = 0.5
    min_lines: int = 8
    expected_width: float = 0.002
    min_support: float = 0.25

    def __post_init__(self):
        if not (0.01 <= self.band <= 0.95):
            raise ValueError(f'seam band must be in [0.01, 0.95], got {self.band!r}')
        if not (self.depth_tolerance > 0 and self.min_width >= 0
                and self.max_width > self.min_width and self.min_side >= 0):
            raise ValueError('seam tolerances must be positive and min_width < max_width')
        if not (0.5 <= self.min_peak <= 1.0):
            raise ValueError(f'seam min_peak must be in [0.5, 1], got {self.min_peak!r}')
        if not (self.bin_px > 0):
            raise ValueError('seam bin_px must be positive')
        if not (isinstance(self.col_step, (int, np.integer)) and self.col_step >= 0):
            raise ValueError(f'seam col_step must be an integer >= 0, got {self.col_step!r}')
        for name, lo in (('edge_px', 1), ('side_px', 1), ('min_lines', 1)):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and lo <= v <= 1000):
                raise ValueError(f'seam {name} must be an integer in [{lo}, 1000], got {v!r}')
        if not (self.expected_width >= 0 and 0.0 < self.min_support <= 1.0):
            raise ValueError('seam expected_width must be >= 0 and min_support in (0, 1], '
                             f'got {self.expected_width!r}, {self.min_support!r}')
        if not (0.0 < self.min_contrast <= 1.0):
            raise ValueError(f'seam min_contrast must be in (0, 1], got {self.min_contrast!r}')


@dataclass
class SeamResult:
    """The seam finder's answer.

    Attributes
    ----------
    point : ndarray (3,)
        Seam centre S in the camera frame, m (NaN when invalid).
    width : float
        Gap width along the axis, m.
    valid, reason : bool, str
    points_used : int
        'binary': off pixels that located the gap; 'edges': lines (image columns or rows)
        whose two edges located it.
    axial : float
        a_c, m along the axis from its point on y = 0.
    profile : tuple
        (bin centres m, off fraction) of the binary detector.
    method : str
        'edges' (sub-pixel edges in the modulation map) or 'binary' (the centroid).
    fallback_reason : str
        Why the binary centroid stands although a modulation map was given ('' otherwise).
    binary_axial : float
        The binary detector's a_c, m (the same as `axial` for 'binary').
    """

    point: np.ndarray
    width: float
    valid: bool
    reason: str
    points_used: int
    axial: float = math.nan
    profile: tuple = field(default=(), repr=False)
    method: str = 'binary'
    fallback_reason: str = ''
    binary_axial: float = math.nan


@dataclass
class EdgeSeam:
    """What `edge_seam` found (numbers meaningless unless `valid`).

    Attributes
    ----------
    valid, reason : bool, str
    axial, width : float
        Centre a_c and width of the gap along the axis, m.
    lines_used, lines_tried : int
        Lines whose centres were combined, lines that crossed the gap window.
    line_centres : ndarray (n,)
        a_c of every line with both edges found, m (before the outlier trimming).
    along_rows : bool
        True: the profiles run down image columns (the seam runs along the rows).
    """

    valid: bool
    reason: str
    axial: float = math.nan
    width: float = math.nan
    lines_used: int = 0
    lines_tried: int = 0
    line_centres: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    along_rows: bool = True


def _invalid(reason, profile=()):
    return SeamResult(np.full(3, np.nan), math.nan, False, reason, 0, math.nan, profile)


def _masked_median(X, mask):
    """Median along axis 0 of X (n, m) over the True entries of mask; NaN where none."""
    Y = np.sort(np.where(mask, X, np.inf), axis=0)
    n = mask.sum(axis=0)
    lo = np.clip((n - 1) // 2, 0, None)[None, :]
    hi = np.clip(n // 2, 0, None)[None, :]
    with np.errstate(invalid='ignore'):
        med = 0.5 * (np.take_along_axis(Y, lo, 0)[0] + np.take_along_axis(Y, hi, 0)[0])
    return np.where(n > 0, med, np.nan)


def _axial(geom, axis, radius, cols, rows):
    """Axial coordinate a (m) of the model cylinder's points seen at image (cols, rows) px.

    Fractional pixels allowed (the maps are on the pinhole grid: u, v linear in them).
    """
    uc = (np.asarray(cols, np.float64) - geom.cx) / geom.fx
    vc = (np.asarray(rows, np.float64) - geom.cy) / geom.fy
    Z = ray_cylinder_depth(uc, vc, axis, radius)
    P = np.stack(np.broadcast_arrays(uc * Z, vc * Z, Z), axis=-1)
    return (P - axis.point) @ axis.direction


def find_seam(up, geom, axis, radius, half_width_px, params=SeamParams(), backend='auto',
              modulation=None):
    """Locate the gap along the pipe; `half_width_px` is the pipe's apparent half-width.

    Parameters
    ----------
    up : ndarray (H, W) float
        U_p map on the pinhole grid, NaN invalid.
    geom, axis, radius
        `triangulation.RigGeometry`, the fitted `cylinder.Axis`, its radius (m).
    half_width_px : float
    params : SeamParams
    backend : str or backend object of `extraction_backend.backend`
    modulation : ndarray (H, W) float or None
        The decoder's modulation B' (DN) of the same pixels: the gap's edges are then
        located to sub-pixel precision (`edge_seam`). Of another shape or not finite
        enough: the binary centroid, with the reason in `fallback_reason`.

    Returns
    -------
    SeamResult
    """
    be = get_backend(backend)
    H, W = up.shape
    A = axis.point
    d = axis.direction
    s = math.sqrt(1.0 + axis.w ** 2)
    # the camera-facing generatrix's column in every row (docs/feature_extraction.md)
    v = geom.v_row
    with np.errstate(divide='ignore', invalid='ignore'):
        y = (v * axis.z_o - v * radius / s - radius * axis.w / s) / (1.0 - v * axis.w)
        Gx = axis.x_o + axis.u * y
        Gz = axis.z_o + axis.w * y - radius / s
        Ug = Gx / Gz * geom.fx + geom.cx
    st = params.col_step or max(1, W // 1280)
    B = max(2, int(round(params.band * half_width_px / st)))
    rows = np.flatnonzero(np.isfinite(Ug) & (Gz > 0) & (Ug - B * st >= 0)
                          & (Ug + B * st <= W - 1))
    if rows.size < 3:
        return _invalid('no seam in view: the pipe is not in the image')
    centre_col = np.round(Ug[rows]).astype(np.int64)
    a, code, row_sum, n_row, row_lo, row_hi = be.seam_band(
        up, geom, axis, radius, rows, centre_col, B, st, params.depth_tolerance)
    has = n_row > 0
    if not np.any(has):
        return _invalid('no seam in view: the pipe is not in the image')
    lo, hi = float(row_lo[has].min()), float(row_hi[has].max())
    # axial extent of one pixel near the generatrix: the spread of a across one row's band
    # is B px wide in u; the step between rows is a cleaner measure along the pipe
    a_row = row_sum[has] / n_row[has]
    step = np.median(np.abs(np.diff(a_row))) if a_row.size > 2 else math.nan
    if not np.isfinite(step) or step <= 0:
        return _invalid('no seam in view: the pipe does not extend along the image')
    bin_w = params.bin_px * step
    nb = int(math.ceil((hi - lo) / bin_w)) + 1
    if nb > 200000:
        return _invalid('seam search: the axial range is implausibly long')
    tot, offc, tota, offa = be.seam_bins(a, code, lo, bin_w, nb)
    known = tot >= max(3.0, 0.25 * np.median(tot[tot > 0]))
    frac = np.where(known, offc / np.maximum(tot, 1), np.nan)
    centres = lo + (np.arange(nb) + 0.5) * bin_w
    profile = (centres, frac)
    base = float(np.nanmedian(frac))
    if not np.isfinite(base) or base > 0.5:
        return _invalid('no seam in view: most of the pipe band is invalid', profile)
    high = np.where(known, frac > 0.5, False)
    if not np.any(high):
        return _invalid('no seam in view: no band of invalid phase crosses the pipe', profile)
    best = _line_consensus(a, code, lo, bin_w, nb, params, be)
    if best is None:
        best = _widest_band(offc, tot, tota, offa, frac, known, high, base, bin_w, nb, params,
                            profile)
    if isinstance(best, SeamResult):
        return best
    _, a_c, width, used = best
    method, fallback = 'binary', ''
    a_bin = a_c
    if modulation is not None and params.subpixel:
        edges = edge_seam(modulation, up, geom, axis, radius, a_c, width, Ug,
                          B * st, step, params)
        if edges.valid:
            method, a_c, width, used = 'edges', edges.axial, edges.width, edges.lines_used
        else:
            fallback = edges.reason
    S = A + a_c * d
    return SeamResult(S, width, True, '', used, a_c, profile, method, fallback, a_bin)


def _widest_band(offc, tot, tota, offa, frac, known, high, base, bin_w, nb, params, profile):
    """The band-wide detector: the widest high run of the whole band's off profile.

    Returns (score, a_c m, width m, off samples) or an invalid `SeamResult`.
    """
    # candidate runs of high bins, bridging single unknown or low bins
    hb = np.flatnonzero(high)
    splits = np.flatnonzero(np.diff(hb) > 2) + 1
    best, reasons = None, []
    for run in np.split(hb, splits):
        i0, i1 = run[0], run[-1]
        pad = max(2, int(math.ceil(1.0 / params.bin_px)) + 1)
        j0, j1 = max(0, i0 - pad), min(nb - 1, i1 + pad)
        sl = slice(j0, j1 + 1)
        # excess off pixels over the background rate, per metre of pixel density
        ex = np.clip(offc[sl] - base * tot[sl], 0.0, None)
        density = tot[sl].sum() / ((j1 - j0 + 1) * bin_w)
        width = float(ex.sum() / max(density, 1e-300))
        peak = float(np.nanmax(frac[i0:i1 + 1]))
        exs = float(np.sum(offc[sl] - base * tot[sl]))
        centre = float(np.sum(offa[sl] - base * tota[sl]) / max(exs, 1e-300))
        side_lo = float(np.sum(known[:j0] & (frac[:j0] <= 0.5)) * bin_w) if j0 > 0 else 0.0
        side_hi = float(np.sum(known[j1 + 1:] & (frac[j1 + 1:] <= 0.5)) * bin_w)
        if width < params.min_width or peak < params.min_peak:
            reasons.append(f'a {width * 1e3:.2f} mm band peaking at {peak:.2f} off '
                           f'(noise, not a gap)')
            continue
        if width > params.max_width:
            reasons.append(f'a {width * 1e3:.1f} mm invalid band (wider than the '
                           f'{params.max_width * 1e3:.1f} mm limit)')
            continue
        if min(side_lo, side_hi) < params.min_side:
            reasons.append('a gap at the end of the visible pipe (cannot tell it from the '
                           'image or lit-area border)')
            continue
        if best is None or width * peak > best[0]:
            best = (width * peak, centre, width, int(round(offc[sl].sum())))
    if best is None:
        return _invalid('no seam in view: ' + ('; '.join(reasons) if reasons else
                                               'no gap found'), profile)
    return best


def _line_consensus(a, code, lo, bin_w, nb, params, be):
    """The per-line detector: the axial position where most lines have a gap-wide run.

    The butt joint's gap crosses every line (column) of the band at the same axial
    position, as a run of invalid samples about the gap's width wide with surface on both
    sides. A tack weld bridges some lines: they simply do not vote. A false band (shadow,
    highlight, ink mark) is a blob: it covers only some lines, or is far wider than the gap
    in the lines it covers (then it does not vote either, even where it merges with the
    gap in the band-wide profile). Every line's invalid runs of plausible width vote for
    their centre bin; the gap is the densest vote (within +- 2 bins), if at least
    `min_support` of the lines crossing it agree. The centre and width then come from the
    off profile of the agreeing lines only, as in the band-wide detector.

    Returns (score, a_c m, width m, off samples), or None (no consensus: the band-wide
    detector decides).
    """
    n_col = a.shape[1]
    tot2, off2, k0, k1, j0, below, above = be.seam_lines(a, code, lo, bin_w, nb)
    if k0.size == 0:
        return None
    w_run = (k1 - k0) * bin_w
    if params.expected_width > 0:
        w_min = max(params.min_width, params.expected_width / 3.0)
        w_max = min(params.max_width, 2.0 * params.expected_width + 4.0 * bin_w)
    else:
        w_min, w_max = params.min_width, params.max_width
    # surface within 3 bins on both sides of the run, in the same line
    ok = (w_run >= w_min - bin_w) & (w_run <= w_max) & (below > 0) & (above > 0)
    if not np.any(ok):
        return None
    kc = (k0[ok] + k1[ok] - 1) // 2
    jv = j0[ok]
    votes = np.zeros(nb)
    # one vote per line and bin
    np.add.at(votes, np.unique(kc * n_col + jv) // n_col, 1.0)
    smooth = np.convolve(votes, np.ones(5), mode='same')
    k_best = int(np.argmax(smooth))
    agree = np.abs(kc - k_best) <= 2
    lines = np.unique(jv[agree])
    crossing = int(np.sum(np.any(tot2[max(0, k_best - 2):k_best + 3] > 0, axis=0)))
    if lines.size < max(3, params.min_support * max(crossing, 1)):
        return None
    # of those, the runs of the common width (not a gap merged with a blob beside it)
    wa = w_run[ok][agree]
    w_med = float(np.median(wa))
    agree[agree] = np.abs(wa - w_med) <= max(2.0 * bin_w, 0.25 * w_med)
    lines = np.unique(jv[agree])
    if lines.size < max(3, params.min_support * max(crossing, 1)):
        return None
    # the agreeing runs' own cells and 2 bins beyond each end (the whole transition, so
    # that the result does not depend on where the bins fall): the excess off samples
    # there over the background rate give the centre (centroid) and width (excess area);
    # the background off rate of the agreeing lines is the median over the pipe's bins
    o_s, t_s, oa_s, ta_s, cells, t_all, o_all = be.seam_line_sums(
        a, code, lo, bin_w, tot2, off2, np.maximum(k0[ok][agree] - 2, 0),
        np.minimum(k1[ok][agree] + 2, nb), jv[agree], lines)
    with np.errstate(invalid='ignore', divide='ignore'):
        f_all = o_all / t_all
    base = float(np.median(f_all[t_all >= max(3.0, 0.25 * np.median(t_all[t_all > 0]))]))
    base = min(base, 0.5) if np.isfinite(base) else 0.0
    exs = float(o_s - base * t_s)
    if not (exs > 0 and t_s > 0):
        return None
    centre = float((oa_s - base * ta_s) / exs)
    width = float(exs / (t_s / cells) * bin_w / lines.size)
    if not (params.min_width <= width <= params.max_width):
        return None
    return (float(lines.size), centre, width, int(round(o_s)))


def edge_seam(modulation, up, geom, axis, radius, a0, w0, ug, half_band, row_step,
              params=SeamParams()):
    """The gap's centre and width from its two edges in the modulation map, sub-pixel.

    Parameters
    ----------
    modulation : ndarray (H, W) float
        B' per pixel (DN; any positive scale: only ratios within a line count).
    up : ndarray (H, W) float
        U_p map (NaN invalid): the surface beside each edge must be valid in it.
    geom, axis, radius
        `triangulation.RigGeometry`, `cylinder.Axis`, m.
    a0, w0 : float
        The coarse gap (the binary detector's centre and width), m along the axis.
    ug : ndarray (H,) float
        The camera-facing generatrix's column in every row, px (NaN where none).
    half_band : float
        Half-width of the band around the generatrix, px.
    row_step : float
        Axial extent of one image row along the generatrix, m.
    params : SeamParams

    Returns
    -------
    EdgeSeam
        Invalid with the reason when the map does not fit, the gap is not found in
        `min_lines` lines, or the edges disagree with the coarse gap.
    """
    def fail(reason, **kw):
        return EdgeSeam(False, reason, **kw)

    mod = modulation
    if not isinstance(mod, np.ndarray) or mod.dtype.kind != 'f':
        what = mod.dtype if isinstance(mod, np.ndarray) else type(mod).__name__
        return fail(f'the modulation map must be a float array, got {what}')
    if mod.shape != up.shape:
        return fail(f'the modulation map is of shape {mod.shape} but the phase map '
                    f'{up.shape}')
    H, W = up.shape
    E, S = int(params.edge_px), int(params.side_px)
    # the local axial gradient at the coarse centre picks the profile direction
    rows_g = np.flatnonzero(np.isfinite(ug))
    a_gen = _axial(geom, axis, radius, ug[rows_g], rows_g)
    ok = np.isfinite(a_gen)
    if not np.any(ok):
        return fail('no generatrix point to place the edge profiles')
    i = int(np.argmin(np.abs(np.where(ok, a_gen, np.inf) - a0)))
    r_c, c_c = float(rows_g[i]), float(ug[rows_g[i]])
    a3 = _axial(geom, axis, radius, [c_c, c_c + 1.0, c_c], [r_c, r_c, r_c + 1.0])
    da_dc, da_dr = a3[1] - a3[0], a3[2] - a3[0]
    along_rows = bool(abs(da_dr) >= abs(da_dc))
    p = max(abs(da_dr), abs(da_dc))
    if not (np.isfinite(p) and p > 0):
        return fail('the pipe does not extend along the image near the gap')
    reach = 0.5 * w0 + (E + S + 2) * p
    # the window: per row, the band's columns whose axial coordinate is within reach of the
    # coarse centre (a is close to linear across a row's band: three samples, interpolated)
    hb = float(half_band)
    a_l = _axial(geom, axis, radius, ug[rows_g] - hb, rows_g)
    a_r = _axial(geom, axis, radius, ug[rows_g] + hb, rows_g)
    with np.errstate(invalid='ignore'):
        lo_a, hi_a = np.fmin(a_l, a_r), np.fmax(a_l, a_r)
        sel = (hi_a >= a0 - reach - p) & (lo_a <= a0 + reach + p)
    if not np.any(sel):
        return fail('the gap window is outside the band')
    rr, cg = rows_g[sel], ug[rows_g[sel]]
    slope = (a_r[sel] - a_l[sel]) / (2.0 * hb)        # da / dcol along each row
    with np.errstate(divide='ignore', invalid='ignore'):
        t1 = (a0 - reach - p - a_gen[sel]) / slope
        t2 = (a0 + reach + p - a_gen[sel]) / slope
    flat = ~np.isfinite(t1) | ~np.isfinite(t2)
    c_lo = np.where(flat, cg - hb, np.clip(cg + np.fmin(t1, t2), cg - hb, cg + hb))
    c_hi = np.where(flat, cg + hb, np.clip(cg + np.fmax(t1, t2), cg - hb, cg + hb))
    r0, r1 = int(rr.min()), int(rr.max())
    c0 = max(0, int(math.floor(np.min(c_lo))) - 1)
    c1 = min(W - 1, int(math.ceil(np.max(c_hi))) + 1)
    if r1 - r0 < 2 or c1 - c0 < 2:
        return fail('the gap window is too small')
    rows = np.arange(r0, r1 + 1)
    cols = np.arange(c0, c1 + 1)
    a = _axial(geom, axis, radius, cols[None, :], rows[:, None])
    M = np.asarray(mod[r0:r1 + 1, c0:c1 + 1], np.float64)
    V = np.isfinite(up[r0:r1 + 1, c0:c1 + 1])
    inband = np.abs(cols[None, :] - ug[rows][:, None]) <= half_band
    usable = inband & np.isfinite(a) & np.isfinite(M)
    if not along_rows:                      # profiles along the rows: one line per row
        a, M, V, usable = a.T, M.T, V.T, usable.T
    # profile index k along axis 0, with a increasing in k
    da = np.diff(a, axis=0)
    da = da[np.isfinite(da)]
    if da.size == 0:
        return fail('the gap window is off the model cylinder')
    flip = bool(np.median(da) < 0)
    if flip:
        a, M, V, usable = a[::-1], M[::-1], V[::-1], usable[::-1]
    n_k = a.shape[0]
    a_lo0, a_hi0 = a0 - 0.5 * w0, a0 + 0.5 * w0
    with np.errstate(invalid='ignore'):
        side_lo = (a >= a_lo0 - (E + S) * p) & (a < a_lo0 - E * p)
        win_lo = (a >= a_lo0 - E * p) & (a <= min(a0, a_lo0 + E * p))
        win_hi = (a > max(a0, a_hi0 - E * p)) & (a <= a_hi0 + E * p)
        side_hi = (a > a_hi0 + E * p) & (a <= a_hi0 + (E + S) * p)
        inner = (a > a_lo0 + 1.5 * p) & (a < a_hi0 - 1.5 * p)
    need = side_lo | win_lo | win_hi | side_hi
    tried = np.any(win_lo, axis=0) & np.any(win_hi, axis=0)
    n_tried = int(tried.sum())
    good = (tried & np.all(usable | ~need, axis=0)
            & (side_lo.sum(0) >= 2) & (side_hi.sum(0) >= 2)
            & (win_lo.sum(0) >= 2) & (win_hi.sum(0) >= 2)
            & np.all(V | ~(side_lo | side_hi), axis=0))
    if not np.any(good):
        return fail(f'no line with both sides of the gap observed ({n_tried} crossed it)',
                    lines_tried=n_tried, along_rows=along_rows)
    Mg = M[:, good]
    s_lo = _masked_median(Mg, side_lo[:, good])
    s_hi = _masked_median(Mg, side_hi[:, good])
    n_in = inner[:, good].sum(0)
    f_in = _masked_median(Mg, inner[:, good])
    wl, wh = win_lo[:, good], win_hi[:, good]
    f_min = np.min(np.where(wl | wh, Mg, np.inf), axis=0)
    floor = np.where(n_in >= 2, f_in, f_min)
    depth_lo, depth_hi = s_lo - floor, s_hi - floor
    with np.errstate(invalid='ignore', divide='ignore'):
        deep = (np.minimum(depth_lo / s_lo, depth_hi / s_hi) >= params.min_contrast) \
            & (s_lo > 0) & (s_hi > 0)
        p_lo = (Mg - floor) / depth_lo
        p_hi = (Mg - floor) / depth_hi
    k_lo0 = np.argmax(wl, axis=0)                        # first row of the lo window
    k_lo1 = n_k - 1 - np.argmax(wl[::-1], axis=0)        # its last
    k_hi0 = np.argmax(wh, axis=0)
    k_hi1 = n_k - 1 - np.argmax(wh[::-1], axis=0)
    e_lo = k_lo0 - 0.5 + np.sum(np.where(wl, p_lo, 0.0), axis=0)
    e_hi = k_hi1 + 0.5 - np.sum(np.where(wh, p_hi, 0.0), axis=0)
    j = np.arange(Mg.shape[1])
    # the whole transition inside each window: surface at the outer end, gap at the inner
    inside = ((np.abs(p_lo[k_lo0, j] - 1.0) <= 0.25) & (p_lo[k_lo1, j] <= 0.25)
              & (np.abs(p_hi[k_hi1, j] - 1.0) <= 0.25) & (p_hi[k_hi0, j] <= 0.25)
              & (e_lo > k_lo0 - 0.5) & (e_lo < k_lo1 + 0.5)
              & (e_hi > k_hi0 - 0.5) & (e_hi < k_hi1 + 0.5))
    keep = deep & inside
    if int(keep.sum()) < params.min_lines:
        shallow = int(np.sum(~deep))
        return fail(f'gap edges found in {int(keep.sum())} of {n_tried} lines (fewer than '
                    f'{params.min_lines}; {shallow} without a gap as deep as '
                    f'{params.min_contrast:.2f} of the surface)',
                    lines_tried=n_tried, along_rows=along_rows)
    # fractional profile index -> image pixel -> axial coordinate on the model cylinder
    lines = (cols if along_rows else rows)[good][keep]
    k0 = r0 if along_rows else c0
    k_end = (r1 if along_rows else c1)

    def pixel(e):
        return (k_end - e) if flip else (k0 + e)

    pe_lo, pe_hi = pixel(e_lo[keep]), pixel(e_hi[keep])
    if along_rows:
        a_lo = _axial(geom, axis, radius, lines, pe_lo)
        a_hi = _axial(geom, axis, radius, lines, pe_hi)
    else:
        a_lo = _axial(geom, axis, radius, pe_lo, lines)
        a_hi = _axial(geom, axis, radius, pe_hi, lines)
    centre = 0.5 * (a_lo + a_hi)
    width = a_hi - a_lo
    fin = np.isfinite(centre) & np.isfinite(width)
    centre, width = centre[fin], width[fin]
    if centre.size < params.min_lines:
        return fail('gap edges off the model cylinder', lines_tried=n_tried,
                    along_rows=along_rows)
    # robust combination: lines of another width (a tack's end, a hole) out, then the
    # centres trimmed at 3 MAD about their median
    wm = np.median(width)
    wmad = 1.4826 * np.median(np.abs(width - wm))
    inl = np.abs(width - wm) <= max(3.0 * wmad, 0.25 * p)
    cm = np.median(centre[inl])
    cmad = 1.4826 * np.median(np.abs(centre[inl] - cm))
    inl &= np.abs(centre - cm) <= max(3.0 * cmad, 0.02 * p)
    if int(inl.sum()) < params.min_lines:
        return fail(f'gap edges consistent in {int(inl.sum())} lines (fewer than '
                    f'{params.min_lines})', lines_tried=n_tried, along_rows=along_rows)
    a_c, w_c = float(np.mean(centre[inl])), float(np.mean(width[inl]))
    if abs(a_c - a0) > 1.5 * max(p, row_step) or not (params.min_width <= w_c
                                                      <= params.max_width):
        return fail(f'gap edges ({a_c * 1e3:.3f} mm, {w_c * 1e3:.2f} mm wide) disagree with '
                    f'the detector ({a0 * 1e3:.3f} mm, {w0 * 1e3:.2f} mm)',
                    lines_tried=n_tried, along_rows=along_rows)
    return EdgeSeam(True, '', a_c, w_c, int(inl.sum()), n_tried, centre, along_rows)
