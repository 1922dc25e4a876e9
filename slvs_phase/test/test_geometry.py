"""slvs_phase.geometry against scipy.spatial.transform.Rotation and closed-form identities."""

import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from slvs_phase import geometry as G


def _random_rotvecs(rng, n):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes


ANGLES = [0.0, 1e-12, 1e-9, 1e-6, 1e-4 * 0.999, 1e-4 * 1.001, 1e-2, 0.5, 1.0, 2.0, 3.0,
          math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-9]


@pytest.mark.parametrize('angle', ANGLES)
def test_rotation_exp_matches_scipy_and_log_inverts_it(angle):
    rng = np.random.default_rng(1)
    for axis in _random_rotvecs(rng, 20):
        r = angle * axis
        R = G.rotation_exp(r)
        np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), rtol=0, atol=1e-15)
        np.testing.assert_allclose(R @ R.T, np.eye(3), rtol=0, atol=4e-15)
        back = G.rotation_log(R)
        # near pi the rotation vector is defined up to sign: compare the rotations then
        if angle > math.pi - 1e-3:
            np.testing.assert_allclose(G.rotation_exp(back), R, rtol=0, atol=1e-14)
            assert abs(np.linalg.norm(back) - angle) < 1e-8
        else:
            # relative accuracy holds at tiny angles too (no 0.5 * (R - R^T) truncation)
            np.testing.assert_allclose(back, r, rtol=1e-9, atol=1e-15)


def test_rotation_log_matches_scipy_on_random_rotations():
    Rs = Rotation.random(500, random_state=2)
    for R in Rs:
        r = G.rotation_log(R.as_matrix())
        ref = R.as_rotvec()
        assert np.linalg.norm(r) <= math.pi + 1e-12
        np.testing.assert_allclose(r, ref, rtol=0, atol=1e-12)
        assert abs(G.rotation_angle(R.as_matrix()) - R.magnitude()) < 1e-12


def test_quaternion_conversions_match_scipy_in_both_orders():
    Rs = Rotation.random(500, random_state=3)
    for R in Rs:
        M = R.as_matrix()
        q = R.as_quat()  # scipy order: [x, y, z, w]
        q_pos = -q if q[3] < 0 else q
        np.testing.assert_allclose(G.quaternion_to_matrix(q), M, rtol=0, atol=1e-14)
        np.testing.assert_allclose(G.quaternion_to_matrix(-3.0 * q), M, rtol=0, atol=1e-14)
        np.testing.assert_allclose(G.matrix_to_quaternion(M), q_pos, rtol=0, atol=1e-14)
        wxyz = np.array([q[3], q[0], q[1], q[2]])
        np.testing.assert_allclose(G.quaternion_wxyz_to_matrix(wxyz), M, rtol=0, atol=1e-14)
        np.testing.assert_allclose(G.matrix_to_quaternion_wxyz(M),
                                   np.array([q_pos[3], q_pos[0], q_pos[1], q_pos[2]]),
                                   rtol=0, atol=1e-14)
        assert G.matrix_to_quaternion(M)[3] >= 0.0


@pytest.mark.parametrize('angle', [math.pi, math.pi - 1e-9, 1e-10, 0.0])
def test_matrix_to_quaternion_is_stable_at_the_branch_ends(angle):
    rng = np.random.default_rng(4)
    for axis in _random_rotvecs(rng, 50):
        R = Rotation.from_rotvec(angle * axis)
        q = G.matrix_to_quaternion(R.as_matrix())
        assert abs(np.linalg.norm(q) - 1.0) < 1e-15 and q[3] >= 0.0
        # q and -q are one rotation: compare up to sign
        ref = R.as_quat()
        assert min(np.max(np.abs(q - ref)), np.max(np.abs(q + ref))) < 1e-14


