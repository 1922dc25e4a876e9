"""The cylinder axis from a phase map by the paper's generatrix route, with refinements.

Per camera row the point of largest inverse depth q = 1 / Z (the paper's Q = u_p - u_c in
the parallel rig, exact triangulation otherwise; see `triangulation`) is the surface point
of least depth in that row's plane. These points D = (Z u_c, Z v_c, Z) lie on the one
generatrix whose outward normal is (0, w, -1) / sqrt(1 + w^2); a line fit x = u y + x_D,
z = w y + z_D and the offsets of `cylinder.generatrix_offsets` give the axis
(docs/feature_extraction.md derives both).

Refinements over the paper, each switchable (`GeneratrixParams`):

- sub-pixel vertex: a polynomial fit of q along the row over a window around the pipe's
  centre line (never near the noisy silhouette edges), instead of the integer maximum;
- model debiasing: the polynomial is not the exact row profile, so its vertex is biased
  by the profile's asymmetry; the bias is computed on the current cylinder estimate
  (same window, same mask) and removed, one or more times;
- robust line fit: least squares with iterative rejection of rows beyond k robust sigmas;
- two-pipe axis model (`two_pipe_axis`, `AxisModelParams`): a butt joint is two pipes
  whose axes are offset (high-low) and meet at an angle (kink); each pipe's rows are
  fitted on their own and the joint's reference axis is the bisector of the two axes
  through the midpoint of their seam-plane points.

Arrays: phase maps are (H, W) projector columns (px), NaN invalid; rows and columns are
integer pixel indices; points are camera-frame metres.
"""

from dataclasses import dataclass, field
import functools
import math

import numpy as np

from slvs_phase.cylinder import Axis, generatrix_offsets, ray_cylinder_depth
from slvs_phase.extraction_backend import backend as get_backend, gather_windows
from slvs_phase.parameters import check_fields, param

CENTRINGS = ('line', 'iterate')
_LINE_ROWS = 64   # rows sampled for the vertex line of the 'line' centring


