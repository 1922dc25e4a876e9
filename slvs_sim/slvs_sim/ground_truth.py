"""The simulator's ground truth: exact features and torch errors from a known camera-pipe pose.

Features s = [x_o, y_s, z_o, u, w] (docs/CONVENTIONS.md), camera optical frame: the pipe
axis is the line (x_o + u y, y, z_o + w y), the seam centre S = c_T_pipe[:3, 3] has camera
y = y_s. Poses are 4 x 4 homogeneous matrices, `c_T_pipe` the pipe frame in the camera.

`features` is on purpose a second, independent implementation of the feature definition
whose one home is `slvs_phase.features` (`features_from_pose`, and `pose_from_features`,
which the simulator uses to place its camera): it works from two pipe-frame points mapped
through the pose instead of the pose's columns, so that a slip in the shared definition
shows up as a disagreement with the simulator's truth (test_sim_ground_truth checks that
both agree to 1e-12 on random poses) instead of cancelling out in every test that compares
a measurement with the truth.
"""

import numpy as np
from slvs_phase.geometry import check_pose, invert_pose


def features(c_T_pipe):
    """The true features s = [x_o, y_s, z_o, u, w] (m, m, m, -, -) of a camera-pipe pose.

    The independent check of `slvs_phase.features.features_from_pose` (module docstring):
    the seam centre S and the axis point A one metre along the pipe z axis are mapped into
    the camera; (x_o, 0, z_o) is where the line S A crosses the plane y = 0 and (u, 1, w)
    is A - S scaled to a unit y step.

    Raises
    ------
    ValueError
        When the pose is not a rigid transform, or the pipe axis is (nearly) perpendicular
        to the camera y axis, where u and w are undefined.
    """
    T = check_pose(c_T_pipe, 'c_T_pipe')
    S = T @ np.array([0.0, 0.0, 0.0, 1.0])
    A = T @ np.array([0.0, 0.0, 1.0, 1.0])
    step = A[:3] - S[:3]
    if abs(step[1]) < 1e-9:
        raise ValueError('the pipe axis is perpendicular to the camera y axis: the features '
                         'u = d_x / d_y and w = d_z / d_y are undefined')
    per_y = step / step[1]                    # (u, 1, w)
    crossing = S[:3] - S[1] * per_y           # the axis point with y = 0
    return np.array([crossing[0], S[1], crossing[2], per_y[0], per_y[2]])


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
    T = check_pose(c_T_pipe, 'c_T_pipe')
    c_T_t = invert_pose(rig.e_T_c) @ rig.e_T_t
    pt, dt = c_T_t[:3, 3], c_T_t[:3, 2]
    pp, dp = T[:3, 3], T[:3, 2]
    cosang = min(1.0, abs(float(np.dot(dt, dp))) / (np.linalg.norm(dt) * np.linalg.norm(dp)))
    return _line_distance(pt, dt, pp, dp), float(np.arccos(cosang))


def world_camera_pose(w_T_pipe, c_T_pipe):
    """The camera pose in the world, w_T_c = w_T_pipe inv(c_T_pipe)."""
    return np.asarray(w_T_pipe, np.float64) @ invert_pose(check_pose(c_T_pipe, 'c_T_pipe'))


def camera_pipe_pose(w_T_c, w_T_pipe):
    """The pipe pose in the camera, c_T_pipe = inv(w_T_c) w_T_pipe."""
    return invert_pose(check_pose(w_T_c, 'w_T_c')) @ np.asarray(w_T_pipe, np.float64)
