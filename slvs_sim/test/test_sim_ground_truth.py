"""Ground-truth features, their inverse, torch errors and twist integration."""

import numpy as np
import pytest
from slvs_phase.calibration import default_rig
from slvs_phase.features import pose_from_features
from slvs_phase.geometry import make_pose, se3_exp
from slvs_sim import ground_truth as gt
from slvs_sim.motion import integrate_twist, TwistIntegrator

S_DESIRED = np.array([0.05, 0.0, 0.45, 0.8, 1.0])
S_INITIAL = np.array([0.03, 0.0, 0.5, 0.5, -0.2])


def random_features(rng):
    return np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(0.3, 0.7),
                     rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5)])


def test_features_round_trip_any_roll():
    rng = np.random.default_rng(1)
    for _ in range(50):
        s = random_features(rng)
        roll = rng.uniform(-np.pi, np.pi)
        T = pose_from_features(s, roll)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
        np.testing.assert_allclose(gt.features(T), s, atol=1e-12)


def test_roll_zero_points_pipe_x_at_camera():
    T = pose_from_features(S_DESIRED, 0.0)
    to_cam = -T[:3, 3]
    to_cam -= np.dot(to_cam, T[:3, 2]) * T[:3, 2]
    np.testing.assert_allclose(T[:3, 0], to_cam / np.linalg.norm(to_cam), atol=1e-12)
    T2 = pose_from_features(S_DESIRED, 0.3)
    Rz = [[np.cos(.3), -np.sin(.3), 0], [np.sin(.3), np.cos(.3), 0], [0, 0, 1]]
    np.testing.assert_allclose(T2, T @ make_pose(Rz), atol=1e-12)


def test_features_describe_the_axis_and_seam():
    rng = np.random.default_rng(2)
    T = pose_from_features(S_INITIAL, 1.0)
    T[:3, 3] += 0.01 * T[:3, 2]                 # move the seam along the axis
    x_o, y_s, z_o, u, w = gt.features(T)
    for zp in rng.uniform(-0.3, 0.3, 10):       # points of the axis, pipe frame
        X = T @ np.array([0.0, 0.0, zp, 1.0])
        assert X[0] == pytest.approx(x_o + u * X[1], abs=1e-12)
        assert X[2] == pytest.approx(z_o + w * X[1], abs=1e-12)
    assert y_s == pytest.approx(T[1, 3])


def test_features_follow_a_pipe_translation():
    T = pose_from_features(S_DESIRED, 0.4)
    s = gt.features(T)
    h = 1e-4
    for k, expect in ((0, [h, 0, 0, 0, 0]), (2, [0, 0, h, 0, 0])):
        T2 = T.copy()
        T2[k, 3] += h
        np.testing.assert_allclose(gt.features(T2) - s, expect, atol=1e-12)
    # along the axis: the seam slides, the line does not change
    T2 = T.copy()
    T2[:3, 3] += h * T[:3, 2]
    ds = gt.features(T2) - s
    np.testing.assert_allclose(ds[[0, 2, 3, 4]], 0.0, atol=1e-12)
    assert ds[1] == pytest.approx(h * T[1, 2], rel=1e-9)


def feature_rate(T, xi):
    """ds/dt of a static pipe seen by a camera moving at body twist xi (independent maths).

    A static point moves in the camera as dX/dt = -v - w x X, a direction as -w x d.
    """
    v, om = xi[:3], xi[3:]
    P, d = T[:3, 3], T[:3, 2]
    Pd = -v - np.cross(om, P)
    dd = -np.cross(om, d)
    u, w = d[0] / d[1], d[2] / d[1]
    ud = (dd[0] * d[1] - d[0] * dd[1]) / d[1] ** 2
    wd = (dd[2] * d[1] - d[2] * dd[1]) / d[1] ** 2
    return np.array([Pd[0] - ud * P[1] - u * Pd[1], Pd[1], Pd[2] - wd * P[1] - w * Pd[1],
                     ud, wd])


@pytest.mark.parametrize('s', [S_DESIRED, S_INITIAL])
def test_features_match_finite_difference_camera_motion(s):
    rng = np.random.default_rng(3)
    T = pose_from_features(s, 0.7)
    h = 1e-5
    for _ in range(10):
        xi = rng.normal(size=6) * [0.05, 0.05, 0.05, 0.3, 0.3, 0.3]
        # the camera moves by exp(xi dt): the pipe pose in the new camera is exp(-xi dt) T
        fd = (gt.features(np.linalg.inv(integrate_twist(np.eye(4), xi, h)) @ T)
              - gt.features(np.linalg.inv(integrate_twist(np.eye(4), -xi, h)) @ T)) / (2 * h)
        np.testing.assert_allclose(fd, feature_rate(T, xi), rtol=1e-6, atol=1e-9)


def test_features_reject_axis_perpendicular_to_y():
    T = make_pose([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], (0, 0, 0.5))   # axis along camera x
    with pytest.raises(ValueError, match='perpendicular'):
        gt.features(T)
    with pytest.raises(ValueError, match='5 finite'):
        pose_from_features([1, 2, 3])
    with pytest.raises(ValueError, match='on the pipe axis'):
        pose_from_features([0.0, 0.0, 0.0, 0.0, 0.0])