def test_bad_quaternions_are_refused():
    for bad in ([0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match='quaternion'):
            G.quaternion_to_matrix(bad)


def test_pose_vector_round_trip_and_checks():
    rng = np.random.default_rng(5)
    for R in Rotation.random(100, random_state=6):
        t = rng.normal(size=3)
        T = G.make_pose(R.as_matrix(), t)
        v = G.pose_to_vector(T)
        assert v.shape == (7,) and v[6] >= 0.0
        np.testing.assert_allclose(G.pose_from_vector(v), T, rtol=0, atol=1e-14)
        np.testing.assert_allclose(G.invert_pose(T) @ T, np.eye(4), rtol=0, atol=1e-14)
        np.testing.assert_allclose(G.invert_pose(T), np.linalg.inv(T), rtol=0, atol=1e-13)
        np.testing.assert_array_equal(G.check_pose(T), T)
    with pytest.raises(ValueError, match='7 finite numbers'):
        G.pose_from_vector([0.0] * 6)
    with pytest.raises(ValueError, match='7 finite numbers'):
        G.pose_from_vector([0.0] * 7)
    with pytest.raises(ValueError, match='my pose'):
        G.pose_from_vector([0.0, 0.0, math.inf, 0.0, 0.0, 0.0, 1.0], 'my pose')


def test_check_pose_names_what_is_wrong():
    with pytest.raises(ValueError, match=r'c_T_w must be a finite 4 x 4.*shape \(3, 3\)'):
        G.check_pose(np.eye(3), 'c_T_w')
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(ValueError, match='non-finite'):
        G.check_pose(T, 'c_T_w')
    T = np.eye(4)
    T[3, 0] = 1.0
    with pytest.raises(ValueError, match='last row'):
        G.check_pose(T)
    T = np.eye(4)
    T[0, 1] = 0.1
    with pytest.raises(ValueError, match='orthonormal'):
        G.check_pose(T)
    with pytest.raises(ValueError, match='determinant'):
        G.check_pose(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_se3_exp_matches_the_matrix_exponential():
    rng = np.random.default_rng(7)
    for scale in (0.0, 1e-12, 1e-6, 1e-4 * 0.99, 1e-4 * 1.01, 0.1, 1.0, 3.0):
        for _ in range(10):
            xi = rng.normal(size=6)
            xi[3:] *= scale / np.linalg.norm(xi[3:])
            X = np.zeros((4, 4))
            X[:3, :3] = G.hat(xi[3:])
            X[:3, 3] = xi[:3]
            # 1e-14: just above the series branch (th = 1.01e-4) a plain (1 - cos th) / th^2
            # is off by 2.6e-13 here; the half-angle form is not
            np.testing.assert_allclose(G.se3_exp(xi), expm(X), rtol=0, atol=1e-14)


def test_twist_transform_moves_a_rigid_body_velocity():
    rng = np.random.default_rng(8)
    b_T_a = G.make_pose(Rotation.random(random_state=9).as_matrix(), rng.normal(size=3))
    xi_a = rng.normal(size=6)
    # finite difference: frame a moves by exp(xi_a h) (body twist); b, rigidly attached,
    # moves by b_T_a exp(xi_a h) a_T_b
    h = 1e-6
    step = b_T_a @ G.se3_exp(xi_a * h) @ G.invert_pose(b_T_a)
    xi_b = np.concatenate([step[:3, 3], G.rotation_log(step[:3, :3])]) / h
    np.testing.assert_allclose(G.twist_transform(b_T_a) @ xi_a, xi_b, rtol=0, atol=1e-5)


def test_orthonormalise_returns_the_nearest_rotation():
    rng = np.random.default_rng(10)
    R = Rotation.random(random_state=11).as_matrix()
    noisy = R + 1e-6 * rng.normal(size=(3, 3))
    Q = G.orthonormalise(noisy)
    np.testing.assert_allclose(Q @ Q.T, np.eye(3), rtol=0, atol=1e-15)
    assert np.linalg.det(Q) > 0
    assert np.linalg.norm(Q - R) < 1e-5


def test_orthonormalise_far_from_a_rotation_and_for_a_reflection():
    rng = np.random.default_rng(12)
    for M in (rng.normal(size=(3, 3)), np.diag([1.0, 1.0, -1.0]) + 1e-9):
        Q = G.orthonormalise(M)
        np.testing.assert_allclose(Q @ Q.T, np.eye(3), rtol=0, atol=1e-15)
        assert np.linalg.det(Q) > 0
    # the polar steps agree with the SVD answer near a rotation
    R = Rotation.random(random_state=13).as_matrix()
    noisy = R + 1e-5 * rng.normal(size=(3, 3))
    u, _, vt = np.linalg.svd(noisy)
    np.testing.assert_allclose(G.orthonormalise(noisy), u @ vt, rtol=0, atol=1e-14)
