"""EGM controller emulator: wire format with abb-robot-client, timing, lag, sessions, MoveL."""

import math
import socket
import time

from abb_robot_client._egm_protobuf import egm_pb2
from abb_robot_client.egm import EGM
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_bringup.testing import wait_until
from slvs_sim.egm_controller import EgmControllerConfig, EgmControllerCore, MOVING
from slvs_sim.egm_controller import parse_egm_sensor, RUNNING, SensorSample, STOPPED
from slvs_sim.egm_server import EgmControllerServer

CYCLE = 0.004


def _pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


W_T_E0 = _pose([0.3, -2.0, 0.5], [0.6, -0.1, 0.35])


def _ref(T, v=None, w=None):
    return SensorSample(1, 0, T, None if v is None else np.asarray(v, float),
                        None if w is None else np.asarray(w, float))


def _run(ctl, t0, t1, feed=None):
    """Step the core cycle by cycle from t0 to t1, feeding `feed(t)` (a sample or None)."""
    t = t0
    while t < t1 - 1e-12:
        t += CYCLE
        ctl.step(t)
        if feed is not None:
            s = feed(t)
            if s is not None:
                ctl.receive(s, t)
    return t


def _egm_client():
    """abb-robot-client's EGM class, on a socket bound to 127.0.0.1 (its own binds '')."""
    egm = EGM.__new__(EGM)
    egm.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    egm.socket.bind(('127.0.0.1', 0))
    egm.send_sequence_number, egm.egm_addr, egm.count = 0, None, 0
    return egm


def test_robot_message_fields_units_seqno_and_tm():
    ctl = EgmControllerCore(W_T_E0, now=10.0)
    msgs = []
    for k in range(1, 6):
        ctl.step(10.0 + k * CYCLE)
        m = egm_pb2.EgmRobot()
        m.ParseFromString(ctl.robot_message(10.0 + k * CYCLE))
        msgs.append(m)
    assert [m.header.seqno for m in msgs] == [1, 2, 3, 4, 5]
    assert [m.header.tm for m in msgs] == [4, 8, 12, 16, 20]
    m = msgs[-1]
    assert m.header.mtype == egm_pb2.EgmHeader.MSGTYPE_DATA
    assert m.mciState.state == egm_pb2.EgmMCIState.MCI_RUNNING
    assert m.motorState.state == egm_pb2.EgmMotorState.MOTORS_ON
    assert m.rapidExecState.state == egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
    p, q = m.feedBack.cartesian.pos, m.feedBack.cartesian.orient
    np.testing.assert_allclose([p.x, p.y, p.z], W_T_E0[:3, 3] * 1000.0)          # mm
    R = Rotation.from_quat([q.u1, q.u2, q.u3, q.u0]).as_matrix()                 # u0 = w
    np.testing.assert_allclose(R, W_T_E0[:3, :3], atol=1e-12)
    assert list(m.feedBack.joints.joints) == [0, 0, 0, 0, 30, 0]                 # deg
    assert m.planned.HasField('cartesian')


def test_both_directions_with_the_abb_robot_client_egm_class():
    egm = _egm_client()
    ctl = EgmControllerCore(W_T_E0, now=time.monotonic())
    server = EgmControllerServer(ctl, remote_port=egm.socket.getsockname()[1]).start()
    try:
        ok, state = egm.receive_from_robot(2.0)
        assert ok and state.rapid_running and state.motors_on
        np.testing.assert_allclose(state.cartesian[0], W_T_E0[:3, 3] * 1000.0, atol=1e-9)
        pos = state.cartesian[0] + [5.0, 0.0, 0.0]                            # +5 mm in x
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            if egm.receive_from_robot(0.1)[0]:
                assert egm.send_to_robot_cart(pos, state.cartesian[1], [0.0] * 6)
        wait_until(lambda: abs(ctl.base_T_tool[0, 3] * 1000 - pos[0]) < 0.01, 3.0,
                   what='the robot at the commanded position')
        assert server.received > 10 and server.malformed == 0
    finally:
        server.stop()
        egm.close()


