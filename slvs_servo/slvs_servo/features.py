"""The visual servo feature vector s = [x_o, y_s, z_o, u, w] and its error measures.

All quantities are in the camera optical frame (REP 103: z forward, x right, y down), SI
units. The pipe axis is the line (x_o + u y, y, z_o + w y): (x_o, 0, z_o) is its point on
the plane y = 0 (m) and (u, 1, w) its direction (dimensionless). y_s is the camera y of the
seam centre S, the axis point in the middle of the groove gap (m). See docs/CONVENTIONS.md.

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
        raise ValueError(f'{what}: expected shape (5,) [x_o, y_s, z_o, u, w], got shape '
                         f'{a.shape}')
    if not np.all(np.isfinite(a)):
        raise ValueError(f'{what}: all five features must be finite, got {a.tolist()}')
    return a


def features_from_pose(c_T_pipe):
    """Ground-truth features of a pipe whose frame is `c_T_pipe` in the camera frame.

    Parameters
    ----------
    c_T_pipe : (4, 4) array_like
        Pose of the pipe frame (origin at the seam centre on the axis, z along the axis) in
        the camera optical frame, m.

    Returns
    -------
    (5,) ndarray
        s = [x_o, y_s, z_o, u, w]: P = c_T_pipe[:3, 3], d = c_T_pipe[:3, 2];
        u = d_x / d_y, w = d_z / d_y, x_o = P_x - u P_y, z_o = P_z - w P_y, y_s = P_y.

    Raises
    ------
    ValueError
        If the pose is not a finite 4 x 4 matrix, or the axis is (nearly) perpendicular
        to the camera y axis, where u and w are undefined.
    """
    T = np.asarray(c_T_pipe, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f'c_T_pipe must be a finite 4 x 4 pose, got shape {T.shape}')
    P = T[:3, 3]
    d = T[:3, 2]
    if abs(d[1]) < 1e-9 * max(np.linalg.norm(d), 1e-300):
        raise ValueError('the pipe axis is perpendicular to the camera y axis: the features '
                         'u = d_x / d_y and w = d_z / d_y are undefined')
    u = d[0] / d[1]
    w = d[2] / d[1]
    return np.array([P[0] - u * P[1], P[1], P[2] - w * P[1], u, w])


def axis_direction(s):
    """Unit direction (3,) of the axis, (u, 1, w) / |(u, 1, w)| (pointing towards +y)."""
    s = np.asarray(s, dtype=np.float64)
    d = np.array([s[3], 1.0, s[4]])
    return d / np.linalg.norm(d)


def seam_point(s):
    """The seam centre S = (x_o + u y_s, y_s, z_o + w y_s) in the camera frame, m, (3,)."""
    s = np.asarray(s, dtype=np.float64)
    return np.array([s[0] + s[3] * s[1], s[1], s[2] + s[4] * s[1]])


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


def pose_from_features(s, roll=0.0):
    """A pipe pose c_T_pipe whose features are `s` (inverse of `features_from_pose`).

    The features fix the axis line and the seam point but not the rotation of the pipe
    about its own axis; `roll` (rad) picks it: at roll 0 the pipe x axis is the component
    of the camera x axis perpendicular to the axis (or of camera z when they are nearly
    parallel), rotated by `roll` about the pipe z axis.

    Returns
    -------
    (4, 4) ndarray
        c_T_pipe with origin at the seam centre and z axis along (u, 1, w) / |(u, 1, w)|.
    """
    s = as_features(s)
    z = axis_direction(s)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = ref - np.dot(ref, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, sn = math.cos(roll), math.sin(roll)
    x, y = c * x + sn * y, -sn * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    T[:3, 3] = seam_point(s)
    return T
