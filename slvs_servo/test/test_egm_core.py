"""egm_core: twist mapping, integration, timeout hold and the safety limits (no sockets).

The closed-loop cases couple the bridge core with slvs_sim's EGM controller emulator in
simulated time, through the real protobuf messages of both sides.
"""

import math

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation
from slvs_phase.geometry import matrix_to_quaternion, pose_from_vector, quaternion_to_matrix
from slvs_phase.geometry import rotation_exp, rotation_log, twist_transform
from slvs_servo.egm_core import EgmBridgeCore, EgmLimits
from slvs_servo.egm_link import build_egm_sensor, PacketTracker, parse_egm_robot
from slvs_sim.egm_controller import EgmControllerConfig, EgmControllerCore, parse_egm_sensor

CYCLE = 0.004


def _twist_matrix(xi):
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


def _vee(M):
    return np.array([M[0, 3], M[1, 3], M[2, 3], M[2, 1], M[0, 2], M[1, 0]])


def _pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


E_T_C = _pose([0.4, -0.6, 0.9], [0.05, -0.02, 0.12])     # a non-trivial hand-eye
W_T_E0 = _pose([2.5, 0.3, -0.4], [0.6, -0.1, 0.35])     # a tilted start pose


class Loop:
    """Bridge core <-> controller emulator core, one EGM cycle per `cycle()`, in fake time."""

    def __init__(self, core, ctl_config=None, w_T_e0=W_T_E0):
        self.core = core
        self.ctl = EgmControllerCore(w_T_e0, ctl_config, now=0.0)
        self.tracker = PacketTracker()
        self.t = 0.0
        self.seqno = 0
        self.commands = []

    def cycle(self):
        self.t += CYCLE
        self.ctl.step(self.t)
        sample = parse_egm_robot(self.ctl.robot_message(self.t))
        new, newest, dt = self.tracker.update(sample, self.t)
        if new:
            self.core.anchor(sample.base_T_tool)
        command = self.core.step(sample.base_T_tool, dt, self.t)
        self.commands.append((self.t, command))
        self.seqno += 1
        self.ctl.receive(parse_egm_sensor(build_egm_sensor(self.seqno, 0, command)), self.t)
        return command

    def run(self, duration, twist=None):
        for _ in range(int(round(duration / CYCLE))):
            if twist is not None:
                self.core.set_twist(twist, self.t + CYCLE)
            self.cycle()


def test_twist_transform_matches_finite_difference():
    xi_c = np.array([0.01, -0.02, 0.015, 0.1, -0.05, 0.2])
    w_T_c0 = W_T_E0 @ E_T_C
    h = 1e-5
    w_T_e = [w_T_c0 @ expm(_twist_matrix(xi_c) * s) @ np.linalg.inv(E_T_C) for s in (-h, h)]
    xi_e_fd = _vee(np.real(logm(np.linalg.inv(w_T_e[0]) @ w_T_e[1]))) / (2 * h)
    np.testing.assert_allclose(twist_transform(E_T_C) @ xi_c, xi_e_fd, atol=1e-8)


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(3)
    for r in rng.normal(size=(50, 3)) * 1.2:
        R = rotation_exp(r)
        np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(rotation_exp(rotation_log(R)), R, atol=1e-9)
        q = matrix_to_quaternion(R)
        np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)
        assert q[3] >= 0


def test_twist_moves_the_robot_by_the_expected_displacement():
    """A camera twist held for a time T moves the camera by exp(T [xi]) (hand-eye rotated)."""
    limits = EgmLimits(max_linear_acceleration=1e6, max_angular_acceleration=1e6)
    loop = Loop(EgmBridgeCore(E_T_C, limits=limits))
    loop.run(0.02)
    xi = np.array([0.01, -0.005, 0.008, 0.02, -0.03, 0.05])
    w_T_c0 = loop.ctl.base_T_flange @ E_T_C
    loop.run(0.8, xi)
    loop.run(0.5)                              # stale -> hold; the robot settles
    active = sum(1 for _, c in loop.commands if not c.stale) * CYCLE
    # the last twist stays in force until it times out
    assert active == pytest.approx(0.8 + limits.command_timeout, abs=2 * CYCLE)
    expected = w_T_c0 @ expm(_twist_matrix(xi) * active)
    w_T_c1 = loop.ctl.base_T_flange @ E_T_C
    np.testing.assert_allclose(w_T_c1[:3, 3], expected[:3, 3], atol=2e-5)   # 0.02 mm
    angle = np.linalg.norm(rotation_log(expected[:3, :3].T @ w_T_c1[:3, :3]))
    assert math.degrees(angle) < 0.005