def test_udp_rate_and_sequence():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(('127.0.0.1', 0))
    rx.settimeout(2.0)
    ctl = EgmControllerCore(W_T_E0, now=time.monotonic())
    server = EgmControllerServer(ctl, remote_port=rx.getsockname()[1]).start()
    try:
        got = []
        for _ in range(100):
            m = egm_pb2.EgmRobot()
            m.ParseFromString(rx.recvfrom(65536)[0])
            got.append((time.monotonic(), m.header.seqno, m.header.tm))
    finally:
        server.stop()
        rx.close()
    seq = np.array([g[1] for g in got])
    tm = np.array([g[2] for g in got])
    assert np.all(np.diff(seq) == 1)
    assert np.all(np.diff(tm) % 4 == 0) and np.median(np.diff(tm)) == 4
    interval = (got[-1][0] - got[0][0]) / (len(got) - 1)
    assert 0.0035 < interval < 0.008         # 250 Hz, with slack for a starved test process


def test_reference_acts_after_the_lag_with_first_order_response():
    cfg = EgmControllerConfig(lag=0.03, position_gain=20.0)
    ctl = EgmControllerCore(np.eye(4), cfg, now=0.0)
    target = _pose([0, 0, 0], [0.001, 0.0, 0.0])
    ctl.receive(_ref(target), 0.0)
    _run(ctl, 0.0, 0.028)
    assert ctl.base_T_tool[0, 3] == 0.0                     # nothing before the lag
    _run(ctl, 0.028, 0.03 + 1 / 20.0)
    # after one time constant 1 - 1/e of the step (within 6 %: the lag is sampled at the
    # 4 ms cycle and the motion integrated by Euler steps with k dt = 0.08)
    assert ctl.base_T_tool[0, 3] == pytest.approx(0.001 * (1 - math.exp(-1)), rel=0.06)
    _run(ctl, 0.08, 0.6)
    assert ctl.base_T_tool[0, 3] == pytest.approx(0.001, abs=1e-8)


def test_speed_reference_is_reused_until_the_comm_timeout():
    """Pure speed control: the last speedRef keeps the robot moving, then 41822 stops it."""
    cfg = EgmControllerConfig(pos_corr_gain=0.0, comm_timeout=0.5, auto_restart=False)
    ctl = EgmControllerCore(np.eye(4), cfg, now=0.0)
    ctl.receive(_ref(None, [0.01, 0.0, 0.0], [0.0, 0.0, 0.0]), 0.0)
    _run(ctl, 0.0, 0.4)
    assert ctl.running
    # moving from the lag on, to within the one cycle the lag is sampled at
    assert ctl.base_T_tool[0, 3] == pytest.approx(0.01 * (0.4 - cfg.lag), abs=0.01 * CYCLE)
    _run(ctl, 0.4, 0.52)
    assert ctl.session == STOPPED and ctl.end_reason == 'comm_timeout'
    x = ctl.base_T_tool[0, 3]
    _run(ctl, 0.52, 1.0)
    assert ctl.base_T_tool[0, 3] == x                       # EGM_STOP_HOLD


def test_comm_timeout_fires_on_time_and_the_session_restarts():
    cfg = EgmControllerConfig(comm_timeout=0.2, restart_delay=0.1)
    ctl = EgmControllerCore(W_T_E0, cfg, now=0.0)
    _run(ctl, 0.0, 0.1, feed=lambda t: _ref(W_T_E0))
    t = _run(ctl, 0.1, 0.1 + 0.2 - CYCLE)
    assert ctl.running
    t = _run(ctl, t, 0.1 + 0.2 + 2 * CYCLE)
    assert ctl.session == STOPPED and ctl.comm_timeouts == 1
    assert any('41822' in text for _, text in ctl.events)
    m = egm_pb2.EgmRobot()
    m.ParseFromString(ctl.robot_message(t))
    assert m.mciState.state == egm_pb2.EgmMCIState.MCI_STOPPED
    _run(ctl, t, t + 0.1 + CYCLE)
    assert ctl.running and ctl.sessions == 2


def test_cond_time_convergence_ends_the_session():
    cfg = EgmControllerConfig(cond_time=0.3, auto_restart=False)
    ctl = EgmControllerCore(np.eye(4), cfg, now=0.0)
    target = _pose([0, 0, 0.01], [0.002, 0.0, 0.0])
    t = _run(ctl, 0.0, 0.08, feed=lambda t: _ref(target))
    assert ctl.running and not ctl.converged
    converged_at = None
    while ctl.running and t < 2.0:
        t = _run(ctl, t, t + CYCLE, feed=lambda t: _ref(target))
        if ctl.converged and converged_at is None:
            converged_at = t
    assert ctl.end_reason == 'converged'
    assert t - converged_at == pytest.approx(0.3, abs=2 * CYCLE)
    np.testing.assert_allclose(ctl.base_T_tool[:3, 3], target[:3, 3], atol=cfg.convergence_linear)


