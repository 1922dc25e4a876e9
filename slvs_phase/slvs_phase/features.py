"""The visual servo feature vector s = [x_o, y_s, z_o, u, w]: its one definition.

All quantities are in the camera optical frame (REP 103: z forward, x right, y down), SI
units. The pipe axis is the line (x_o + u y, y, z_o + w y): (x_o, 0, z_o) is its point on
the plane y = 0 (m) and (u, 1, w) its direction (dimensionless). y_s is the camera y of the
seam centre S, the axis point in the middle of the groove gap (m). See docs/CONVENTIONS.md.

The pipe frame (`c_T_pipe`, the pipe in the camera) has its origin at the seam centre and
its z axis along the pipe axis. The features see only that line and point, not the
rotation of the pipe about its own axis, so `pose_from_features` takes that roll as an
argument, with one convention (see there).

Arrays: a feature vector is a float64 array of shape (5,) in the order of `FEATURE_NAMES`;
an error e = s - s* has the same layout and units [m, m, m, 1, 1].
"""

import math

import numpy as np

#: Order of the feature vector.
FEATURE_NAMES = ('x_o', 'y_s', 'z_o', 'u', 'w')
#: Units of each feature, for labels and messages.
FEATURE_UNITS = ('m', 'm', 'm', '1', '1')
#: Index slices: the three positions and the two direction components.
POSITIONS = slice(0, 3)
DIRECTIONS = slice(3, 5)


def as_features(s, what='features'):
    """`s` as a finite float64 array of shape (5,); ValueError naming `what` otherwise."""
    try:
        a = np.asarray(s, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f'{what}: expected 5 numbers [x_o, y_s, z_o, u, w], got {s!r}') from exc
    if a.shape != (5,):
        raise ValueError(f'{what} must be 5 finite numbers [x_o, y_s, z_o, u, w], got shape '
                         f'{a.shape}')
    if not np.all(np.isfinite(a)):
        raise ValueError(f'{what}: all five features must be finite, got {a.tolist()}')
    return a


def features_from_point_direction(P, d):
    """Features (5,) of the axis line through the seam centre P (3,), m, along d (3,).

    u = d_x / d_y, w = d_z / d_y, x_o = P_x - u P_y, z_o = P_z - w P_y, y_s = P_y.

    Raises
    ------
    ValueError
        If the axis is (nearly) perpendicular to the camera y axis (|d_y| < 1e-9 |d|),
        where u and w are undefined.
    """
    P = np.asarray(P, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    if not abs(d[1]) >= 1e-9 * max(float(np.linalg.norm(d)), 1e-300):
        raise ValueError('the pipe axis is perpendicular to the camera y axis: the features '
                         'u = d_x / d_y and w = d_z / d_y are undefined')
    u = d[0] / d[1]
    w = d[2] / d[1]
    return np.array([P[0] - u * P[1], P[1], P[2] - w * P[1], u, w])


def features_from_pose(c_T_pipe):
    """The features s = [x_o, y_s, z_o, u, w] of a pipe whose frame is `c_T_pipe`.

    Parameters
    ----------
    c_T_pipe : (4, 4) array_like
        Pose of the pipe frame (origin at the seam centre on the axis, z along the axis) in
        the camera optical frame, m.

    Returns
    -------
    (5,) ndarray
        `features_from_point_direction(c_T_pipe[:3, 3], c_T_pipe[:3, 2])`.

    Raises
    ------
    ValueError
        If the pose is not a finite 4 x 4 matrix, or the axis is (nearly) perpendicular
        to the camera y axis, where u and w are undefined.
    """
    T = np.asarray(c_T_pipe, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f'c_T_pipe must be a finite 4 x 4 pose, got shape {T.shape}')
    return features_from_point_direction(T[:3, 3], T[:3, 2])


def axis_direction(s):
    """Unit direction (3,) of the axis, (u, 1, w) / |(u, 1, w)| (pointing towards +y)."""
    s = np.asarray(s, dtype=np.float64)
    return np.array([s[3], 1.0, s[4]]) / math.sqrt(s[3] * s[3] + 1.0 + s[4] * s[4])


def seam_point(s):
    """The seam centre S = (x_o + u y_s, y_s, z_o + w y_s) in the camera frame, m, (3,)."""
    s = np.asarray(s, dtype=np.float64)
    return np.array([s[0] + s[3] * s[1], s[1], s[2] + s[4] * s[1]])


def pose_from_features(s, roll=0.0):
    """A pipe pose c_T_pipe whose features are `s` (an inverse of `features_from_pose`).

    Roll convention (the one of the project): the pipe z axis is `axis_direction(s)`
    (along (u, 1, w), down the image) and the origin is `seam_point(s)`. At roll 0 the
    pipe x axis is the perpendicular from the axis towards the camera centre (so the pipe
    +x side faces the camera); `roll` (rad) turns the frame about its own z axis,
    x = cos(roll) x0 + sin(roll) y0 with y0 = z x x0. The simulator places its camera with
    this convention (`initial_roll`), so it fixes where the robot stands for given features.

    Returns
    -------
    (4, 4) ndarray
        c_T_pipe, m.

    Raises
    ------
    ValueError
        Wrong shape or non-finite values, or the camera centre on the axis line (where the
        direction towards it is undefined).
    """
    s = as_features(s)
    if not math.isfinite(roll):
        raise ValueError(f'roll must be a finite angle (rad), got {roll!r}')
    d = axis_direction(s)
    S = seam_point(s)
    to_cam = -S - np.dot(-S, d) * d
    n = np.linalg.norm(to_cam)
    if n < 1e-9:
        raise ValueError('the camera centre lies on the pipe axis for these features: the '
                         'roll reference (towards the camera) is undefined')
    x0 = to_cam / n
    y0 = np.cross(d, x0)
    c, sn = math.cos(roll), math.sin(roll)
    T = np.eye(4)
    T[:3, 0] = c * x0 + sn * y0
    T[:3, 1] = -sn * x0 + c * y0
    T[:3, 2] = d
    T[:3, 3] = S
    return T


def feature_error(s, s_star):
    """The error e = s - s* (5,), units [m, m, m, 1, 1]."""
    return as_features(s, 'current features') - as_features(s_star, 'desired features')


def position_error(s, s_star):
    """max(|e_x|, |e_y|, |e_z|) over the three position features, m."""
    e = np.asarray(s, dtype=np.float64) - np.asarray(s_star, dtype=np.float64)
    return float(np.max(np.abs(e[POSITIONS])))


def angle_error(s, s_star):
    """Angle between the current and the desired axis directions, rad, in [0, pi]."""
    a = axis_direction(s)
    b = axis_direction(s_star)
    # atan2 of |a x b| and a . b stays accurate for tiny angles, unlike acos.
    return float(math.atan2(np.linalg.norm(np.cross(a, b)), float(np.dot(a, b))))
