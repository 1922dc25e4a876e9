"""slvs_phase.features: the feature vector, its inverse (one roll convention), error measures."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_phase import features as F
from slvs_phase.cylinder import Axis, axis_from_pose
from slvs_phase.geometry import make_pose, rotation_exp


#: Feature ranges of the working volume: x_o, y_s, z_o (m), u, w.
LOW = np.array([-0.1, -0.05, 0.3, -1.5, -1.5])
HIGH = np.array([0.1, 0.05, 0.7, 1.5, 1.5])


def test_pose_from_features_round_trips_at_any_roll():
    rng = np.random.default_rng(1)
    for s, roll in zip(rng.uniform(LOW, HIGH, (200, 5)), rng.uniform(-math.pi, math.pi, 200)):
        T = F.pose_from_features(s, roll)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), rtol=0, atol=1e-15)
        assert abs(np.linalg.det(T[:3, :3]) - 1.0) < 1e-15
        np.testing.assert_allclose(F.features_from_pose(T), s, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(T[:3, 3], F.seam_point(s))
        np.testing.assert_array_equal(T[:3, 2], F.axis_direction(s))


def test_roll_convention_pipe_x_towards_the_camera():
    s = np.array([0.05, 0.01, 0.45, 0.8, 1.0])
    T0 = F.pose_from_features(s, 0.0)
    to_cam = -T0[:3, 3] - np.dot(-T0[:3, 3], T0[:3, 2]) * T0[:3, 2]
    np.testing.assert_allclose(T0[:3, 0], to_cam / np.linalg.norm(to_cam), rtol=0, atol=1e-15)
    for roll in (0.3, -2.0, math.pi):
        np.testing.assert_allclose(F.pose_from_features(s, roll),
                                   T0 @ make_pose(rotation_exp([0.0, 0.0, roll])),
                                   rtol=0, atol=1e-15)


def test_features_from_pose_ignores_roll_and_slides_with_the_seam():
    rng = np.random.default_rng(2)
    R = Rotation.from_rotvec([-math.pi / 2, 0.0, 0.0]) * Rotation.from_rotvec(
        rng.normal(0.0, 0.3, 3))
    T = make_pose(R.as_matrix(), [0.02, -0.01, 0.5])
    s = F.features_from_pose(T)
    rolled = T @ make_pose(rotation_exp([0.0, 0.0, 1.234]))
    np.testing.assert_allclose(F.features_from_pose(rolled), s, rtol=0, atol=1e-15)
    slid = T.copy()
    slid[:3, 3] += 0.01 * T[:3, 2]
    s2 = F.features_from_pose(slid)
    np.testing.assert_allclose(s2[[0, 2, 3, 4]], s[[0, 2, 3, 4]], rtol=0, atol=1e-15)
    assert s2[1] == pytest.approx(s[1] + 0.01 * T[1, 2], abs=1e-15)


def test_the_cylinder_axis_reads_the_same_features():
    rng = np.random.default_rng(3)
    for s in rng.uniform(LOW, HIGH, (20, 5)):
        axis, S = axis_from_pose(F.pose_from_features(s, rng.uniform(-3, 3)))
        np.testing.assert_allclose(axis.as_array(), s[[0, 2, 3, 4]], rtol=0, atol=1e-14)
        np.testing.assert_allclose(S, F.seam_point(s), rtol=0, atol=0)
        assert Axis.from_features(s) == Axis(*s[[0, 2, 3, 4]])
        np.testing.assert_allclose(axis.direction, F.axis_direction(s), rtol=0, atol=1e-15)


def test_error_measures():
    s_star = np.array([0.05, 0.0, 0.45, 0.8, 1.0])
    s = s_star + [0.001, -0.002, 0.0005, 0.0, 0.0]
    np.testing.assert_allclose(F.feature_error(s, s_star), [0.001, -0.002, 0.0005, 0, 0],
                               rtol=0, atol=1e-15)
    assert F.position_error(s, s_star) == pytest.approx(0.002, abs=1e-15)
    assert F.angle_error(s, s_star) == 0.0
    # a 1e-9 rad turn of the axis direction is resolved (atan2, not acos)
    d = F.axis_direction(s_star)
    k = np.cross(d, [1.0, 0.0, 0.0])
    d2 = rotation_exp(1e-9 * k / np.linalg.norm(k)) @ d
    s2 = s_star.copy()
    s2[3], s2[4] = d2[0] / d2[1], d2[2] / d2[1]
    assert F.angle_error(s2, s_star) == pytest.approx(1e-9, rel=1e-6)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match='5 finite numbers'):
        F.pose_from_features([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match='finite'):
        F.as_features([0.0, 0.0, math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match='on the pipe axis'):
        F.pose_from_features([0.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match='roll'):
        F.pose_from_features([0.0, 0.0, 0.5, 0.0, 0.0], math.inf)
    T = make_pose([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], (0, 0, 0.5))   # axis along camera x
    with pytest.raises(ValueError, match='perpendicular'):
        F.features_from_pose(T)
    with pytest.raises(ValueError, match='perpendicular'):
        Axis.from_point_direction([0.0, 0.0, 0.5], [1.0, 0.0, 0.0])