def test_egm_stop_holds_until_the_next_move_even_with_auto_restart():
    cfg = EgmControllerConfig(restart_delay=0.05, auto_restart=True)
    ctl = EgmControllerCore(W_T_E0, cfg, now=0.0)
    assert ctl.running and ctl.sessions == 1
    ctl.stop_session(0.0, 'EGMStop', restart=False)
    assert ctl.session == STOPPED and ctl.end_reason == 'EGMStop'
    t = _run(ctl, 0.0, 1.0)
    assert ctl.session == STOPPED and ctl.sessions == 1       # no RAPID retry after EGMStop
    np.testing.assert_allclose(ctl.base_T_flange, W_T_E0, atol=1e-12)
    target = _pose([0.0, 0.05, 0.0], [0.0, 0.01, 0.0]) @ W_T_E0
    ctl.move_to(target, t)
    _run(ctl, t, t + 0.05 + 4 * CYCLE)
    assert ctl.running and ctl.sessions == 2
    # a plain stop (e.g. from a fault) restarts as auto_restart says
    ctl.stop_session(t + 0.1, 'fault')
    _run(ctl, t + 0.1, t + 0.1 + 0.05 + 2 * CYCLE)
    assert ctl.running and ctl.sessions == 3


def test_move_to_jumps_or_moves_at_speed_then_starts_a_session():
    ctl = EgmControllerCore(W_T_E0, EgmControllerConfig(restart_delay=0.1), now=0.0)
    target = _pose([0.1, 0.0, 0.0], [0.01, 0.02, 0.0]) @ W_T_E0
    ctl.move_to(target, 0.0)
    np.testing.assert_allclose(ctl.base_T_flange, target, atol=1e-12)
    # even after a jump the stream shows EGM stopped before the new session starts
    m = egm_pb2.EgmRobot()
    m.ParseFromString(ctl.robot_message(0.0))
    assert ctl.session == STOPPED and m.mciState.state == egm_pb2.EgmMCIState.MCI_STOPPED
    t = _run(ctl, 0.0, 0.1 - CYCLE)
    assert ctl.session == STOPPED
    t = _run(ctl, t, 0.1 + CYCLE)
    assert ctl.running and ctl.sessions == 2
    back = W_T_E0
    ctl.move_to(back, t, linear_speed=0.1, angular_speed=1.0)     # 22.4 mm at 0.1 m/s
    assert ctl.session == MOVING
    t1 = _run(ctl, t, t + 0.2)
    assert ctl.session == MOVING
    t1 = _run(ctl, t1, t + math.hypot(0.01, 0.02) / 0.1 + CYCLE)
    assert ctl.session == STOPPED
    np.testing.assert_allclose(ctl.base_T_flange, back, atol=1e-9)
    _run(ctl, t1, t1 + 0.1 + CYCLE)
    assert ctl.running and ctl.sessions == 3


def test_tool_frame_and_bad_inputs():
    e_T_tool = _pose([0.0, 0.0, 0.5], [0.0, 0.0, 0.2])
    ctl = EgmControllerCore(W_T_E0, EgmControllerConfig(e_T_tool=e_T_tool), now=0.0)
    np.testing.assert_allclose(ctl.base_T_tool, W_T_E0 @ e_T_tool, atol=1e-12)
    np.testing.assert_allclose(ctl.base_T_flange, W_T_E0, atol=1e-12)
    with pytest.raises(ValueError, match='EgmSensor'):
        parse_egm_sensor(b'\xff\xff\xff')
    bad = egm_pb2.EgmSensor()
    bad.header.seqno = 1
    bad.speedRef.cartesians.value.extend([1.0, 2.0])
    with pytest.raises(ValueError, match='6 finite values'):
        parse_egm_sensor(bad.SerializeToString())
    with pytest.raises(ValueError, match='comm_timeout'):
        EgmControllerConfig(comm_timeout=0.0)
    with pytest.raises(ValueError, match='non-negative'):
        ctl.move_to(W_T_E0, 0.0, linear_speed=-1.0, angular_speed=1.0)
    assert ctl.session == RUNNING


