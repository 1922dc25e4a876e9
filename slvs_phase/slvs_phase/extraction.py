"""Features from a phase map: the top level of axis and seam extraction.

`extract(up_map, rig, params)` runs, on one U_p map (H, W, projector columns, NaN invalid):

1. the pipe's lit run in every row (`generatrix.pipe_runs`);
2. the axis, by the generatrix route (`generatrix`, default) or by the full-surface
   cylinder fit started from it (`cylinder_fit`): one line through both pipes;
3. the seam centre along that axis (`seam`): the binary gap detector, refined to the gap's
   sub-pixel edges when the decoder's modulation map is given;
4. generatrix route, axis model 'two_pipe' (default, `generatrix.AxisModelParams`): each
   pipe fitted on its own side of the seam, the axis replaced by the joint's reference
   axis (the bisector of the two pipe axes through the midpoint of their seam-plane
   points) and the seam located again on it; the single line stands, with the reason in
   `axis_model_reason`, when a pipe shows too few rows;
5. the servo features s = [x_o, y_s, z_o, u, w] (docs/CONVENTIONS.md).

It never raises on the map's content: a map of the wrong dtype, shape or size, no pipe,
too few usable rows, a pipe cut by the image border or no seam give an invalid result
with a reason, and s is NaN. Bad parameters or rig objects raise ValueError / TypeError.
"""

from dataclasses import dataclass, field
import functools
import math
import time

import numpy as np

from slvs_phase.cylinder_fit import CylinderFitParams, fit_cylinder, surface_points
from slvs_phase.extraction_backend import backend as get_backend, BACKENDS
from slvs_phase.generatrix import (AxisModelParams, generatrix_axis, GeneratrixParams,
                                   pipe_runs, two_pipe_axis)
from slvs_phase.parameters import check_fields, param
from slvs_phase.seam import find_seam, SeamParams
from slvs_phase.triangulation import RigGeometry, undistort_phase_map

METHODS = ('generatrix', 'cylinder_fit')


@dataclass(frozen=True)
class ExtractionParams:
    """Parameters of `extract`.

    Attributes
    ----------
    radius : float
        Pipe outer radius, m.
    method : str
        'generatrix' (default) or 'cylinder_fit'.
    generatrix, cylinder, seam
        The parameters of each stage.
    axis_model : generatrix.AxisModelParams
        One line through both pipes or the two-pipe reference axis (generatrix route).
    backend : str
        'auto' (numba kernels when numba imports, default), 'numba' or 'numpy' (the
        reference implementation; same results to rounding, several times slower).
    threads : int
        Threads of the numba kernels: 1 (default) serial, n at most n, 0 numba's thread
        count (one per core). Results do not depend on it. Parallel kernels are faster
        on idle cores but wait for the process's other parallel launches (the decoder's,
        `slvs_phase.parallel.PARALLEL_LOCK`) and, on a loaded machine, for cores: then
        they can be several times slower than serial (bench/bench_features.py).
    """

    radius: float = param(0.051, 'pipe outer radius', 'm', lo=0.001, hi=2.0)
    method: str = param('generatrix', 'axis extraction: generatrix (default) or '
                        'cylinder_fit', choices=METHODS)
    generatrix: GeneratrixParams = field(default_factory=GeneratrixParams)
    cylinder: CylinderFitParams = field(default_factory=CylinderFitParams)
    seam: SeamParams = field(default_factory=SeamParams)
    axis_model: AxisModelParams = field(default_factory=AxisModelParams)
    backend: str = 'auto'
    threads: int = param(1, 'kernel threads: 1 serial (default: steady on a loaded machine), '
                         '0 all cores, n (parallel kernels share a lock with the decoder)',
                         lo=0, hi=256)

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f'extraction backend must be one of {", ".join(BACKENDS)}, '
                             f'got {self.backend!r}')
        check_fields(self)


