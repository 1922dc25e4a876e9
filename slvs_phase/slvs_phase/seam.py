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

The seam centre S = A + a_c d is a point of the axis; its camera y is the feature y_s.
"""

from dataclasses import dataclass, field
import math

import numpy as np

from slvs_phase.extraction_backend import backend as get_backend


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
    """

    band: float = 0.3
    depth_tolerance: float = 0.002
    min_width: float = 0.0004
    max_width: float = 0.012
    min_peak: float = 0.8
    min_side: float = 0.002
    bin_px: float = 1.0
    col_step: int = 0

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


@dataclass
class SeamResult:
    point: np.ndarray     # (3,) seam centre S in the camera frame, m (NaN when invalid)
    width: float          # gap width along the axis, m
    valid: bool
    reason: str
    points_used: int      # off pixels that located the gap
    axial: float = math.nan          # a_c, m from the axis point on y = 0
    profile: tuple = field(default=(), repr=False)   # (bin centres m, off fraction)


def _invalid(reason, profile=()):
    return SeamResult(np.full(3, np.nan), math.nan, False, reason, 0, math.nan, profile)


def find_seam(up, geom, axis, radius, half_width_px, params=SeamParams(), backend='auto'):
    """Locate the gap along the pipe; `half_width_px` is the pipe's apparent half-width.

    `backend`: a name or object of `extraction_backend.backend`.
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
    _, a_c, width, used = best
    S = A + a_c * d
    return SeamResult(S, width, True, '', used, a_c, profile)