@dataclass(frozen=True)
class GeneratrixParams:
    """Parameters of the generatrix route (fractions are of the pipe's half-width in px).

    Attributes
    ----------
    subpixel : bool
        Polynomial vertex per row (True) or the integer maximum (the paper).
    degree : int
        Degree of the row polynomial (2 .. 4).
    window : float
        Half-width of the vertex-fit window, fraction of the half-width.
    search : float
        Half-width of the integer-maximum search around the run centre, fraction.
    edge_margin : float
        Part of the lit run at each edge that the window must not touch, fraction.
    min_window_valid : float
        Least fraction of valid pixels in a row's window for the row to count.
    debias_iterations : int
        Most model debiasing passes (0: none). Needs `subpixel`.
    debias_tolerance : float
        Stop debiasing when no feature moved by more than this (m, or - for u, w). The
        passes contract the error about 12-fold each, so the result is within about a
        tenth of this of the converged one (1e-7: 6 passes at the paper's desired pose,
        4 at its initial one).
    robust : bool
        Reject outlier rows in the line fit (False: plain least squares).
    outlier_sigma : float
        Rejection threshold, robust sigmas (1.4826 MAD).
    min_rows : int
        Least number of rows (generatrix points) for a valid axis.
    row_step : int
        Use every row_step-th row.
    close_px : int
        Invalid runs up to this many pixels inside the pipe are bridged when finding the
        pipe's extent per row (the seam gap, dropouts, a specular highlight's saturated
        stripe); 0 (default) = 48 px per 1280 px of map width, so a 1280 px map is
        bridged as before and a highlight keeps its share of the pipe at 2560 px.
    col_step : int
        Column stride of the vertex-fit window (the fit and the debiasing use the same
        samples); 0 = max(1, W // 1280), so a 2560 px wide map is fitted on every other
        column and a 1280 px one on all.
    centring : str
        Where each row's window is centred: 'line' (default) on a line through the
        vertices of about 64 sample rows, one fit per row; 'iterate' from the run's
        centre, re-centred on the vertex twice (three fits per row; the vertex is often
        a third of the window off the run's centre).
    """

    subpixel: bool = True
    degree: int = 2
    window: float = 0.5
    search: float = 0.5
    edge_margin: float = 0.08
    min_window_valid: float = 0.7
    debias_iterations: int = 10
    debias_tolerance: float = 1e-7
    robust: bool = True
    outlier_sigma: float = 3.5
    min_rows: int = 30
    row_step: int = 1
    close_px: int = 0
    col_step: int = 0
    centring: str = 'line'

    def __post_init__(self):
        if self.centring not in CENTRINGS:
            raise ValueError(f'generatrix centring must be one of {", ".join(CENTRINGS)}, '
                             f'got {self.centring!r}')
        if self.degree not in (2, 3, 4):
            raise ValueError(f'generatrix degree must be 2, 3 or 4, got {self.degree!r}')
        for name, lo, hi in (('window', 0.02, 0.9), ('search', 0.05, 0.95),
                             ('edge_margin', 0.0, 0.5), ('min_window_valid', 0.1, 1.0),
                             ('outlier_sigma', 1.5, 100.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo <= v <= hi):
                raise ValueError(f'generatrix {name} must be in [{lo}, {hi}], got {v!r}')
        for name, lo in (('debias_iterations', 0), ('min_rows', 3), ('row_step', 1),
                         ('close_px', 0), ('col_step', 0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= lo):
                raise ValueError(f'generatrix {name} must be an integer >= {lo}, got {v!r}')

    @classmethod
    def paper(cls):
        """The paper as printed: integer maximum, plain least squares, no debiasing."""
        return cls(subpixel=False, debias_iterations=0, robust=False)


@dataclass
class PipeRuns:
    """The pipe's lit extent in each row that shows it (full-resolution columns)."""

    rows: np.ndarray        # (n,) int row indices
    left: np.ndarray        # (n,) int first lit column
    right: np.ndarray       # (n,) int last lit column
    cut: np.ndarray         # (n,) bool: the run touches the left or right image border
    valid_fraction: float   # fraction of valid pixels in the (subsampled) map


def pipe_runs(up, row_step=1, close_px=0, min_run_px=None, backend='auto'):
    """The longest lit run per row (after bridging short invalid runs): the pipe's extent.

    Columns are sampled every `col_step` = max(1, W // 640) pixels, so run ends are known to
    that step. Rows whose longest run is shorter than `min_run_px` (default W / 50) are
    left out. Invalid runs up to `close_px` px (0: 48 px per 1280 px of width) are bridged.
    `backend`: a name or object of `extraction_backend.backend`.
    """
    H, W = up.shape
    cs = max(1, W // 640)
    rows = np.arange(0, H, row_step)
    g = max(1, int(close_px or 48 * W // 1280) // cs)
    min_run = max(3, (W // 50 if min_run_px is None else int(min_run_px)) // cs)
    s0, e0, keep, n_valid = get_backend(backend).pipe_runs(up, row_step, cs, g, min_run)
    Wc = (W + cs - 1) // cs
    valid_fraction = n_valid / float(rows.size * Wc)
    r, s0, e0 = rows[keep], s0[keep], e0[keep]
    cut = (s0 == 0) | (e0 == Wc - 1)
    return PipeRuns(r, s0 * cs, np.minimum(e0 * cs + cs - 1, W - 1), cut, valid_fraction)


@dataclass
class RowVertices:
    """Per-row vertices of q: the generatrix points before the line fit."""

    rows: np.ndarray      # (n,) int
    centre: np.ndarray    # (n,) int window centre column
    t: np.ndarray         # (n,) vertex offset from the centre, px (float)
    q: np.ndarray         # (n,) inverse depth at the vertex, 1/m
    mask: np.ndarray      # (n, 2k+1) bool, window samples that entered the fit
    k: int                # window half-width, samples
    step: int = 1         # column stride of the window samples, px


def window_step(params, width):
    """The vertex-fit window's column stride for a map `width` px wide."""
    return params.col_step or max(1, int(width) // 1280)


def _vertex_line(rows, cols, k_sigma=3.5, iterations=4):
    """Robust line col = a + b row through vertex columns; (a, b), or None (< 8 rows)."""
    inl = np.isfinite(cols)
    if inl.sum() < 8:
        return None
    A = np.stack([np.ones(rows.size), rows.astype(np.float64)], axis=1)
    for _ in range(iterations):
        coef = np.linalg.lstsq(A[inl], cols[inl], rcond=None)[0]
        r = cols - A @ coef
        med = np.median(r[inl])
        mad = max(1.4826 * np.median(np.abs(r[inl] - med)), 0.05)
        new = inl & (np.abs(r - med) <= k_sigma * mad)
        if new.sum() < 8 or np.array_equal(new, inl):
            break
        inl = new
    return coef


def row_vertices(up, geom, runs, params, backend='auto'):
    """Vertices of q per usable row. Returns (RowVertices, reason) (reason '' when fine).

    Sub-pixel route (`params.centring`): 'line' fits the windows of a subsample of rows
    from the lit runs' centres, re-centring twice, fits a line to their vertex columns
    (the image of the generatrix is a straight line) and fits every row once around it;
    'iterate' fits every row from its run's centre, re-centring twice.
    """
    keep = ~runs.cut
    if not np.any(keep):
        return None, 'the pipe is cut by the left or right image border in every row'
    rows, left, right = runs.rows[keep], runs.left[keep], runs.right[keep]
    half = 0.5 * (right - left)
    h_med = float(np.median(half))
    centre = np.round(0.5 * (left + right)).astype(np.int64)
    st = window_step(params, up.shape[1])
    if params.subpixel:
        be = get_backend(backend)
        k = max(3, int(round(params.window * h_med / st)))
        n_fits = 3
        fit = functools.partial(be.row_vertices_fit, up, geom, k=k, step=st,
                                degree=params.degree, min_window_valid=params.min_window_valid)
        if params.centring == 'line':
            sub = slice(None, None, max(1, rows.size // _LINE_ROWS))
            t, _, ok, _, c = fit(rows[sub], centre[sub], 3)
            ok &= np.abs(t) <= 0.5 * k * st
            coef = _vertex_line(rows[sub], np.where(ok, c + t, np.nan))
            if coef is not None:
                centre = np.clip(np.round(coef[0] + coef[1] * rows), left, right)
                centre = centre.astype(np.int64)
                n_fits = 1
        t, qv, ok, mask, centre = fit(rows, centre, n_fits)
        ok &= np.abs(t) <= 0.5 * k * st
        margin = params.edge_margin * half
        inside = (centre - k * st >= left + margin) & (centre + k * st <= right - margin)
        ok &= inside
        return RowVertices(rows[ok], centre[ok], t[ok], qv[ok], mask[ok], k, st), ''
    a = max(1, int(round(params.search * h_med)))
    cols = centre[:, None] + np.arange(-a, a + 1)[None, :]
    upw = gather_windows(up, rows, cols)
    qw = geom.inverse_depth(upw, np.clip(cols, 0, geom.width - 1), rows[:, None])
    has = np.any(np.isfinite(qw), axis=1)
    j = np.argmax(np.where(np.isfinite(qw), qw, -np.inf), axis=1)
    qv = qw[np.arange(rows.size), j]
    c = centre + j - a
    margin = params.edge_margin * half
    ok = has & (c >= left + margin) & (c <= right - margin)
    return RowVertices(rows[ok], c[ok], np.zeros(int(ok.sum())), qv[ok],
                       np.isfinite(qw[ok]), 0), ''


def vertex_points(geom, rv, t=None, q=None):
    """Generatrix points D (n, 3), m, from row vertices (optionally corrected t, q)."""
    t = rv.t if t is None else t
    q = rv.q if q is None else q
    uc = (rv.centre + t - geom.cx) / geom.fx
    vc = geom.v_row[rv.rows]
    Z = 1.0 / q
    return np.stack([uc * Z, vc * Z, Z], axis=-1)


def model_vertex_bias(geom, rv, axis, radius, degree, backend='auto'):
    """The fitted-minus-true vertex (dt px, dq 1/m) of the model cylinder in each row.

    The model's q profile is sampled on the rows' own windows and masks and fitted as the
    data were; the true vertex is the model's generatrix point in the row plane.
    """
    return get_backend(backend).model_bias(geom, rv.rows, rv.centre, rv.mask, rv.k, rv.step,
                                           degree, axis, radius)


@dataclass
class LineFit:
    """x = u y + x_D, z = w y + z_D fitted to generatrix points."""

    u: float
    x_d: float
    w: float
    z_d: float
    inliers: np.ndarray   # (n,) bool
    rms: float            # RMS distance of the inliers from the line, m


def fit_line(D, robust=True, k_sigma=3.5, max_iter=10, backend='auto', inliers=None):
    """Fit the generatrix line to points D (n, 3); rows beyond k_sigma robust sigmas out.

    `inliers` (n,) bool, optional: the rows of the first fit (default all; a previous
    fit's inliers make the rejection converge in fewer iterations). Fewer than 3 of them
    start from all rows.
    """
    if inliers is None or np.count_nonzero(inliers) < 3:
        inliers = np.ones(D.shape[0], dtype=bool)
    u, x_d, w, z_d, inl, rms = get_backend(backend).fit_line(D, robust, k_sigma, max_iter,
                                                             inliers)
    return LineFit(u, x_d, w, z_d, inl, rms)


def axis_from_line(line, radius):
    dx, dz = generatrix_offsets(line.u, line.w, radius)
    return Axis(line.x_d + dx, line.z_d + dz, line.u, line.w)


@dataclass
class GeneratrixResult:
    axis: Axis            # None when invalid
    valid: bool
    reason: str
    points: np.ndarray    # (n, 3) generatrix points used (inliers), m
    rms: float            # RMS residual of the line fit, m
    vertices: RowVertices


def _fit_debiased(geom, rv, radius, params, backend, start=None):
    """Line fit of the rows `rv`, debiased on the model cylinder: (axis, line, D).

    D (n, 3) are the (debiased) generatrix points of every row of `rv`; `line.inliers`
    (n,) marks those the robust fit kept. `start`: an axis near the answer (the single
    line's, for one pipe of the joint) on which the first debiasing pass is computed,
    instead of the plain fit of the raw vertices (fewer passes to the same tolerance).
    """
    if start is None or not params.subpixel or params.debias_iterations == 0:
        D = vertex_points(geom, rv)
        line = fit_line(D, params.robust, params.outlier_sigma, backend=backend)
        axis = axis_from_line(line, radius)
        inliers = line.inliers
    else:
        axis, inliers = start, None
    if params.subpixel:
        for _ in range(params.debias_iterations):
            dt, dq, good = model_vertex_bias(geom, rv, axis, radius, params.degree, backend)
            D = vertex_points(geom, rv, rv.t - dt, rv.q - dq)
            line = fit_line(D[good], params.robust, params.outlier_sigma, backend=backend,
                            inliers=None if inliers is None else inliers[good])
            full = np.zeros(good.size, dtype=bool)
            full[np.flatnonzero(good)[line.inliers]] = True
            line.inliers = inliers = full
            previous, axis = axis, axis_from_line(line, radius)
            if np.max(np.abs(axis.as_array() - previous.as_array())) < params.debias_tolerance:
                break
    return axis, line, D


def generatrix_axis(up, geom, radius, params=GeneratrixParams(), runs=None, backend='auto'):
    """The axis of a cylinder of `radius` (m) from the phase map `up` by the generatrix route.

    One line through all rows (both pipes of the joint): `two_pipe_axis` refines it into
    the joint's reference axis once the seam is known.

    Returns a `GeneratrixResult`; `valid` False with a `reason` (never raises on the map's
    content). `backend`: a name or object of `extraction_backend.backend`.
    """
    backend = get_backend(backend)
    if runs is None:
        runs = pipe_runs(up, params.row_step, params.close_px, backend=backend)
    if runs.rows.size < params.min_rows:
        return _invalid(f'no pipe: only {runs.rows.size} rows show a lit run '
                        f'(need {params.min_rows})')
    cut = int(runs.cut.sum())
    if cut > 0.5 * runs.rows.size:
        return _invalid(f'the pipe is cut by the left or right image border in {cut} of '
                        f'{runs.rows.size} rows')
    rv, reason = row_vertices(up, geom, runs, params, backend)
    if rv is None:
        return _invalid(reason)
    if rv.rows.size < params.min_rows:
        return _invalid(f'too few valid rows: {rv.rows.size} rows gave a vertex inside the '
                        f'pipe (need {params.min_rows})', rv)
    axis, line, D = _fit_debiased(geom, rv, radius, params, backend)
    inl = line.inliers
    if inl.sum() < params.min_rows:
        return _invalid(f'too few valid rows: {int(inl.sum())} generatrix points survived '
                        f'the outlier rejection (need {params.min_rows})', rv)
    vals = axis.as_array()
    if not np.all(np.isfinite(vals)) or axis.z_o <= 0:
        return _invalid('the fitted axis is not in front of the camera', rv)
    return GeneratrixResult(axis, True, '', D[inl], line.rms, rv)


def _invalid(reason, rv=None):
    return GeneratrixResult(None, False, reason, np.zeros((0, 3)), math.nan, rv)


# -- the joint's reference axis from the two pipes -------------------------------------------

AXIS_MODELS = ('two_pipe', 'single_line')


@dataclass(frozen=True)
class AxisModelParams:
    """How the axis of a butt joint is modelled (`two_pipe_axis`).

    A real joint is two pipes whose axes are offset at the seam (high-low) and meet at an
    angle (kink). One line through the generatrix points of both sees the kink's V
    (offset L / 2 sin(kink / 2) over +-L) and the high-low's tilt (3 high_low / (4 L)),
    and how much of each it sees depends on where along the path the camera looks. The
    'two_pipe' model fits each pipe on its own side of the seam and returns the joint's
    reference axis (slvs_sim.scene's pipe frame): the bisector of the two pipe axes
    through the midpoint of their points in the seam plane.

    A row belongs to a pipe when its whole vertex window (two ends and vertex, on the
    single line's model cylinder) lies more than seam_margin beyond the gap's edge on
    that pipe's side: the gap, tack welds and the rows whose window straddles the gap
    (tilted views) enter neither fit. Each pipe is fitted and debiased as the single
    line is (`GeneratrixParams`).

    Not modelled: ovality. A pipe of radius R (1 + e cos 2 (theta - a)), e = ovality / 2,
    touches the rows' least-depth plane (outward normal n at angle phi in its
    cross-section, t = dn/dphi) at h n + h' t with h = R (1 + e cos 2 (phi - a)), so each
    pipe's axis lands R e (cos 2 (phi - a) n - 2 sin 2 (phi - a) t) from its own (first
    order; test_generatrix_two_pipe.py) and the reference axis by the mean of the two:
    up to 0.15 mm along n and 0.31 mm along t for 0.6 % ovality with both major axes
    alike, 11 / 22 um in the realistic world (major axes 86 deg apart nearly cancel).
    The lit run's width does not give it. Its edges are tangent points (the camera's
    silhouette on one side, the projector's terminator on the other), near phi +- 90 deg
    where h = R (1 - e cos 2 (phi - a)): the width sees the cos 2 part (the offset along
    n) but not the sin 2 part, which makes the twice larger offset along t. On exact maps
    at the paper's desired pose (1280 px, both pipes 0.6 % oval alike, a swept over
    0 .. 2.8 rad) the mean width changes by +-1.4 px while the two-pipe axis is off by up
    to 0.22 mm in z_o (in phase with the width) and 0.31 mm in x_o (in quadrature with
    it); in rendered images the phase stays valid up to a pixel or two short of
    tangency (modulation at grazing light), as much as the whole signal.
    """

    model: str = param('two_pipe', 'two_pipe (each pipe fitted on its side of the seam, '
                       'the reference axis their bisector) or single_line (one line '
                       'through both pipes)', choices=AXIS_MODELS)
    seam_margin: float = param(0.002, 'a row belongs to a pipe when its whole vertex '
                               'window is this far beyond the gap edge (tacks, edge '
                               'breakout)', 'm', lo=0.0, hi=0.05)
    min_rows: int = param(30, 'least generatrix rows of each pipe for the two-pipe fit '
                          '(fewer: the single line, with the reason)', lo=3, hi=1000000)
    min_span: float = param(0.01, 'least axial extent of the generatrix rows of each pipe',
                            'm', lo=0.0, hi=1.0)
    max_kink: float = param(0.05, 'largest angle between the two fitted pipe axes '
                            'believed (more: the single line, with the reason)', 'rad',
                            lo=0.0, hi=0.5)
    max_high_low: float = param(0.005, 'largest offset of the two fitted axes at the '
                                'seam plane believed', 'm', lo=0.0, hi=0.1)

    def __post_init__(self):
        check_fields(self)


@dataclass
class TwoPipeResult:
    """The joint's axis from `two_pipe_axis`.

    Attributes
    ----------
    axis : Axis
        The reference axis ('two_pipe') or the single line's axis ('single_line').
    model : str
        'two_pipe' or 'single_line'.
    reason : str
        Why the single line stands although 'two_pipe' was asked for ('' otherwise).
    pipe_axes : tuple
        (axis of the pipe at axial coordinates below the seam, axis of the other), or ()
        for the single line.
    rows_used : tuple
        (rows, rows) in each pipe's fit (inliers), or ().
    points : ndarray (n, 3)
        Generatrix points of both fits (inliers), m.
    rms : float
        RMS line-fit residual over both pipes, m.
    kink : float
        Angle between the two fitted pipe axes, rad (NaN for the single line).
    high_low : float
        Distance between the two axes' points in the seam plane, m (NaN likewise).
    """

    axis: Axis
    model: str
    reason: str = ''
    pipe_axes: tuple = ()
    rows_used: tuple = ()
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rms: float = math.nan
    kink: float = math.nan
    high_low: float = math.nan


def _take(rv, idx):
    """The rows `idx` of a RowVertices."""
    return RowVertices(rv.rows[idx], rv.centre[idx], rv.t[idx], rv.q[idx], rv.mask[idx],
                       rv.k, rv.step)


def window_axial_extent(geom, rv, axis, radius):
    """Axial coordinates (m along `axis` from its y = 0 point) spanned by each row's window.

    The window's two end samples and the vertex are intersected with the model cylinder
    of `axis`; returns (a_min, a_max), each (n,), NaN where a ray misses it.
    """
    vc = geom.v_row[rv.rows][:, None]
    half = rv.k * rv.step
    n = rv.rows.size
    cols = rv.centre[:, None] + np.column_stack([np.full(n, -half), rv.t, np.full(n, half)])
    uc = (cols - geom.cx) / geom.fx
    Z = ray_cylinder_depth(uc, vc, axis, radius)
    P = np.stack(np.broadcast_arrays(uc * Z, vc * Z, Z), axis=-1)
    a = (P - axis.point) @ axis.direction
    return np.min(a, axis=1), np.max(a, axis=1)


def bisector_axis(axis_a, axis_b, seam_point):
    """The reference axis of two pipe axes: their bisector through the seam-plane midpoint.

    The seam plane passes through `seam_point` (3,), m, normal to the bisector of the two
    directions. Returns (Axis, kink rad, high_low m): the reference axis, the angle between
    the two axes and the distance between their points in the seam plane.
    """
    da, db = axis_a.direction, axis_b.direction
    d = da + db
    d /= np.linalg.norm(d)
    S = np.asarray(seam_point, dtype=np.float64)
    X = []
    for ax, dj in ((axis_a, da), (axis_b, db)):
        P = ax.point
        X.append(P + ((S - P) @ d) / (dj @ d) * dj)
    M = 0.5 * (X[0] + X[1])
    kink = math.acos(min(1.0, float(da @ db)))
    return Axis.from_point_direction(M, d), kink, float(np.linalg.norm(X[1] - X[0]))


def two_pipe_axis(geom, gen, radius, seam_axial, seam_width, params=GeneratrixParams(),
                  model=AxisModelParams(), backend='auto'):
    """The joint's reference axis from each pipe's own generatrix fit.

    Parameters
    ----------
    geom : triangulation.RigGeometry
    gen : GeneratrixResult
        The valid single-line result (its axis locates the rows, its row vertices are
        split between the pipes).
    radius : float
        Pipe outer radius, m.
    seam_axial, seam_width : float
        The seam centre's axial coordinate along `gen.axis` (m from its y = 0 point) and
        the gap width, m (`seam.find_seam`).
    params : GeneratrixParams
        The line fit and debiasing, as for the single line.
    model : AxisModelParams

    Returns
    -------
    TwoPipeResult
        'single_line' with the reason when a pipe shows too few rows, too short a run
        or an implausible kink / high-low.
    """
    backend = get_backend(backend)
    single = TwoPipeResult(gen.axis, 'single_line', '', points=gen.points, rms=gen.rms)
    if model.model == 'single_line':
        return single
    if not (np.isfinite(seam_axial) and np.isfinite(seam_width)):
        single.reason = 'no seam position to split the pipes at'
        return single
    rv = gen.vertices
    a_lo, a_hi = window_axial_extent(geom, rv, gen.axis, radius)
    reach = 0.5 * seam_width + model.seam_margin
    sides = (np.flatnonzero(a_hi < seam_axial - reach),
             np.flatnonzero(a_lo > seam_axial + reach))
    fits = []
    for name, idx in zip(('below', 'above'), sides):
        if idx.size < model.min_rows:
            single.reason = (f'the pipe {name} the seam shows {idx.size} generatrix rows '
                             f'(need {model.min_rows})')
            return single
        span = float(np.ptp(0.5 * (a_lo[idx] + a_hi[idx])))
        if span < model.min_span:
            single.reason = (f'the pipe {name} the seam shows {span * 1e3:.1f} mm of its '
                             f'length (need {model.min_span * 1e3:.1f} mm)')
            return single
        axis, line, D = _fit_debiased(geom, _take(rv, idx), radius, params, backend,
                                      start=gen.axis)
        inl = line.inliers
        if inl.sum() < model.min_rows or not np.all(np.isfinite(axis.as_array())):
            single.reason = (f'the fit of the pipe {name} the seam kept {int(inl.sum())} '
                             f'rows (need {model.min_rows})')
            return single
        fits.append((axis, line, D[inl], rv.rows[idx][inl]))
    seam_point = gen.axis.point + seam_axial * gen.axis.direction
    ref, kink, high_low = bisector_axis(fits[0][0], fits[1][0], seam_point)
    if kink > model.max_kink or high_low > model.max_high_low:
        single.reason = (f'the two pipe fits disagree beyond belief: kink '
                         f'{math.degrees(kink):.2f} deg (max '
                         f'{math.degrees(model.max_kink):.2f}), high-low '
                         f'{high_low * 1e3:.2f} mm (max {model.max_high_low * 1e3:.2f})')
        return single
    if not np.all(np.isfinite(ref.as_array())) or ref.z_o <= 0:
        single.reason = 'the reference axis is not in front of the camera'
        return single
    n = [f[2].shape[0] for f in fits]
    rms = math.sqrt((n[0] * fits[0][1].rms ** 2 + n[1] * fits[1][1].rms ** 2) / sum(n))
    return TwoPipeResult(ref, 'two_pipe', '', (fits[0][0], fits[1][0]),
                         (fits[0][3], fits[1][3]), np.vstack([fits[0][2], fits[1][2]]),
                         rms, kink, high_low)