def test_torch_errors_zero_when_the_torch_hits_the_axis_square():
    rig = default_rig()
    c_T_t = np.linalg.inv(rig.e_T_c) @ rig.e_T_t
    # pipe axis through the TCP, perpendicular to the torch, along the torch frame's y
    T = c_T_t @ make_pose([[1, 0, 0], [0, 0, -1], [0, 1, 0]], (0, 0, 0))
    dist, ang = gt.torch_errors(T, rig)
    assert dist == pytest.approx(0.0, abs=1e-12)
    assert ang == pytest.approx(np.pi / 2)
    # shift the pipe by 3 mm along the common perpendicular (torch x) and tilt it
    tilt = np.radians(2.0)
    T2 = c_T_t @ make_pose([[1, 0, 0], [0, np.sin(tilt), -np.cos(tilt)],
                            [0, np.cos(tilt), np.sin(tilt)]], (0.003, 0, 0))
    dist, ang = gt.torch_errors(T2, rig)
    assert dist == pytest.approx(0.003, abs=1e-12)
    assert ang == pytest.approx(np.pi / 2 - tilt)


def test_torch_errors_at_the_paper_poses_are_reported():
    rig = default_rig()
    dist, ang = gt.torch_errors(pose_from_features(S_DESIRED), rig)
    # the default rig's torch axis passes through (x*, 0, z*): no distance error there
    assert dist == pytest.approx(0.0, abs=1e-12)
    assert 0.0 < ang <= np.pi / 2


def test_integrate_twist_matches_small_steps_and_inverts():
    rng = np.random.default_rng(4)
    T0 = gt.world_camera_pose(np.eye(4), pose_from_features(S_INITIAL))
    xi = rng.normal(size=6) * [0.02, 0.02, 0.02, 0.2, 0.2, 0.2]
    T = T0.copy()
    for _ in range(1000):
        T = integrate_twist(T, xi, 1e-3)
    np.testing.assert_allclose(T, integrate_twist(T0, xi, 1.0), atol=1e-10)
    np.testing.assert_allclose(integrate_twist(integrate_twist(T0, xi, 0.3), -xi, 0.3), T0,
                               atol=1e-12)
    # pure translation in the camera frame: the camera moves along its own axes
    v = np.array([0.01, -0.02, 0.03, 0, 0, 0])
    np.testing.assert_allclose(integrate_twist(T0, v, 2.0)[:3, 3],
                               T0[:3, 3] + T0[:3, :3] @ (2.0 * v[:3]), atol=1e-12)
    # the exponential agrees with a matrix-exponential series
    from scipy.linalg import expm
    X = np.zeros((4, 4))
    X[:3, :3] = [[0, -xi[5], xi[4]], [xi[5], 0, -xi[3]], [-xi[4], xi[3], 0]]
    X[:3, 3] = xi[:3]
    np.testing.assert_allclose(se3_exp(xi), expm(X), atol=1e-12)


def test_integrate_twist_rejects_bad_input():
    with pytest.raises(ValueError, match='6 finite'):
        integrate_twist(np.eye(4), [1, 2, 3], 0.1)
    with pytest.raises(ValueError, match='non-negative'):
        integrate_twist(np.eye(4), np.zeros(6), -1.0)


def test_twist_integrator_applies_each_command_for_its_timeout():
    T0 = gt.world_camera_pose(np.eye(4), pose_from_features(S_INITIAL))
    ig = TwistIntegrator(T0, timeout=0.1, now=10.0)
    xi = np.array([0.01, 0.0, -0.02, 0.0, 0.1, 0.0])
    ig.command(xi, 10.0)
    assert ig.moving(10.05)
    for t in np.arange(10.0, 10.5, 0.013):       # any tick times give the same motion
        ig.advance(t)
    assert not ig.moving(10.5)
    np.testing.assert_allclose(ig.pose, integrate_twist(T0, xi, 0.1), atol=1e-12)
    # a newer command supersedes the old one at its arrival
    ig.command(xi, 11.0)
    ig.command(-xi, 11.04)
    ig.advance(12.0)
    expect = integrate_twist(integrate_twist(integrate_twist(T0, xi, 0.1), xi, 0.04), -xi, 0.1)
    np.testing.assert_allclose(ig.pose, expect, atol=1e-12)
    ig.command(xi, 13.0)
    ig.set_pose(T0, 13.02)
    np.testing.assert_allclose(ig.advance(14.0), T0, atol=1e-12)
    with pytest.raises(ValueError, match='timeout'):
        ig.timeout = 0.0


def test_independent_truth_agrees_with_the_shared_definition():
    # ground_truth.features is a second implementation on purpose (module docstring); it
    # must agree with slvs_phase.features to 1e-12 (m and -) on poses in the working range
    # and round trip through the shared pose_from_features at any roll
    from scipy.spatial.transform import Rotation
    from slvs_phase.features import features_from_pose
    rng = np.random.default_rng(11)
    for _ in range(200):
        R = Rotation.from_rotvec([-np.pi / 2, 0.0, 0.0]) * Rotation.from_rotvec(
            rng.normal(0.0, 0.5, 3))
        T = make_pose(R.as_matrix(), [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1),
                                      rng.uniform(0.3, 0.6)])
        if abs(T[1, 2]) < 0.3:
            continue
        np.testing.assert_allclose(gt.features(T), features_from_pose(T), rtol=0, atol=1e-12)
        s = random_features(rng)
        np.testing.assert_allclose(gt.features(pose_from_features(s, rng.uniform(-3, 3))), s,
                                   rtol=0, atol=1e-12)
