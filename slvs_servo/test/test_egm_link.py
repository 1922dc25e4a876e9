"""egm_link over UDP on 127.0.0.1 against slvs_sim's EGM controller emulator (threads).

Real sockets and real time: bounds are stated with the EGM cycle (4 ms), the emulator's
lag (30 ms) and a margin for a loaded machine.
"""

import math
import select
import socket
import time

from abb_robot_client._egm_protobuf import egm_pb2
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from slvs_bringup.testing import wait_until
from slvs_phase.geometry import rotation_log
from slvs_servo.egm_core import EgmBridgeCore, EgmCommand, EgmLimits
from slvs_servo.egm_link import build_egm_sensor, EgmBridgeLink, MCI_RUNNING, MCI_STOPPED
from slvs_servo.egm_link import PacketTracker, parse_egm_robot, RobotSample
from slvs_sim.egm_controller import EgmControllerConfig, EgmControllerCore, parse_egm_sensor
from slvs_sim.egm_server import EgmControllerServer


def _pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


E_T_C = _pose([0.4, -0.6, 0.9], [0.05, -0.02, 0.12])
W_T_E0 = _pose([2.5, 0.3, -0.4], [0.6, -0.1, 0.35])


def _xi_hat(xi):
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


def _se3_log(T):
    from scipy.linalg import logm
    M = np.real(logm(T))
    return np.array([M[0, 3], M[1, 3], M[2, 3], M[2, 1], M[0, 2], M[1, 0]])


class Rig:
    """A bridge link and an emulator server wired to each other over 127.0.0.1."""

    def __init__(self, limits=None, ctl_config=None, w_T_e0=W_T_E0, loss=0.0, jitter=0.0,
                 controller_port=None, ctl_port=0):
        self.core = EgmBridgeCore(E_T_C, limits=limits)
        self.log = []
        self.link = EgmBridgeLink(self.core, port=0, on_sample=self._record)
        self.ctl = None
        self.server = None
        self.start_controller(w_T_e0, ctl_config, loss, jitter, ctl_port)
        if controller_port == 'server':
            self.link.controller_port = self.server.port
        self.link.start()

    def _record(self, sample, command):
        self.log.append((time.monotonic(), sample, command))

    def start_controller(self, w_T_e0, ctl_config=None, loss=0.0, jitter=0.0, port=0):
        self.ctl = EgmControllerCore(w_T_e0, ctl_config, now=time.monotonic())
        self.server = EgmControllerServer(self.ctl, remote_port=self.link.port, local_port=port,
                                          loss=loss, jitter=jitter, seed=7).start()

    def send_twist(self, xi, duration, period=0.02):
        """Publish-like: refresh the twist every `period` s for `duration` s."""
        t_end = time.monotonic() + duration
        while time.monotonic() < t_end:
            self.core.set_twist(xi, time.monotonic())
            time.sleep(period)
        return time.monotonic()

    def settle(self, timeout=3.0):
        """Wait until the bridge holds (stale) and the robot rests at the reference."""
        def rested():
            ref = self.core.reference
            return (ref is not None and self.link.stats().stale
                    and np.allclose(self.ctl.base_T_tool, ref, atol=2e-6))
        wait_until(rested, timeout, what='the robot at rest on the held reference')

    def active_time(self, xi, since=0):
        """Return the seconds of twist `xi` the bridge integrated: sum of dt x speed fraction.

        Controller time, per newest packet, each step capped at the core's max_dt; the
        fraction of the twist commanded in a cycle is |angular velocity| / |xi angular|
        (|linear| / |xi linear| for a pure translation, the same in any frame then), as ramps
        and speed limits scale the whole twist: ramps of any shape count exactly (a loaded
        machine breaks a ramp into uneven steps and restarts).
        """
        xi = np.asarray(xi, float)
        angular = bool(np.any(xi[3:]))
        ref = float(np.linalg.norm(xi[3:] if angular else xi[:3]))
        assert ref > 0, 'active_time needs a non-zero twist'
        total, last_tm = 0.0, None
        for _, sample, command in self.log[max(since - 1, 0):]:   # (the step into `since`)
            if sample.tm is None or (last_tm is not None and sample.tm <= last_tm):
                continue
            if last_tm is not None and command is not None and not command.stale:
                dt = min((sample.tm - last_tm) / 1000.0, self.core.max_dt)
                v = command.angular_velocity if angular else command.linear_velocity
                total += dt * float(np.linalg.norm(v)) / ref
            last_tm = sample.tm
        return total

    def commanded_displacement(self, since=0):
        """The sum of the bridge's commanded linear velocity x integration step, m (base).

        Per newest packet, the step from the controller's tm capped at max_dt, as the
        link integrates; a re-anchoring (a jump of the reference) adds nothing here.
        """
        total, last_tm = np.zeros(3), None
        for _, sample, command in self.log[max(since - 1, 0):]:   # (the step into `since`)
            if sample.tm is None or (last_tm is not None and sample.tm <= last_tm):
                continue
            if last_tm is not None and command is not None:
                dt = min((sample.tm - last_tm) / 1000.0, self.core.max_dt)
                total += command.linear_velocity * dt
            last_tm = sample.tm
        return total

    def close(self):
        self.server.stop()
        self.link.stop()


