"""The robot error model: reached vs commanded flange poses against its configuration."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_phase.geometry import make_pose
from slvs_sim.robot_model import RobotErrors, RobotModel, RP_PER_SIGMA


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
        out.append(make_pose(R, rng.uniform((0.3, -0.5, 0.2), (1.1, 0.5, 1.0))))
    return out


def test_exact_robot_reaches_the_command():
    m = RobotModel()
    for T in random_poses(5):
        np.testing.assert_array_equal(m.reached(T, 1.0), T)


def test_absolute_error_statistics_and_smoothness():
    m = RobotModel(RobotErrors(absolute_error=0.4e-3, absolute_angle_error=2e-4, seed=3))
    poses = random_poses(3000)
    dp, dr = zip(*(m.absolute_error(T) for T in poses))
    dp, dr = np.array(dp), np.array(dr)
    assert np.sqrt(np.mean(np.sum(dp ** 2, 1))) == pytest.approx(0.4e-3, rel=0.15)
    assert np.sqrt(np.mean(np.sum(dr ** 2, 1))) == pytest.approx(2e-4, rel=0.15)
    # deterministic and smooth in the pose: 1 mm away the error changes by ~1 %
    T = poses[0]
    T2 = T.copy()
    T2[:3, 3] += (1e-3, 0, 0)
    a, b = m.reached(T), m.reached(T2)
    np.testing.assert_array_equal(a, m.reached(T))
    assert np.linalg.norm((b[:3, 3] - T2[:3, 3]) - (a[:3, 3] - T[:3, 3])) < 0.05 * 0.4e-3
    # the inverse: the command that reaches a wanted pose
    cmd = m.command_for(T)
    got = m.reached(cmd)
    np.testing.assert_allclose(got[:3, 3], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(got[:3, :3], T[:3, :3], atol=1e-12)


def test_repeatability_matches_iso_9283_rp():
    e = RobotErrors(repeatability=0.02e-3, repeatability_time=0.5, seed=1)
    m = RobotModel(e)
    T = random_poses(1)[0]
    # revisits 10 correlation times apart: independent offsets
    pts = np.array([m.reached(T, 5.0 * k)[:3, 3] for k in range(4000)])
    d = np.linalg.norm(pts - pts.mean(0), axis=1)
    rp = d.mean() + 3.0 * d.std()
    assert rp == pytest.approx(0.02e-3, rel=0.1)
    assert np.std(pts[:, 0]) == pytest.approx(0.02e-3 / RP_PER_SIGMA, rel=0.1)
    # within one settle (much shorter than the correlation time) the offset hardly moves
    a = m.reached(T, 30000.0)[:3, 3]
    b = m.reached(T, 30000.0 + 0.004)[:3, 3]
    assert np.linalg.norm(a - b) < 0.2 * 0.02e-3
    # the orientation is not touched by the repeatability model
    np.testing.assert_allclose(m.reached(T, 1e5)[:3, :3], T[:3, :3], atol=1e-15)


def test_bad_robot_errors_are_refused():
    with pytest.raises(ValueError, match='repeatability'):
        RobotErrors(repeatability=-1.0)
    with pytest.raises(ValueError, match='unknown keys'):
        RobotErrors.from_dict({'bogus': 1})
    with pytest.raises(ValueError, match='rigid'):
        RobotModel(RobotErrors(absolute_error=1e-4)).reached(np.zeros((4, 4)))
    assert math.isclose(RP_PER_SIGMA, 3.615, abs_tol=0.01)
