"""Interaction matrix of the pipe features s = [x_o, y_s, z_o, u, w] (derivation below).

The camera moves with the twist v_c = (v, omega) (m/s, rad/s), both expressed in the camera
optical frame (the Twist on `cmd_vel`). A point X fixed in the world then moves in the
camera frame as dX/dt = -v - omega x X, and a direction d fixed in the world as
dd/dt = -omega x d. The features change as ds/dt = L(s) v_c with the 5 x 6 matrix L below;
docs/interaction_matrix.md has the derivation step by step (the paper's Eqs. 12-13 and 30
carry typos, so L here is derived from the feature definition and checked against a
finite-difference Jacobian in test_interaction_matrix.py).

Writing S = (S_x, y_s, S_z) = (x_o + u y_s, y_s, z_o + w y_s) for the seam centre:

    row x_o: [-1,  u,  0,   -u z_o,     -z_o,    u x_o    ]
    row y_s: [ 0, -1,  0,    S_z,        0,     -S_x      ]
    row z_o: [ 0,  w, -1,   -w z_o,      x_o,    w x_o    ]
    row u:   [ 0,  0,  0,   -u w,       -w,      1 + u^2  ]
    row w:   [ 0,  0,  0,   -(1 + w^2),  u,      u w      ]

The translation block has rank 3 and the rotation block of rows u, w rank 2 for every
finite (u, w) (its rows' cross product has y component -(1 + u^2 + w^2)), so L has rank 5;
its one-dimensional kernel is the rotation about the pipe axis (the path parameter),
v_c = (-omega x S, omega) with omega parallel to (u, 1, w). Numerically L degrades when
the axis turns across the image (d_y -> 0, u and w grow without bound): that and a seam
behind the camera are refused with the named errors below.
"""

import math

import numpy as np
from slvs_phase.features import as_features


class DegenerateFeaturesError(ValueError):
    """The features describe a configuration where the interaction matrix is unusable."""


class AxisAcrossImageError(DegenerateFeaturesError):
    """The axis is (nearly) perpendicular to the camera y axis: d_y -> 0, u and w blow up."""


class SeamBehindCameraError(DegenerateFeaturesError):
    """The seam centre is not in front of the camera (depth S_z below the minimum)."""


class RankDeficientError(DegenerateFeaturesError):
    """The matrix to invert is numerically rank deficient (condition number too large)."""


#: Smallest accepted d_y / |d| (the cosine of the angle between the axis and camera y):
#: 0.1 accepts axes up to 84 deg from the image columns.
MIN_AXIS_COS_Y = 0.1
#: Smallest accepted seam depth S_z, m.
MIN_SEAM_DEPTH = 0.01
#: Largest accepted condition number of L (ratio of largest to smallest singular value).
MAX_CONDITION = 1e6


def check_features(s, min_axis_cos_y=MIN_AXIS_COS_Y, min_seam_depth=MIN_SEAM_DEPTH,
                   what='features'):
    """Validate `s` for servoing; returns it as a (5,) float64 array.

    Raises
    ------
    ValueError
        If `s` is not 5 finite numbers.
    AxisAcrossImageError
        If d_y / |d| = 1 / sqrt(1 + u^2 + w^2) < `min_axis_cos_y`.
    SeamBehindCameraError
        If the seam depth S_z = z_o + w y_s < `min_seam_depth` (m).
    """
    s = as_features(s, what)
    x_o, y_s, z_o, u, w = s
    cos_y = 1.0 / math.sqrt(1.0 + u * u + w * w)
    if cos_y < min_axis_cos_y:
        raise AxisAcrossImageError(
            f'{what}: the pipe axis is {math.degrees(math.acos(cos_y)):.1f} deg from the '
            f'camera y axis (u = {u:.3g}, w = {w:.3g}); the features need it to run along '
            f'the image columns (d_y / |d| >= {min_axis_cos_y})')
    depth = z_o + w * y_s
    if depth < min_seam_depth:
        raise SeamBehindCameraError(
            f'{what}: the seam centre is at depth {depth:.4g} m, not in front of the camera '
            f'(minimum {min_seam_depth} m)')
    return s


def interaction_matrix(s, min_axis_cos_y=MIN_AXIS_COS_Y, min_seam_depth=MIN_SEAM_DEPTH):
    """The 5 x 6 interaction matrix L(s), ds/dt = L [v; omega] (camera frame, SI).

    Parameters
    ----------
    s : (5,) array_like
        Features [x_o, y_s, z_o, u, w] (m, m, m, 1, 1).
    min_axis_cos_y, min_seam_depth : float
        Guards, see `check_features`.

    Returns
    -------
    (5, 6) ndarray
        Columns v_x, v_y, v_z (m/s), omega_x, omega_y, omega_z (rad/s); rows as `s`.

    Raises
    ------
    ValueError, AxisAcrossImageError, SeamBehindCameraError
        See `check_features`.
    """
    x_o, y_s, z_o, u, w = check_features(s, min_axis_cos_y, min_seam_depth)
    S_x = x_o + u * y_s
    S_z = z_o + w * y_s
    return np.array([
        [-1.0, u, 0.0, -u * z_o, -z_o, u * x_o],
        [0.0, -1.0, 0.0, S_z, 0.0, -S_x],
        [0.0, w, -1.0, -w * z_o, x_o, w * x_o],
        [0.0, 0.0, 0.0, -u * w, -w, 1.0 + u * u],
        [0.0, 0.0, 0.0, -(1.0 + w * w), u, u * w],
    ])


def pseudo_inverse(L, max_condition=MAX_CONDITION):
    """Moore-Penrose pseudo-inverse of a full-row-rank matrix, with a rank check.

    For the 5 x 6 L this is the minimum-norm solution: it never commands the rotation
    about the pipe axis, which the features do not see.

    Parameters
    ----------
    L : (m, n) array_like, m <= n
    max_condition : float
        Largest accepted ratio of the largest to the smallest of the m singular values.

    Returns
    -------
    (n, m) ndarray

    Raises
    ------
    RankDeficientError
        If the condition number exceeds `max_condition` (or a singular value is 0).
    """
    L = np.asarray(L, dtype=np.float64)
    if L.ndim != 2 or L.shape[0] > L.shape[1] or not np.all(np.isfinite(L)):
        raise ValueError(f'pseudo_inverse needs a finite m x n matrix with m <= n, got shape '
                         f'{L.shape}')
    U, sv, Vt = np.linalg.svd(L, full_matrices=False)
    if sv[-1] <= 0.0 or sv[0] / sv[-1] > max_condition:
        cond = math.inf if sv[-1] <= 0.0 else sv[0] / sv[-1]
        raise RankDeficientError(f'the interaction matrix is numerically rank deficient '
                                 f'(condition number {cond:.3g} > {max_condition:.3g})')
    return (Vt.T / sv) @ U.T