@pytest.fixture
def rig_factory():
    rigs = []

    def make(**kwargs):
        rigs.append(Rig(**kwargs))
        return rigs[-1]
    yield make
    for r in rigs:
        r.close()


def _check_camera_motion(w_T_c0, w_T_c1, xi, duration, tol_mm, tol_time, wall=None):
    """The camera moved by exp(tau [xi]) for some tau near `duration` (fitted).

    `duration` is the bridge's integrated time; `wall` the time the test sent the twist
    for, plus the timeout: they differ when a loaded machine stalls the emulator for more
    than max_dt (that much of the stall is not integrated, by design).
    """
    log = _se3_log(np.linalg.inv(w_T_c0) @ w_T_c1)
    tau = float(log @ xi / (xi @ xi))
    assert tau == pytest.approx(duration, abs=tol_time)
    if wall is not None:
        # never more than was sent; less when the emulator stalled (a starved test process)
        assert 0.25 * wall < tau < wall + 0.02
    expected = w_T_c0 @ expm(_xi_hat(xi) * tau)
    assert np.linalg.norm(w_T_c1[:3, 3] - expected[:3, 3]) * 1000 < tol_mm
    angle = np.linalg.norm(rotation_log(expected[:3, :3].T @ w_T_c1[:3, :3]))
    assert math.degrees(angle) < 0.02
    return tau


# -- pure parts of the link --------------------------------------------------------------
def test_messages_round_trip_in_wire_units():
    ctl = EgmControllerCore(W_T_E0, now=0.0)
    sample = parse_egm_robot(ctl.robot_message(0.004))
    np.testing.assert_allclose(sample.base_T_tool, W_T_E0, atol=1e-12)
    np.testing.assert_allclose(sample.joints, np.radians([0, 0, 0, 0, 30, 0]))
    assert sample.mci_state == MCI_RUNNING and sample.rapid_running and sample.motors_on
    cmd = EgmCommand(W_T_E0, np.array([0.01, -0.02, 0.003]), np.array([0.1, 0.0, -0.2]))
    raw = egm_pb2.EgmSensor()
    raw.ParseFromString(build_egm_sensor(5, 20, cmd))
    assert raw.header.mtype == egm_pb2.EgmHeader.MSGTYPE_CORRECTION and raw.header.seqno == 5
    assert raw.planned.cartesian.pos.x == pytest.approx(600.0)       # mm
    np.testing.assert_allclose(raw.speedRef.cartesians.value,
                               [10.0, -20.0, 3.0, math.degrees(0.1), 0.0, math.degrees(-0.2)])
    back = parse_egm_sensor(build_egm_sensor(5, 20, cmd))
    np.testing.assert_allclose(back.base_T_tool, W_T_E0, atol=1e-12)


@pytest.mark.parametrize('junk', [b'', b'\x00' * 40, b'hello, robot', b'\xff' * 7,
                                  egm_pb2.EgmSensor().SerializeToString()])
def test_junk_is_not_an_egm_robot(junk):
    with pytest.raises(ValueError):
        parse_egm_robot(junk)


def test_packet_tracker_counts_loss_reorder_and_sessions():
    def s(seqno, tm, mci=MCI_RUNNING):
        return RobotSample(seqno, tm, np.eye(4), mci_state=mci)
    tr = PacketTracker(session_timeout=0.5)
    assert tr.update(s(1, 4), 0.0) == (True, True, 0.0)
    assert tr.update(s(2, 8), 0.004) == (False, True, pytest.approx(0.004))
    assert tr.update(s(5, 20), 0.016) == (False, True, pytest.approx(0.012))   # 2 lost
    assert tr.lost == 2
    assert tr.update(s(4, 16), 0.017)[:2] == (False, False)                      # late
    assert tr.update(s(6, 24, MCI_STOPPED), 0.02)[0] is False
    assert tr.update(s(7, 28), 0.024)[0] is True                                 # restarted
    assert tr.update(s(8, 32), 1.0)[0] is True                                   # silence
    assert tr.update(s(1, 4), 1.004)[0] is False      # small jump back: late, not restart
    assert tr.update(s(2000, 8000), 1.008)[1] is True
    assert tr.lost == 2                               # a jump ahead is no loss: a new session
    assert tr.update(s(1, 4), 1.012)[0] is True       # large jump back: controller restart