@dataclass
class ExtractionResult:
    """Everything `extract` found. Numbers carry no meaning where the flag is False.

    Attributes
    ----------
    s : ndarray (5,)
        [x_o, y_s, z_o, u, w] (m, m, m, -, -); NaN unless `valid`.
    valid, reason : bool, str
        Features usable for servoing (axis and seam valid), else why not.
    axis : Axis or None
    axis_valid, axis_reason
    radius : float
        Radius used or fitted, m.
    fit_residual : float
        RMS residual of the axis fit, m.
    points_used : int
        Generatrix points (or surface points) in the axis fit.
    method : str
    generatrix_points : ndarray (n, 3)
        The generatrix points used, m (for display).
    seam_point : ndarray (3,)
        Seam centre S, m.
    seam_width : float
        Gap width, m.
    seam_valid, seam_reason, seam_points_used
    seam_method : str
        'edges' (sub-pixel gap edges in the modulation map) or 'binary' (the centroid of
        the invalid band; no modulation map, or the edges failed).
    seam_fallback_reason : str
        Why 'binary' although a modulation map was given ('' otherwise).
    seam_binary_point : ndarray (3,)
        The binary detector's seam centre, m (the same as `seam_point` for 'binary').
    timings : dict
        Stage durations, s.
    axis_model : str
        'two_pipe' (the reference axis of the two pipe fits) or 'single_line'.
    axis_model_reason : str
        Why 'single_line' although 'two_pipe' was asked for ('' otherwise).
    pipe_axes : tuple
        The two pipes' own axes (below, above the seam along the axis), or ().
    kink, high_low : float
        Angle between the two pipe axes, rad, and their offset at the seam plane, m
        (NaN for 'single_line').
    """

    s: np.ndarray
    valid: bool
    reason: str
    axis: object = None
    axis_valid: bool = False
    axis_reason: str = ''
    radius: float = math.nan
    fit_residual: float = math.nan
    points_used: int = 0
    method: str = ''
    generatrix_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    seam_point: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    seam_width: float = math.nan
    seam_valid: bool = False
    seam_reason: str = ''
    seam_points_used: int = 0
    timings: dict = field(default_factory=dict)
    seam_method: str = ''
    seam_fallback_reason: str = ''
    seam_binary_point: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    axis_model: str = ''
    axis_model_reason: str = ''
    pipe_axes: tuple = ()
    kink: float = math.nan
    high_low: float = math.nan


def _invalid(reason, method, radius, **kw):
    return ExtractionResult(np.full(5, np.nan), False, reason, axis_reason=reason,
                            seam_reason=kw.pop('seam_reason', 'no axis'), method=method,
                            radius=radius, **kw)


class _RigKey:
    """A rig made hashable by every calibration value the geometry and extraction read."""

    def __init__(self, rig):
        self.rig = rig
        cam, proj = rig.camera, rig.projector
        self.key = tuple((i.width, i.height, i.fx, i.fy, i.cx, i.cy, tuple(np.ravel(i.dist)))
                         for i in (cam, proj)) + (tuple(np.ravel(rig.p_T_c)),)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _RigKey) and self.key == other.key


@functools.lru_cache(maxsize=8)
def _cached_geometry(key):
    return RigGeometry(key.rig)


def rig_geometry(rig):
    """The `RigGeometry` of `rig`, cached by its calibration values (the last 8 rigs).

    Raises
    ------
    ValueError
        The rig's sizes or intrinsics are out of range (checked before any allocation;
        `triangulation.check_intrinsics`) or it cannot triangulate.
    """
    return _cached_geometry(_RigKey(rig))


def extract(up_map, rig, params=ExtractionParams(), modulation=None):
    """Axis, seam and servo features from a U_p phase map.

    Parameters
    ----------
    up_map : ndarray (H, W) float32 or float64
        Projector column per camera pixel (px), NaN where invalid; (H, W) must be the
        rig camera's size.
    rig : slvs_phase.calibration.Rig
    params : ExtractionParams
    modulation : ndarray (H, W) float, callable or None
        The decoder's modulation map B' (DN, `decode(...).modulation`) of the same frames:
        the seam is then the mean of the gap's two edges located to sub-pixel precision
        (`seam.edge_seam`). A callable is called once, without arguments, when the seam
        step needs the map (after the axis), and returns the map or None: a node can wait
        for the map's message meanwhile. None, or a map that does not fit (dtype, shape),
        gives the binary seam with the reason in `seam_fallback_reason`.

    Returns
    -------
    ExtractionResult
    """
    if not isinstance(params, ExtractionParams):
        raise TypeError(f'params must be an ExtractionParams, got {type(params).__name__}')
    be = get_backend(params.backend)  # ValueError when 'numba' is asked for but cannot import
    with be.threads(params.threads):
        return _extract(up_map, rig, params, be, modulation)


def _modulation_map(modulation, shape, camera):
    """(map or None, reason): the modulation on the map's pinhole grid, or why not."""
    if callable(modulation):
        modulation = modulation()
    if modulation is None:
        return None, 'no modulation map'
    if not isinstance(modulation, np.ndarray) or modulation.dtype.kind != 'f':
        what = modulation.dtype if isinstance(modulation, np.ndarray) \
            else type(modulation).__name__
        return None, f'the modulation map must be a float array (32FC1), got {what}'
    if modulation.shape != shape:
        return None, (f'the modulation map is of shape {modulation.shape} but the phase '
                      f'map {shape}')
    if camera.has_distortion:
        modulation = undistort_phase_map(modulation, camera)
    return modulation, ''


