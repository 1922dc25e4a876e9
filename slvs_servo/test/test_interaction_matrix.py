"""The interaction matrix against finite differences of the ground-truth feature function.

A camera twist xi (camera frame) applied for h seconds moves the camera to w_T_c exp(h xi),
so the pipe is then seen at exp(-h xi) c_T_pipe. Central differences of the features over
+-h give ds/dt, which must equal L(s) xi column by column.
"""

import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from slvs_phase.features import features_from_pose, pose_from_features
from slvs_servo.interaction import (AxisAcrossImageError, DegenerateFeaturesError,
                                    interaction_matrix, pseudo_inverse, RankDeficientError,
                                    SeamBehindCameraError)

H = 1e-6          # s of motion at a unit twist component
REL_TOL = 1e-6    # the bound on the relative error


def _hat(xi):
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    M[:3, 3] = v
    return M


def _random_pose(rng):
    """A pipe pose in the working range: axis within 70 deg of camera y, 0.3-0.6 m away."""
    while True:
        R = Rotation.from_rotvec([-math.pi / 2, 0.0, 0.0]) * Rotation.from_rotvec(
            rng.normal(0.0, 0.5, 3))
        T = np.eye(4)
        T[:3, :3] = R.as_matrix()
        T[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.3, 0.6)]
        if abs(T[1, 2]) > math.cos(math.radians(70.0)):
            return T


def _fd_jacobian(feature_fn, c_T_pipe, h=H):
    J = np.zeros((5, 6))
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = 1.0
        plus = feature_fn(expm(-h * _hat(xi)) @ c_T_pipe)
        minus = feature_fn(expm(h * _hat(xi)) @ c_T_pipe)
        J[:, i] = (plus - minus) / (2.0 * h)
    return J


def _relative_error(J, L):
    return float(np.max(np.abs(J - L)) / np.max(np.abs(L)))


@pytest.mark.parametrize('seed', range(20))
def test_matches_finite_differences_of_the_feature_definition(seed):
    rng = np.random.default_rng(seed)
    c_T_pipe = _random_pose(rng)
    s = features_from_pose(c_T_pipe)
    L = interaction_matrix(s)
    J = _fd_jacobian(features_from_pose, c_T_pipe)
    assert _relative_error(J, L) <= REL_TOL
    # column by column too, so a small column cannot hide in a large one
    for i in range(6):
        scale = max(np.max(np.abs(L[:, i])), 1e-3)
        assert np.max(np.abs(J[:, i] - L[:, i])) / scale <= REL_TOL


def test_matches_finite_differences_of_the_simulator_ground_truth():
    ground_truth = pytest.importorskip('slvs_sim.ground_truth')
    rng = np.random.default_rng(100)
    for _ in range(10):
        c_T_pipe = _random_pose(rng)
        s = ground_truth.features(c_T_pipe)
        np.testing.assert_allclose(s, features_from_pose(c_T_pipe), rtol=0, atol=1e-12)
        J = _fd_jacobian(ground_truth.features, c_T_pipe)
        assert _relative_error(J, interaction_matrix(s)) <= REL_TOL


def test_paper_poses_match_finite_differences():
    for s in ([0.05, 0.0, 0.45, 0.8, 1.0], [0.03, 0.0, 0.5, 0.5, -0.2]):
        c_T_pipe = pose_from_features(s, roll=0.3)
        np.testing.assert_allclose(features_from_pose(c_T_pipe), s, atol=1e-12)
        J = _fd_jacobian(features_from_pose, c_T_pipe)
        assert _relative_error(J, interaction_matrix(s)) <= REL_TOL


@pytest.mark.parametrize('seed', range(5))
def test_kernel_is_the_rotation_about_the_pipe_axis(seed):
    rng = np.random.default_rng(seed)
    s = features_from_pose(_random_pose(rng))
    L = interaction_matrix(s)
    assert np.linalg.matrix_rank(L) == 5
    d = np.array([s[3], 1.0, s[4]])
    S = np.array([s[0] + s[3] * s[1], s[1], s[2] + s[4] * s[1]])
    xi = np.concatenate([-np.cross(d, S), d])   # omega = d, about the line through S
    np.testing.assert_allclose(L @ xi, 0.0, atol=1e-12)
    # the pseudo-inverse never commands that rotation
    Lp = pseudo_inverse(L)
    np.testing.assert_allclose(xi @ Lp, 0.0, atol=1e-10)
    np.testing.assert_allclose(L @ Lp, np.eye(5), atol=1e-10)


def test_axis_across_the_image_is_refused():
    with pytest.raises(AxisAcrossImageError, match='camera y axis'):
        interaction_matrix([0.0, 0.0, 0.45, 20.0, 0.0])
    with pytest.raises(AxisAcrossImageError):
        interaction_matrix([0.0, 0.0, 0.45, 0.0, -15.0])
    # the named errors are ValueErrors, so generic handlers still catch them
    assert issubclass(AxisAcrossImageError, DegenerateFeaturesError)
    assert issubclass(DegenerateFeaturesError, ValueError)


def test_seam_behind_the_camera_is_refused():
    with pytest.raises(SeamBehindCameraError, match='depth'):
        interaction_matrix([0.0, 0.0, -0.2, 0.0, 0.0])
    # z_o alone may be small when the seam itself is in front: S_z = z_o + w y_s
    interaction_matrix([0.0, 0.1, 0.005, 0.0, 1.0])


@pytest.mark.parametrize('bad', [[0.0, 0.0, 0.45, math.nan, 0.0], [1.0, 2.0, 3.0],
                                 [0.0, 0.0, math.inf, 0.0, 0.0]])
def test_bad_feature_vectors_are_value_errors(bad):
    with pytest.raises(ValueError, match='features'):
        interaction_matrix(bad)


def test_rank_loss_is_refused():
    L = interaction_matrix([0.05, 0.0, 0.45, 0.8, 1.0])
    L[4] = L[3]
    with pytest.raises(RankDeficientError, match='rank deficient'):
        pseudo_inverse(L)
    L[4] = L[3] * (1 + 1e-9)
    with pytest.raises(RankDeficientError):
        pseudo_inverse(L)