def test_timeout_zeroes_speed_and_holds_within_three_cycles():
    core = EgmBridgeCore(E_T_C)
    loop = Loop(core)
    loop.run(0.3, [0.02, 0.0, 0.0, 0.0, 0.0, 0.1])
    t_last = loop.t
    loop.run(0.4)
    after = [(t, c) for t, c in loop.commands if t > t_last]
    late = [(t, c) for t, c in after if t - t_last > core.limits.command_timeout + 3 * CYCLE]
    first_stale = next(t for t, c in after if c.stale)
    assert first_stale - t_last <= core.limits.command_timeout + 3 * CYCLE
    assert all(c.stale and not np.any(c.linear_velocity) and not np.any(c.angular_velocity)
               for _, c in late)
    refs = np.array([c.base_T_tool for _, c in late])
    np.testing.assert_array_equal(refs, np.broadcast_to(refs[0], refs.shape))
    # and the robot comes to rest at the held reference
    np.testing.assert_allclose(loop.ctl.base_T_tool, refs[0], atol=2e-5)


@pytest.mark.parametrize('twist', [
    [0.005, 0.0, 0.0, 0.0, 0.0, 0.0],                      # the 5 mm/s
    [0.03, -0.04, 0.0, 0.0, 0.0, 0.0],                     # the 50 mm/s speed limit
    [0.0, 0.0, 0.0, 0.0, 0.0, math.radians(10.0)],         # the angular limit
    [0.01, 0.0, 0.004, 0.05, -0.02, 0.1]])                 # both at once
def test_a_stale_twist_runs_down_at_the_acceleration_bound_and_stops_by_the_timeout(twist):
    """The stop ramp: bounded deceleration, zero no later than the timeout + 1 cycle."""
    core = EgmBridgeCore(E_T_C)
    lim = core.limits
    core.anchor(W_T_E0)
    t, out = 0.0, []
    for k in range(150):                                    # 0.6 s: twist for the first 0.2
        t = (k + 1) * CYCLE                                 # a fake clock: exact cycles
        if t <= 0.2 + 1e-9:
            core.set_twist(twist, t)
        c = core.step(core.reference, CYCLE, t)
        out.append((t, c))
    t_last = 0.2
    v_prev, w_prev = None, None
    travel = 0.0
    for t, c in out:
        v, w = c.linear_velocity, c.angular_velocity
        if v_prev is not None:                                   # bounded, both ways
            assert np.linalg.norm(v - v_prev) <= lim.max_linear_acceleration * CYCLE * 1.001
            assert np.linalg.norm(w - w_prev) <= lim.max_angular_acceleration * CYCLE * 1.001
        v_prev, w_prev = v, w
        age = t - t_last
        if age > 0:
            travel += np.linalg.norm(v) * CYCLE
        if age > lim.command_timeout + CYCLE - 1e-9:
            assert c.stale and not np.any(v) and not np.any(w)
        assert set(c.reasons) <= {'speed', 'stopping', 'acceleration'}
    # after the ramp-up, until the ramp must begin, the twist is carried in full
    v0, w0 = core.map_twist(twist, W_T_E0[:3, :3])
    speed = max(np.linalg.norm(v0) / lim.max_linear_acceleration,
                np.linalg.norm(w0) / lim.max_angular_acceleration)     # the ramp's length, s
    full = [c for t, c in out if 0.15 < t <= t_last + lim.command_timeout - speed - CYCLE]
    assert full or speed > lim.command_timeout - 0.05
    for c in full:                 # (the directions turn with the tool: compare speeds)
        assert np.linalg.norm(c.linear_velocity) == pytest.approx(np.linalg.norm(v0), abs=1e-12)
        assert np.linalg.norm(c.angular_velocity) == pytest.approx(np.linalg.norm(w0),
                                                                   abs=1e-12)
    ramp = [c for t, c in out if t > t_last and 'stopping' in c.reasons]
    assert ramp and len(ramp) <= speed / CYCLE + 2
    # the last twist travels v (timeout - ramp / 2) instead of v timeout: 0.475 mm at 5 mm/s
    vn = np.linalg.norm(v0)
    assert travel == pytest.approx(vn * (lim.command_timeout - speed / 2 + CYCLE / 2),
                                   abs=vn * CYCLE)


def test_no_twist_ever_holds_the_start_pose():
    loop = Loop(EgmBridgeCore(E_T_C))
    loop.run(0.2)
    assert all(c.stale for _, c in loop.commands)
    np.testing.assert_allclose(loop.ctl.base_T_flange, W_T_E0, atol=1e-9)


def test_speed_limit_keeps_the_direction():
    core = EgmBridgeCore(np.eye(4), limits=EgmLimits(max_linear_acceleration=1e6,
                                                     max_angular_acceleration=1e6))
    core.anchor(np.eye(4))
    core.set_twist([1.0, 2.0, 0.0, 0.0, 0.0, 0.5], 0.0)
    c = core.step(np.eye(4), CYCLE, 0.0)
    assert 'speed' in c.reasons
    lim = core.limits
    assert np.linalg.norm(c.linear_velocity) <= lim.max_linear_speed * (1 + 1e-9)
    assert np.linalg.norm(c.angular_velocity) <= lim.max_angular_speed * (1 + 1e-9)
    direction = np.concatenate([c.linear_velocity, c.angular_velocity])
    np.testing.assert_allclose(direction / np.linalg.norm(direction),
                               np.array([1, 2, 0, 0, 0, 0.5]) / np.linalg.norm([1, 2, .5]),
                               atol=1e-9)