def _extract(up_map, rig, params, backend, modulation=None):
    geom = rig_geometry(rig)
    method, radius = params.method, params.radius
    t0 = time.perf_counter()
    up = up_map
    if not isinstance(up, np.ndarray) or up.dtype.kind != 'f':
        what = up.dtype if isinstance(up, np.ndarray) else type(up).__name__
        return _invalid(f'the phase map must be a float array (32FC1), got {what}',
                        method, radius)
    if up.shape != (geom.height, geom.width):
        size = f'{up.shape[1]} x {up.shape[0]}' if up.ndim == 2 else f'of shape {up.shape}'
        return _invalid(f'the phase map is {size} but the camera calibration is '
                        f'{geom.width} x {geom.height}', method, radius)
    if rig.camera.has_distortion:
        up = undistort_phase_map(up, rig.camera)
    up = np.ascontiguousarray(up)   # no copy when it is (the kernels are built for C order)
    gp = params.generatrix
    runs = pipe_runs(up, gp.row_step, gp.close_px, backend=backend)
    timings = {'runs': time.perf_counter() - t0}
    gen = generatrix_axis(up, geom, radius, gp, runs=runs, backend=backend)
    timings['generatrix'] = time.perf_counter() - t0 - timings['runs']
    if not gen.valid:
        return _invalid(gen.reason, method, radius, timings=timings)
    axis, rms, used, r_used = gen.axis, gen.rms, int(gen.points.shape[0]), radius
    if method == 'cylinder_fit':
        t1 = time.perf_counter()
        P = surface_points(up, geom, runs, params.cylinder)
        fit = fit_cylinder(P, gen.axis, radius, params.cylinder, backend)
        timings['cylinder_fit'] = time.perf_counter() - t1
        if not fit.valid:
            return _invalid(fit.reason, method, radius, timings=timings,
                            generatrix_points=gen.points)
        axis, rms, used, r_used = fit.axis, fit.rms, fit.points_used, fit.radius
    t2 = time.perf_counter()
    keep = ~runs.cut
    half = float(np.median(0.5 * (runs.right[keep] - runs.left[keep])))
    mod, mod_reason = None, ''
    if modulation is not None and params.seam.subpixel:
        mod, mod_reason = _modulation_map(modulation, up_map.shape, rig.camera)
        timings['seam_modulation_wait'] = time.perf_counter() - t2
    t3 = time.perf_counter()
    seam = find_seam(up, geom, axis, r_used, half, params.seam, backend, modulation=mod)
    timings['seam'] = time.perf_counter() - t3
    points = gen.points
    model = 'single_line'
    model_reason = ('' if params.axis_model.model == 'single_line'
                    else 'the cylinder_fit route fits one cylinder' if method == 'cylinder_fit'
                    else f'no seam to split the pipes at: {seam.reason}')
    tp = None
    if seam.valid and method == 'generatrix' and params.axis_model.model == 'two_pipe':
        t4 = time.perf_counter()
        tp = two_pipe_axis(geom, gen, radius, seam.axial, seam.width, gp, params.axis_model,
                           backend)
        model_reason = tp.reason
        timings['two_pipe'] = time.perf_counter() - t4
        if tp.model == 'two_pipe':
            # again on the reference axis: the seam pixels' axial coordinates are taken on
            # the axis's model cylinder (a seam point from the single line is off by its
            # tilt: 30 .. 160 um on exact maps of a 0.3 deg kink / 0.3 mm high-low joint)
            seam2 = find_seam(up, geom, tp.axis, radius, half, params.seam, backend,
                              modulation=mod)
            moved = (float((seam2.point - seam.point) @ tp.axis.direction) if seam2.valid
                     else math.nan)
            if not seam2.valid:
                model_reason = f'no seam on the two-pipe reference axis: {seam2.reason}'
                tp.model = 'single_line'
            elif not abs(moved) <= max(0.5 * seam.width, 0.001):
                # another band than the one the pipes were split at
                model_reason = (f'the seam on the two-pipe reference axis is '
                                f'{moved * 1e3:+.2f} mm from the one the pipes were split '
                                f'at (more than half the {seam.width * 1e3:.2f} mm gap '
                                f'or 1 mm)')
                tp.model = 'single_line'
            else:
                seam = seam2
        if tp.model == 'two_pipe':
            model, axis, rms, points = 'two_pipe', tp.axis, tp.rms, tp.points
            used = int(points.shape[0])
        timings['reseam'] = time.perf_counter() - t4 - timings['two_pipe']
    timings['total'] = time.perf_counter() - t0
    res = ExtractionResult(np.full(5, np.nan), False, '', axis, True, '', r_used, rms, used,
                           method, points, seam.point, seam.width, seam.valid,
                           seam.reason, seam.points_used, timings,
                           seam.method if seam.valid else '',
                           (seam.fallback_reason or mod_reason) if seam.valid else '')
    res.axis_model, res.axis_model_reason = model, model_reason
    if model == 'two_pipe':
        res.pipe_axes, res.kink, res.high_low = tp.pipe_axes, tp.kink, tp.high_low
    if seam.valid:
        res.seam_binary_point = axis.point + seam.binary_axial * axis.direction
    if seam.valid:
        res.s = np.array([axis.x_o, seam.point[1], axis.z_o, axis.u, axis.w])
        res.valid = True
    else:
        res.reason = f'seam: {seam.reason}'
    return res
