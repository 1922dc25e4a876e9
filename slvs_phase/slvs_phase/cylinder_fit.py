"""Full-surface cylinder fit: the axis from all triangulated points of the pipe's lit face.

Gauss-Newton with iteratively reweighted (Huber) residuals r_i = dist(P_i, axis) - R over
a subsample of the triangulated pixels in the central part of each row's lit run (the
grazing edges are left out), started from the generatrix estimate. Parameters are the
features (x_o, z_o, u, w) themselves, optionally the radius. Points are camera-frame
metres, (n, 3) float64.
"""

from dataclasses import dataclass
import math

import numpy as np

from slvs_phase.cylinder import Axis
from slvs_phase.extraction_backend import backend as get_backend


@dataclass(frozen=True)
class CylinderFitParams:
    """Parameters of the cylinder fit.

    Attributes
    ----------
    max_points : int
        Points kept after subsampling (rows and columns by the same step).
    band : float
        Use pixels within this fraction of the lit run's half-width from its centre.
    max_iterations : int
        Gauss-Newton iterations at most.
    huber_sigma : float
        Huber threshold, robust sigmas (1.4826 MAD of the residuals).
    fit_radius : bool
        Also fit the radius (default: the known pipe radius is held fixed).
    min_points : int
        Least number of points for a valid fit.
    """

    max_points: int = 20000
    band: float = 0.8
    max_iterations: int = 15
    huber_sigma: float = 2.0
    fit_radius: bool = False
    min_points: int = 200

    def __post_init__(self):
        if not (isinstance(self.max_points, (int, np.integer)) and self.max_points >= 10):
            raise ValueError(f'cylinder fit max_points must be an integer >= 10, '
                             f'got {self.max_points!r}')
        if not (0.05 <= self.band <= 1.0):
            raise ValueError(f'cylinder fit band must be in [0.05, 1], got {self.band!r}')
        if not (isinstance(self.max_iterations, (int, np.integer)) and self.max_iterations >= 1):
            raise ValueError('cylinder fit max_iterations must be a positive integer')
        if not (self.huber_sigma > 0):
            raise ValueError('cylinder fit huber_sigma must be positive')


def surface_points(up, geom, runs, params):
    """Triangulated points (n, 3) from the central band of the lit runs, subsampled."""
    keep = ~runs.cut
    rows, left, right = runs.rows[keep], runs.left[keep], runs.right[keep]
    if rows.size == 0:
        return np.zeros((0, 3))
    c = 0.5 * (left + right)
    h = params.band * 0.5 * (right - left)
    area = float(np.sum(2 * h + 1))
    step = max(1, int(math.ceil(math.sqrt(area / params.max_points))))
    rows_s = rows[::step]
    c, h = c[::step], h[::step]
    hmax = int(math.ceil(h.max()))
    offs = np.arange(-hmax, hmax + 1, step)
    cols = np.round(c[:, None] + offs[None, :]).astype(np.intp)
    inside = (np.abs(offs)[None, :] <= h[:, None]) & (cols >= 0) & (cols < geom.width)
    r_idx = np.broadcast_to(rows_s[:, None], cols.shape)[inside]
    c_idx = cols[inside]
    upv = up[r_idx, c_idx].astype(np.float64)
    ok = np.isfinite(upv)
    P = geom.points(upv[ok], c_idx[ok], r_idx[ok])
    return P[np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0)]


@dataclass
class CylinderFitResult:
    axis: Axis
    radius: float
    valid: bool
    reason: str
    rms: float            # RMS radial residual of the inliers (|r| <= huber threshold), m
    points_used: int
    iterations: int


def _huber_threshold(r, huber_sigma):
    """Huber threshold (m): huber_sigma robust sigmas (1.4826 MAD) of the residuals r."""
    med = np.median(r)
    return huber_sigma * max(1.4826 * np.median(np.abs(r - med)), 1e-7)


def _normal_equations(P, p, radius, with_radius, huber_sigma, be):
    """Huber-weighted normal equations (H, g) at parameters p (backend `be`)."""
    R = p[4] if with_radius else radius
    r = be.cylinder_residuals(P, p[0], p[1], p[2], p[3], R)
    k = _huber_threshold(r, huber_sigma)
    return be.cylinder_normal_equations(P, p[0], p[1], p[2], p[3], R, k, with_radius)


def fit_cylinder(P, init, radius, params=CylinderFitParams(), backend='auto'):
    """Robust Gauss-Newton fit of a cylinder to points P (n, 3) from the axis `init`.

    Returns a `CylinderFitResult` (`valid` False with a reason when it cannot fit).
    `backend`: a name or object of `extraction_backend.backend` (the numba kernels sum
    the normal equations in one pass over the points; same result to rounding).
    """
    be = get_backend(backend)
    P = np.ascontiguousarray(P, dtype=np.float64)
    if P.shape[0] < params.min_points:
        return CylinderFitResult(None, radius, False, f'too few surface points for the '
                                 f'cylinder fit: {P.shape[0]} (need {params.min_points})',
                                 math.nan, int(P.shape[0]), 0)
    p = np.append(init.as_array(), radius) if params.fit_radius else init.as_array()
    it = 0
    for it in range(1, params.max_iterations + 1):
        H, g = _normal_equations(P, p, radius, params.fit_radius, params.huber_sigma, be)
        H[np.diag_indices_from(H)] *= 1.0 + 1e-9
        step = np.linalg.solve(H, -g)
        p = p + step
        if np.max(np.abs(step[:2])) < 1e-10 and np.max(np.abs(step[2:4])) < 1e-10:
            break
    r = be.cylinder_residuals(P, p[0], p[1], p[2], p[3], p[4] if params.fit_radius else radius)
    inl = np.abs(r) <= params.huber_sigma * max(1.4826 * np.median(np.abs(r)), 1e-7)
    axis = Axis.from_array(p)
    if not np.all(np.isfinite(p)) or axis.z_o <= 0:
        return CylinderFitResult(None, radius, False, 'the cylinder fit diverged',
                                 math.nan, int(P.shape[0]), it)
    return CylinderFitResult(axis, float(p[4]) if params.fit_radius else radius, True, '',
                             float(np.sqrt(np.mean(r[inl] ** 2))), int(P.shape[0]), it)