def test_loss_and_jitter_impair_the_link():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(('127.0.0.1', 0))
    rx.settimeout(2.0)
    ctl = EgmControllerCore(W_T_E0, now=time.monotonic())
    server = EgmControllerServer(ctl, remote_port=rx.getsockname()[1], loss=0.2, jitter=0.05,
                                 seed=1).start()
    try:
        seqs = []
        for _ in range(150):
            m = egm_pb2.EgmRobot()
            m.ParseFromString(rx.recvfrom(65536)[0])
            seqs.append(m.header.seqno)
    finally:
        server.stop()
        rx.close()
    span = max(seqs) - min(seqs) + 1
    assert 0.6 < len(set(seqs)) / span < 0.95                    # about 20 % lost
    assert np.any(np.diff(seqs) < 0)                             # and reordered


def test_one_clock_an_event_later_than_the_core_advances_it_first():
    """A MoveL stamped after the core's time never runs backwards (the old two-clock bug).

    The cycle thread steps on its tick times; a caller's clock read a little later than
    the last tick used to start the MoveL in the core's future, and the next tick then
    interpolated at s < 0 (Slerp raised, the emulator's thread died).
    """
    ctl = EgmControllerCore(W_T_E0, now=0.0)
    ctl.step(CYCLE)
    target = _pose([0.0, 0.0, 0.1], [0.0, 0.02, 0.0]) @ W_T_E0
    ctl.move_to(target, 2.4 * CYCLE, linear_speed=0.2, angular_speed=1.0)   # between ticks
    assert ctl.time == pytest.approx(2.4 * CYCLE) and ctl.session == MOVING
    tms, ys = [], []
    for k in range(2, 120):                       # ticks, the first one behind the event
        ctl.step(k * CYCLE)
        m = egm_pb2.EgmRobot()
        m.ParseFromString(ctl.robot_message(k * CYCLE))
        tms.append(m.header.tm)
        ys.append(ctl.base_T_flange[1, 3] - W_T_E0[1, 3])
    assert np.all(np.diff(tms) >= 0)                             # time never runs back
    d = target[1, 3] - W_T_E0[1, 3]
    ys = np.array(ys) / d                       # the fraction of the MoveL done, 0 -> 1
    assert np.all(np.diff(ys) >= -1e-12) and 0.0 <= ys[0] and ys[-1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match='finite'):
        ctl.step(math.nan)


def test_server_runs_rapid_instructions_on_its_cycle_grid():
    """move_to through the server: queued to the cycle thread, tm stays on the 4 ms grid."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(('127.0.0.1', 0))
    rx.settimeout(2.0)
    ctl = EgmControllerCore(W_T_E0, EgmControllerConfig(restart_delay=0.02),
                            now=time.monotonic())
    server = EgmControllerServer(ctl, remote_port=rx.getsockname()[1]).start()
    target = _pose([0.0, 0.0, 0.0], [0.0, 0.02, 0.0]) @ W_T_E0
    try:
        rx.recvfrom(65536)
        done = server.move_to(target, linear_speed=0.2, angular_speed=1.0)
        done.result(timeout=2.0)                                   # ran in the cycle thread
        got, moved = [], False         # (packets sent before the MoveL may still be queued)
        while not (moved and got[-1].mciState.state == egm_pb2.EgmMCIState.MCI_RUNNING):
            m = egm_pb2.EgmRobot()
            m.ParseFromString(rx.recvfrom(65536)[0])
            got.append(m)
            moved = moved or m.mciState.state == egm_pb2.EgmMCIState.MCI_STOPPED
            assert len(got) < 2000, 'no session after the MoveL'
        with pytest.raises(ValueError, match='non-negative'):
            server.move_to(target, linear_speed=-1.0).result(timeout=2.0)
        server.stop_session('EGMStop', restart=False).result(timeout=2.0)
        assert ctl.session == STOPPED and ctl.end_reason == 'EGMStop'
    finally:
        server.stop()
        rx.close()
    tm = np.array([m.header.tm for m in got])
    assert np.all(np.diff(tm) > 0) and np.all(np.diff(tm) % 4 == 0)
    y = np.array([m.feedBack.cartesian.pos.y for m in got]) - W_T_E0[1, 3] * 1000.0
    assert np.all(np.diff(y) >= -1e-9) and y[-1] == pytest.approx(20.0)
    assert server.move_to(W_T_E0).exception(timeout=1.0) is None   # stopped: runs at once