# -- over UDP ----------------------------------------------------------------------------
def test_twist_moves_the_emulated_robot(rig_factory):
    rig = rig_factory()
    wait_until(lambda: rig.link.stats().packets_sent > 10, 5.0, what='EGM packets')
    w_T_c0 = rig.ctl.base_T_flange @ E_T_C
    xi = np.array([0.01, -0.004, 0.006, 0.03, -0.02, 0.05])
    t0 = time.monotonic()
    rig.send_twist(xi, 0.6)
    duration = time.monotonic() - t0 + rig.core.limits.command_timeout
    rig.settle()
    w_T_c1 = rig.ctl.base_T_flange @ E_T_C
    # the accel ramp costs v / (2 a) = 10 ms; scheduling noise a few cycles
    _check_camera_motion(w_T_c0, w_T_c1, xi, rig.active_time(xi), tol_mm=0.05, tol_time=0.01,
                         wall=duration)
    st = rig.link.stats()
    assert st.packets_sent == st.packets_received > 100 and st.sessions == 1
    assert st.packets_foreign == st.packets_malformed == 0
    assert 0.0035 < st.cycle_time < 0.01        # 4 ms; a loaded machine drops some


def test_timeout_stops_the_robot_within_the_bound(rig_factory):
    rig = rig_factory()
    wait_until(lambda: rig.link.stats().packets_sent > 10, 5.0, what='EGM packets')
    v = 0.02
    t_last = rig.send_twist([v, 0.0, 0.0, 0.0, 0.0, 0.0], 0.3)
    p_last = rig.ctl.base_T_flange[:3, 3].copy()
    rig.settle()
    timeout = rig.core.limits.command_timeout
    # the robot can rest before the bound (its stop decelerates from the last twist's
    # refresh, up to one period before t_last): wait for cycles past the bound
    bound = t_last + timeout + 3 * 0.004
    wait_until(lambda: sum(t > bound for t, _, _ in rig.log) >= 5, 5.0,
               what='EGM cycles past the stale bound')
    late = [c for t, _, c in rig.log if t > bound]
    assert late and all(c.stale and not np.any(c.linear_velocity) for c in late)
    first_stale = min(t for t, _, c in rig.log if t > t_last and c.stale)
    assert first_stale - t_last <= timeout + 3 * 0.004 + 0.005
    # after the last twist: the timeout, <= 3 cycles, the controller's lag, its 1/k
    travel = np.linalg.norm(rig.ctl.base_T_flange[:3, 3] - p_last)
    assert travel <= v * (timeout + 3 * 0.004 + 0.03 + 1 / 20.0) + 0.5e-3


def test_limits_and_workspace_hold_under_random_twists_over_udp(rig_factory):
    lim = EgmLimits(workspace_half_extent=(0.01, 0.01, 0.01), max_rotation=math.radians(3))
    rig = rig_factory(limits=lim)
    wait_until(lambda: rig.link.stats().packets_sent > 10, 5.0, what='EGM packets')
    anchor = rig.core.anchor_pose
    rng = np.random.default_rng(11)
    worst = [0.0, 0.0]
    for _ in range(8):
        rig.send_twist(rng.uniform(-0.2, 0.2, 6), rng.uniform(0.05, 0.2))
        T = rig.ctl.base_T_tool
        worst[0] = max(worst[0], np.max(np.abs(T[:3, 3] - anchor[:3, 3])))
        worst[1] = max(worst[1], np.linalg.norm(rotation_log(T[:3, :3] @ anchor[:3, :3].T)))
    rig.settle()
    commands = [c for _, _, c in rig.log if c is not None]
    assert max(np.linalg.norm(c.linear_velocity) for c in commands) <= \
        lim.max_linear_speed * 1.0001
    assert max(np.linalg.norm(c.angular_velocity) for c in commands) <= \
        lim.max_angular_speed * 1.0001
    assert any('workspace' in c.reasons for c in commands)
    # box + overshoot: the reference stops at the wall, the robot only a lag later
    lag = EgmControllerConfig().lag + 2 * 0.004
    assert worst[0] <= 0.01 + lim.max_linear_speed * lag + 0.5e-3
    assert worst[1] <= math.radians(3) + lim.max_angular_speed * lag + math.radians(0.1)


