"""Desired features from the model: torch pose on the pipe + hand-eye + TCP -> s*."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_phase.calibration import default_rig
from slvs_phase.features import features_from_pose, pose_from_features
from slvs_phase.geometry import invert_pose, make_pose
from slvs_phase.torch_pose import torch_pose_on_pipe
from slvs_servo.desired import (camera_pose_for_torch_pose, desired_features,
                                desired_features_for_rig)


def test_default_rig_nominal_pose_gives_the_stand_off_point():
    # default rig: camera 0.05 m beside the flange axis, TCP 0.45 m ahead, all parallel;
    # with the TCP on the pipe axis the camera sees the axis along its y axis at (0.05, 0.45)
    rig = default_rig()
    for angle in (0.0, 0.7, -2.0):
        s = desired_features_for_rig(rig, torch_pose_on_pipe(angle))
        np.testing.assert_allclose(s, [0.05, 0.0, 0.45, 0.0, 0.0], atol=1e-12)


def test_round_trip_through_a_random_calibration():
    rng = np.random.default_rng(3)
    e_T_c = make_pose(Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix(),
                      [-0.05, 0.01, 0.02])
    e_T_t = make_pose(Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix(),
                      [0.0, 0.0, 0.45])
    pipe_T_t = torch_pose_on_pipe(0.3, tcp_to_axis=0.01, axial_offset=0.002)
    s = desired_features(pipe_T_t, e_T_t, e_T_c)
    # the pipe seen from the camera, put back through the chain, lands the torch at pipe_T_t
    c_T_pipe = camera_pose_for_torch_pose(pipe_T_t, e_T_t, e_T_c)
    np.testing.assert_allclose(invert_pose(c_T_pipe) @ invert_pose(e_T_c) @ e_T_t, pipe_T_t,
                               atol=1e-12)
    np.testing.assert_allclose(features_from_pose(c_T_pipe), s, atol=1e-15)
    # any roll of the pipe about its axis gives the same features
    for roll in (0.0, 1.0, -2.5):
        np.testing.assert_allclose(features_from_pose(pose_from_features(s, roll)), s,
                                   atol=1e-12)


def test_torch_points_at_the_axis():
    pipe_T_t = torch_pose_on_pipe(math.radians(30), tcp_to_axis=0.06)
    # the torch z axis line passes through the pipe axis, perpendicular to it
    p, d = pipe_T_t[:3, 3], pipe_T_t[:3, 2]
    assert abs(d[2]) < 1e-15
    np.testing.assert_allclose(p + 0.06 * d, [0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(pipe_T_t[:3, :3] @ pipe_T_t[:3, :3].T, np.eye(3), atol=1e-15)
    assert np.linalg.det(pipe_T_t[:3, :3]) == pytest.approx(1.0)


def test_bad_poses_are_refused():
    rig = default_rig()
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match='pipe_T_t'):
        desired_features(bad, rig.e_T_t, rig.e_T_c)
    with pytest.raises(ValueError, match='hand-eye'):
        desired_features(np.eye(4), rig.e_T_t, np.zeros((3, 3)))
    with pytest.raises(ValueError, match='path_angle'):
        torch_pose_on_pipe(math.nan)
    # a torch along the pipe axis (t_z = pipe z) would show the axis along the camera z,
    # across the image rows: u, w undefined
    with pytest.raises(ValueError, match='perpendicular'):
        desired_features(np.eye(4), rig.e_T_t, rig.e_T_c)
