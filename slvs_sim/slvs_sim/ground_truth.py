"""Exact servo features and torch errors from a known camera-pipe pose.

Features s = [x_o, y_s, z_o, u, w] (docs/CONVENTIONS.md), camera optical frame: the pipe
axis is the line (x_o + u y, y, z_o + w y), the seam centre S = c_T_pipe[:3, 3] has camera
y = y_s. Poses are 4 x 4 homogeneous matrices, `c_T_pipe` the pipe frame in the camera.
"""

import numpy as np


def _check_pose(T, what):
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) \
            or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise ValueError(f'{what} must be a finite 4 x 4 rigid transform')
    return T


def features(c_T_pipe):
    """The true features s = [x_o, y_s, z_o, u, w] (m, m, m, -, -) of a camera-pipe pose.

    Raises
    ------
    ValueError
        When the pipe axis is (nearly) perpendicular to the camera y axis, where u and w
        are undefined.
    """
    T = _check_pose(c_T_pipe, 'c_T_pipe')
    P, d = T[:3, 3], T[:3, 2]
    if abs(d[1]) < 1e-9:
        raise ValueError('the pipe axis is perpendicular to the camera y axis: the features '
                         'u = d_x / d_y and w = d_z / d_y are undefined')
    u, w = d[0] / d[1], d[2] / d[1]
    return np.array([P[0] - u * P[1], P[1], P[2] - w * P[1], u, w])


def camera_pose_for_features(s, roll=0.0):
    """A pose c_T_pipe whose features are `s`, with a free roll about the pipe axis.

    The pipe z axis points along (u, 1, w) (down the image). At roll 0 the pipe x axis is
    the perpendicular from the seam centre towards the camera centre; `roll` (rad) turns the
    pipe frame about its own z axis.

    Raises
    ------
    ValueError
        Wrong shape or non-finite values, or the camera centre on the axis line.
    """
    s = np.asarray(s, dtype=np.float64).reshape(-1)
    if s.shape != (5,) or not np.all(np.isfinite(s)) or not np.isfinite(roll):
        raise ValueError(f'features must be 5 finite numbers [x_o, y_s, z_o, u, w], got {s}')
    x_o, y_s, z_o, u, w = s
    d = np.array([u, 1.0, w]) / np.sqrt(u * u + 1.0 + w * w)
    S = np.array([x_o + u * y_s, y_s, z_o + w * y_s])
    to_cam = -S - np.dot(-S, d) * d
    n = np.linalg.norm(to_cam)
    if n < 1e-9:
        raise ValueError('the camera centre lies on the pipe axis for these features')
    x0 = to_cam / n
    y0 = np.cross(d, x0)
    c, sn = np.cos(roll), np.sin(roll)
    T = np.eye(4)
    T[:3, 0] = c * x0 + sn * y0
    T[:3, 1] = -sn * x0 + c * y0
    T[:3, 2] = d
    T[:3, 3] = S
    return T


def _line_distance(p1, d1, p2, d2):
    """Closest distance of two lines (points p, directions d), m."""
    n = np.cross(d1, d2)
    nn = np.linalg.norm(n)
    dp = p2 - p1
    if nn < 1e-12:
        return float(np.linalg.norm(np.cross(dp, d1)) / np.linalg.norm(d1))
    return float(abs(np.dot(dp, n)) / nn)


def torch_errors(c_T_pipe, rig):
    """The paper's torch error measures at a camera-pipe pose.

    Parameters
    ----------
    c_T_pipe : ndarray, shape (4, 4)
        Pipe frame in the camera optical frame.
    rig : slvs_phase.calibration.Rig
        Supplies the hand-eye e_T_c and the torch TCP e_T_t.

    Returns
    -------
    distance_m : float
        Closest distance between the torch axis (the TCP z axis line) and the pipe axis, m.
    angle_rad : float
        Angle between the two lines in [0, pi / 2], rad; desired pi / 2 (the angle error
        is |angle - pi / 2|).
    """
    T = _check_pose(c_T_pipe, 'c_T_pipe')
    c_T_t = np.linalg.inv(rig.e_T_c) @ rig.e_T_t
    pt, dt = c_T_t[:3, 3], c_T_t[:3, 2]
    pp, dp = T[:3, 3], T[:3, 2]
    cosang = min(1.0, abs(float(np.dot(dt, dp))) / (np.linalg.norm(dt) * np.linalg.norm(dp)))
    return _line_distance(pt, dt, pp, dp), float(np.arccos(cosang))


def world_camera_pose(w_T_pipe, c_T_pipe):
    """The camera pose in the world, w_T_c = w_T_pipe inv(c_T_pipe)."""
    return np.asarray(w_T_pipe, np.float64) @ np.linalg.inv(_check_pose(c_T_pipe, 'c_T_pipe'))


def camera_pipe_pose(w_T_c, w_T_pipe):
    """The pipe pose in the camera, c_T_pipe = inv(w_T_c) w_T_pipe."""
    return np.linalg.inv(_check_pose(w_T_c, 'w_T_c')) @ np.asarray(w_T_pipe, np.float64)