def test_acceleration_limit_ramps_up():
    lim = EgmLimits(max_linear_acceleration=0.5)
    core = EgmBridgeCore(np.eye(4), limits=lim)
    core.anchor(np.eye(4))
    core.set_twist([0.04, 0.0, 0.0, 0.0, 0.0, 0.0], 0.0)
    speeds = [np.linalg.norm(core.step(np.eye(4), CYCLE, 0.0).linear_velocity)
              for _ in range(30)]
    np.testing.assert_allclose(speeds[:19], 0.5 * CYCLE * np.arange(1, 20), rtol=1e-9)
    assert speeds[-1] == pytest.approx(0.04)


def test_workspace_box_and_cone_clip_and_report():
    loop = Loop(EgmBridgeCore(np.eye(4)), w_T_e0=np.eye(4))
    loop.run(2.0, [0.05, -0.05, 0.0, 0.0, 0.0, 0.0])
    c = loop.commands[-1][1]
    np.testing.assert_allclose(c.base_T_tool[:3, 3], [0.05, -0.05, 0.0], atol=1e-12)
    assert 'workspace' in c.reasons and c.clipped
    assert not np.any(c.linear_velocity[:2])
    loop.run(2.0, [0.0, 0.0, 0.0, 0.1, 0.1, 0.0])
    c = loop.commands[-1][1]
    assert np.linalg.norm(rotation_log(c.base_T_tool[:3, :3])) == pytest.approx(
        math.radians(10.0), abs=1e-9)
    assert 'orientation' in c.reasons
    loop.run(0.3)
    assert np.all(np.abs(loop.ctl.base_T_tool[:3, 3]) <= 0.05 + 1e-6)


def test_bad_inputs_are_rejected_with_a_reason():
    core = EgmBridgeCore(np.eye(4))
    with pytest.raises(ValueError, match='6 finite numbers'):
        core.set_twist([0.0, math.nan, 0, 0, 0, 0], 0.0)
    with pytest.raises(ValueError, match='positive'):
        EgmLimits(max_linear_speed=-1.0)
    with pytest.raises(ValueError, match='workspace_half_extent'):
        EgmLimits(workspace_half_extent=(0.1, 0.1))
    with pytest.raises(ValueError, match='7 finite numbers'):
        pose_from_vector([0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match='rigid transform'):
        EgmBridgeCore(np.zeros((4, 4)))
    with pytest.raises(TypeError, match='EgmLimits'):
        EgmBridgeCore(np.eye(4), limits={'max_linear_speed': 1.0})


segment = st.tuples(
    st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6),   # twist, up to 6x the limits
    st.floats(0.01, 0.4),                                      # how long it is sent, s
    st.floats(0.0, 0.2))                                       # then silence, s


@settings(max_examples=25, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(segment, min_size=1, max_size=4))
def test_limits_and_workspace_hold_under_random_twists(segments):
    lim = EgmLimits()
    loop = Loop(EgmBridgeCore(E_T_C, limits=lim))
    loop.run(0.01)
    anchor = loop.core.anchor_pose
    for twist, on, off in segments:
        loop.run(on, twist)
        loop.run(off)
    prev = None
    box = np.array(lim.workspace_half_extent)
    for _, c in loop.commands:
        v, w = c.linear_velocity, c.angular_velocity
        assert np.linalg.norm(v) <= lim.max_linear_speed * (1 + 1e-6) + 1e-12
        assert np.linalg.norm(w) <= lim.max_angular_speed * (1 + 1e-6) + 1e-12
        assert np.all(np.abs(c.base_T_tool[:3, 3] - anchor[:3, 3]) <= box + 1e-12)
        rel = rotation_log(c.base_T_tool[:3, :3] @ anchor[:3, :3].T)
        assert np.linalg.norm(rel) <= lim.max_rotation + 1e-9
        exempt = c.stale or {'workspace', 'orientation'} & set(c.reasons)
        if prev is not None and not exempt:
            assert np.linalg.norm(v - prev[0]) <= lim.max_linear_acceleration * CYCLE * 1.001
            assert np.linalg.norm(w - prev[1]) <= lim.max_angular_acceleration * CYCLE * 1.001
        prev = (v, w)
    # the emulated robot itself stays in the box (up to its small tracking overshoot)
    final = loop.ctl.base_T_tool
    assert np.all(np.abs(final[:3, 3] - anchor[:3, 3]) <= box + 1e-3)


def test_pure_velocity_controller_is_stopped_by_zero_speed():
    r"""With \PosCorrGain 0 only speedRef moves the robot: the stale hold must zero it."""
    cfg = EgmControllerConfig(pos_corr_gain=0.0)
    loop = Loop(EgmBridgeCore(np.eye(4)), cfg, w_T_e0=np.eye(4))
    loop.run(0.2, [0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    loop.run(0.2)
    x = loop.ctl.base_T_tool[0, 3]
    loop.run(0.5)
    assert loop.ctl.base_T_tool[0, 3] == pytest.approx(x, abs=1e-12)
