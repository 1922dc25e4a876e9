"""TCP calibration from touch-up poses (slvs_phase.calibrate.tcp) against a known tool.

Touches are simulated by slvs_sim.tcp_touch: exact with a perfect robot and operator,
with the realistic world's robot (0.4 mm RMS absolute error) and a 0.05 mm operator.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_phase.calibrate.checks import DegenerateSetError
from slvs_phase.calibrate.tcp import calibrate_tcp, Touch
from slvs_phase.geometry import make_pose, rotation_angle
from slvs_sim.robot_model import RobotErrors, RobotModel
from slvs_sim.tcp_touch import simulate_touches

NOMINAL = make_pose(None, (0.0, 0.0, 0.45))
#: a true tool 0.5 mm / 0.3 deg off the nominal one (the demo's injected tool error)
TRUE = make_pose(Rotation.from_rotvec(np.radians(0.3) * np.array([0.6, 0.8, 0.0]))
                 .as_matrix(), (0.0003, -0.0004, 0.45))
TIP = np.array([0.9, 0.1, 0.3])


def _errors(res, truth=TRUE):
    dp = float(np.linalg.norm(res.e_T_t[:3, 3] - truth[:3, 3]))
    da = math.degrees(rotation_angle(res.e_T_t[:3, :3].T @ truth[:3, :3]))
    return dp, da


def test_exact_touches_recover_the_tool():
    touches = simulate_touches(TRUE, RobotModel(), TIP, jog_sigma=0.0, seed=1)
    res = calibrate_tcp(touches, NOMINAL)
    dp, da = _errors(res)
    assert dp < 1e-9 and da < 1e-7
    np.testing.assert_allclose(res.b_p_ref, TIP, atol=1e-9)
    assert res.rms < 1e-9 and res.orientation == 'z, x'
    assert set(res.residuals) == {f'touch_{i}' for i in range(1, 7)}


def test_position_only_keeps_the_nominal_rotation():
    touches = [t for t in simulate_touches(TRUE, RobotModel(), TIP, jog_sigma=0.0, seed=2)
               if t.kind == 'point']
    res = calibrate_tcp(touches, NOMINAL)
    np.testing.assert_allclose(res.e_T_t[:3, 3], TRUE[:3, 3], atol=1e-9)
    np.testing.assert_allclose(res.e_T_t[:3, :3], NOMINAL[:3, :3], atol=1e-12)
    assert res.orientation == 'nominal tool'


def test_z_only_takes_x_from_the_nominal_tool():
    touches = [t for t in simulate_touches(TRUE, RobotModel(), TIP, jog_sigma=0.0, seed=3)
               if t.kind != 'x']
    res = calibrate_tcp(touches, NOMINAL)
    np.testing.assert_allclose(res.e_T_t[:3, 2], TRUE[:3, 2], atol=1e-9)
    assert abs(res.e_T_t[:3, 0] @ res.e_T_t[:3, 2]) < 1e-12
    assert res.orientation.startswith('z (')


def test_realistic_robot_and_operator():
    """A 0.4 mm RMS absolute robot error and a 0.05 mm operator.

    The TCP position to 0.2-0.3 mm (the robot's absolute error at the touch poses limits it),
    each better than the 0.5 mm of the nominal tool; the elongator's axes only to 0.3-0.45 deg
    (module docstring: no better than the 0.3 deg nominal tool with such a robot).
    """
    robot = RobotModel(RobotErrors(absolute_error=4e-4, absolute_angle_error=1.7e-4, seed=5))
    dps, das = [], []
    for seed in range(5):
        res = calibrate_tcp(simulate_touches(TRUE, robot, TIP, n_points=8, seed=seed),
                            NOMINAL)
        dp, da = _errors(res)
        dps.append(dp)
        das.append(da)
        # the residuals show the touch scatter a user reads (robot + operator)
        assert 1e-5 < res.rms < 1e-3
    assert max(dps) < 0.45e-3 and np.mean(dps) < 0.3e-3, dps
    assert max(das) < 0.5, das


def test_one_mis_jogged_touch_is_dropped_and_named():
    touches = simulate_touches(TRUE, RobotModel(), TIP, n_points=7, jog_sigma=1e-5, seed=4)
    bad = touches[2]
    T = bad.b_T_e.copy()
    T[:3, 3] += (0.004, 0.0, 0.0)
    touches[2] = Touch(bad.name, T, 'point')
    res = calibrate_tcp(touches, NOMINAL)
    assert any(bad.name in m for m in res.messages)
    assert res.residuals[bad.name] > 2e-3
    assert _errors(res)[0] < 1e-4


def test_degenerate_sets_say_what_to_add():
    touches = simulate_touches(TRUE, RobotModel(), TIP, jog_sigma=0.0, seed=5)
    with pytest.raises(DegenerateSetError, match='add at least'):
        calibrate_tcp(touches[:3], NOMINAL)
    # one orientation only, four times
    same = [Touch(f't{i}', touches[0].b_T_e, 'point') for i in range(5)]
    with pytest.raises(DegenerateSetError, match='tilt the torch'):
        calibrate_tcp(same, NOMINAL)
    # rotations about the base z only (torch vertical, spun): TCP z unobservable
    spun = []
    for i in range(6):
        R = Rotation.from_euler('z', 60 * i, degrees=True).as_matrix() @ np.diag([1, -1, -1])
        b_T_t = make_pose(R, TIP)
        spun.append(Touch(f's{i}', b_T_t @ np.linalg.inv(TRUE), 'point'))
    with pytest.raises(DegenerateSetError, match='second, perpendicular axis'):
        calibrate_tcp(spun, NOMINAL)


def test_bad_input_is_named():
    touches = simulate_touches(TRUE, RobotModel(), TIP, jog_sigma=0.0, seed=6)
    with pytest.raises(ValueError, match='kind'):
        Touch('a', np.eye(4), 'y')
    with pytest.raises(ValueError, match='b_T_e'):
        Touch('a', np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match='unique'):
        calibrate_tcp(touches + [touches[0]], NOMINAL)
    with pytest.raises(TypeError, match='Touch'):
        calibrate_tcp([np.eye(4)] * 5)
    with pytest.raises(ValueError, match="'z' touch"):
        calibrate_tcp([t for t in touches if t.kind != 'z'], NOMINAL)