def test_loss_and_jitter_keep_the_session_running(rig_factory):
    rig = rig_factory(loss=0.2, jitter=0.05)
    wait_until(lambda: rig.link.stats().packets_sent > 50, 5.0, what='EGM packets')
    w_T_c0 = rig.ctl.base_T_flange @ E_T_C
    xi = np.array([0.0, 0.01, -0.005, 0.0, 0.03, 0.0])
    t0 = time.monotonic()
    rig.send_twist(xi, 1.0)
    duration = time.monotonic() - t0 + rig.core.limits.command_timeout
    rig.settle(timeout=5.0)
    w_T_c1 = rig.ctl.base_T_flange @ E_T_C
    _check_camera_motion(w_T_c0, w_T_c1, xi, rig.active_time(xi), tol_mm=0.1, tol_time=0.02,
                         wall=duration)
    st = rig.link.stats()
    assert rig.ctl.sessions == 1 and rig.ctl.comm_timeouts == 0 and rig.ctl.running
    assert st.sessions == 1
    assert st.packets_lost > 0 and st.packets_sent == st.packets_received


def test_controller_restart_is_survived(rig_factory):
    rig = rig_factory()
    wait_until(lambda: rig.link.stats().packets_sent > 10, 5.0, what='EGM packets')
    rig.send_twist([0.01, 0.0, 0.0, 0.0, 0.0, 0.0], 0.2)
    rig.server.stop()                                   # the controller goes away ...
    wait_until(lambda: not rig.link.connected(), 3.0, what='the link to time out')
    moved = _pose([0.1, 0.2, -0.3], [0.2, 0.3, 0.4]) @ W_T_E0
    rig.start_controller(moved)                         # ... and comes back elsewhere
    wait_until(lambda: rig.link.stats().sessions == 2, 5.0, what='a second session')
    np.testing.assert_allclose(rig.core.anchor_pose, moved, atol=1e-9)
    w_T_c0 = rig.ctl.base_T_flange @ E_T_C
    xi = np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0])
    since = len(rig.log)
    t0 = time.monotonic()
    rig.send_twist(xi, 0.4)
    duration = time.monotonic() - t0 + rig.core.limits.command_timeout
    rig.settle()
    _check_camera_motion(w_T_c0, rig.ctl.base_T_flange @ E_T_C, xi, rig.active_time(xi, since),
                         tol_mm=0.05, tol_time=0.01, wall=duration)


def test_foreign_sender_and_junk_are_ignored(rig_factory):
    rig = rig_factory(controller_port='server')
    wait_until(lambda: rig.link.stats().packets_sent > 10, 5.0, what='EGM packets')
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(('127.0.0.1', 0))
    try:
        other = EgmControllerCore(np.eye(4), now=0.0)
        for i in range(20):
            intruder.sendto(other.robot_message(0.004 * i), ('127.0.0.1', rig.link.port))
            intruder.sendto(b'\x08\x01junk' * i, ('127.0.0.1', rig.link.port))
        wait_until(lambda: rig.link.stats().packets_foreign >= 40, 3.0,
                   what='40 foreign packets counted')
        ready, _, _ = select.select([intruder], [], [], 0.2)
        assert not ready, 'the bridge answered a foreign sender'
        # junk from the controller's own address and port is counted as malformed
        for i in range(10):
            rig.server.send_raw(b'\xff\x00' * (i + 1))
        wait_until(lambda: rig.link.stats().packets_malformed >= 10, 3.0,
                   what='10 malformed packets counted')
    finally:
        intruder.close()
    # the session went on undisturbed and still servos
    x0 = rig.ctl.base_T_tool[0, 3]
    rig.send_twist([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.05)
    assert rig.link.stats().sessions == 1 and rig.ctl.sessions == 1
    assert rig.ctl.base_T_tool[0, 3] == pytest.approx(x0, abs=1e-6)
    base_x = rig.ctl.base_T_tool[:3, 3].copy()
    rig.send_twist([0.01, 0.0, 0.0, 0.0, 0.0, 0.0], 0.2)
    rig.settle()
    assert np.linalg.norm(rig.ctl.base_T_tool[:3, 3] - base_x) > 0.002


def test_a_second_valid_controller_on_loopback_is_ignored(rig_factory):
    """controller_port 0: the first controller pins the session; a second one is dropped.

    The intruder is a full emulated controller on another port of 127.0.0.1 streaming
    valid EgmRobot packets at 250 Hz from a pose 5 mm away. The pinned controller must
    move by the commanded displacement (within 1 %), the intruder's packets must be
    counted as foreign and none answered.
    """
    rig = rig_factory()
    wait_until(lambda: rig.link.stats().packets_sent > 10, 5.0, what='EGM packets')
    assert rig.link.controller == rig.server.address
    intruder_core = EgmControllerCore(_pose([0, 0, 0], [0.005, 0, 0]) @ W_T_E0,
                                      now=time.monotonic())
    intruder = EgmControllerServer(intruder_core, remote_port=rig.link.port).start()
    try:
        wait_until(lambda: rig.link.stats().packets_foreign > 50, 5.0,
                   what='the intruder streaming')
        np.testing.assert_allclose(rig.core.reference, rig.ctl.base_T_tool, atol=1e-6)
        w_T_c0 = rig.ctl.base_T_flange @ E_T_C
        p0 = rig.ctl.base_T_tool[:3, 3].copy()
        xi = np.array([0.01, -0.004, 0.006, 0.03, -0.02, 0.05])
        since = len(rig.log)
        rig.send_twist(xi, 0.5)
        rig.settle()
        # the robot went exactly where the bridge's speeds took it (no jump of the
        # reference: a foreign packet that re-anchored would add one) ...
        moved = rig.ctl.base_T_tool[:3, 3] - p0
        commanded = rig.commanded_displacement(since)
        err = np.linalg.norm(moved - commanded)
        assert err <= 0.01 * np.linalg.norm(commanded), (err, commanded)
        # ... and that is the twist's motion (the same bounds as the single-controller test)
        _check_camera_motion(w_T_c0, rig.ctl.base_T_flange @ E_T_C, xi, rig.active_time(xi, since),
                             tol_mm=0.05, tol_time=0.01)
        foreign = rig.link.stats().packets_foreign
    finally:
        intruder.stop()
    st = rig.link.stats()
    assert intruder.received == 0, 'the bridge answered the intruder'
    assert foreign >= 0.5 * intruder.sent and st.packets_foreign <= intruder.sent
    assert st.last_foreign == intruder.address and st.controller == rig.server.address
    assert st.sessions == 1 and rig.ctl.sessions == 1
    assert st.packets_lost <= 0.05 * st.packets_received
    assert st.packets_sent == st.packets_received


def test_an_error_in_one_cycle_does_not_stop_the_link(rig_factory):
    rig = rig_factory()
    wait_until(lambda: rig.link.stats().packets_sent > 10, 5.0, what='EGM packets')
    step, failures = rig.core.step, []

    def flaky(*args):
        if len(failures) < 3:
            failures.append(1)
            raise RuntimeError('injected fault')
        return step(*args)
    rig.core.step = flaky
    rig.core.set_twist([0.0] * 6, time.monotonic())
    sent = rig.link.stats().packets_sent
    wait_until(lambda: rig.link.stats().packets_sent > sent + 50, 5.0,
               what='answers after the faults')
    assert rig.link.stats().packets_malformed == 3
    assert 'injected fault' in rig.link.last_error


def test_an_unseen_move_between_sessions_re_anchors_instead_of_pulling_back():
    """A controller that jumps and restarts EGM with no stopped packet in between."""
    core = EgmBridgeCore(E_T_C)
    link = EgmBridgeLink(core, port=0)
    try:
        ctl = EgmControllerCore(W_T_E0, now=0.0)
        t = 0.0
        for _ in range(10):
            t += 0.004
            ctl.step(t)
            link.handle(ctl.robot_message(t), ('127.0.0.1', 9), t)
        assert link.stats().sessions == 1
        moved = _pose([0.0, 0.0, 0.2], [0.03, 0.0, 0.0]) @ W_T_E0
        ctl.move_to(moved, t)
        ctl.start_session(t)                   # no stopped cycle: invisible to the bridge
        for _ in range(3):
            t += 0.004
            ctl.step(t)
            link.handle(ctl.robot_message(t), ('127.0.0.1', 9), t)
        assert link.stats().sessions == 2 and 're-anchored' in link.last_event
        np.testing.assert_allclose(core.reference, moved, atol=1e-9)
    finally:
        link.stop()
