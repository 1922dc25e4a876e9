"""egm_link's session pinning and loss counting, without sockets (EgmLinkCore, fake clock).

Two emulated controllers (slvs_sim's EgmControllerCore) send real EgmRobot packets to one
`EgmLinkCore` from two fake source addresses; the answers the link gives back go to the
controller they are addressed to. Time is simulated: every bound here is exact up to the
4 ms cycle.
"""

import math

import numpy as np
import pytest
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation
from slvs_servo.egm_core import EgmBridgeCore, EgmLimits
from slvs_servo.egm_link import EgmLinkCore, format_address
from slvs_sim.egm_controller import EgmControllerCore, parse_egm_sensor

CYCLE = 0.004
CONTROLLER = ('127.0.0.1', 40001)
INTRUDER = ('127.0.0.1', 40002)


def _pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


E_T_C = _pose([0.4, -0.6, 0.9], [0.05, -0.02, 0.12])
W_T_E0 = _pose([2.5, 0.3, -0.4], [0.5, -0.1, 0.35])
# the attack: a valid EgmRobot of a robot standing 5 mm away (505 mm vs 500 mm)
W_T_E_FOREIGN = _pose([0.0, 0.0, 0.0], [0.005, 0.0, 0.0]) @ W_T_E0


def _twist_matrix(xi):
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


class Cell:
    """A link core, its pinned controller and any number of other senders, in fake time."""

    def __init__(self, limits=None, **link_kwargs):
        self.t = 0.0
        self.core = EgmBridgeCore(E_T_C, limits=limits)
        self.link = EgmLinkCore(self.core, clock=lambda: self.t, **link_kwargs)
        self.senders = {}          # address -> EgmControllerCore
        self.answers = {}          # address -> number of answers sent there

    def add(self, addr, w_T_e):
        self.senders[addr] = EgmControllerCore(w_T_e, now=self.t)
        self.answers[addr] = 0
        return self.senders[addr]

    def send(self, addr, data=None):
        """One datagram from `addr` (its controller's next EgmRobot unless `data`)."""
        ctl = self.senders.get(addr)
        if data is None:
            data = ctl.robot_message(self.t)
        reply = self.link.receive(data, addr, self.t)
        if reply is None:
            return None
        self.link.answered(True, self.t)
        assert reply.address == addr
        self.answers[addr] += 1
        if ctl is not None:
            ctl.receive(parse_egm_sensor(reply.data), self.t)
        return reply

    def cycle(self, order=None, twist=None):
        self.t += CYCLE
        if twist is not None:
            self.core.set_twist(twist, self.t)
        for addr in (order or list(self.senders)):
            self.senders[addr].step(self.t)
            self.send(addr)

    def run(self, duration, order=None, twist=None):
        for _ in range(int(round(duration / CYCLE))):
            self.cycle(order, twist)


def test_a_second_valid_sender_is_ignored_and_the_controller_moves_as_commanded():
    limits = EgmLimits(max_linear_acceleration=1e6, max_angular_acceleration=1e6)
    cell = Cell(limits=limits)
    ctl = cell.add(CONTROLLER, W_T_E0)
    cell.run(0.02, order=[CONTROLLER])                       # the controller opens the session
    assert cell.link.controller == CONTROLLER
    cell.add(INTRUDER, W_T_E_FOREIGN)
    # the intruder's first packet has seqno 1 and a pose 5 mm away: once, then every cycle
    cell.run(0.2)
    ref = cell.core.reference
    np.testing.assert_allclose(ref, ctl.base_T_tool, atol=1e-12)       # nothing moved
    w_T_c0 = ctl.base_T_flange @ E_T_C
    xi = np.array([0.01, -0.004, 0.006, 0.03, -0.02, 0.05])
    cell.run(0.5, twist=xi)
    cell.run(0.4)                                               # stale: hold and settle
    w_T_c1 = ctl.base_T_flange @ E_T_C
    commanded = expm(_twist_matrix(xi) * (0.5 + limits.command_timeout))
    moved = np.linalg.inv(w_T_c0) @ w_T_c1
    err = np.linalg.norm(moved[:3, 3] - commanded[:3, 3])
    assert err <= 0.01 * np.linalg.norm(commanded[:3, 3])                # within 1 %
    log = np.real(logm(moved))
    angle = np.linalg.norm([log[2, 1], log[0, 2], log[1, 0]])
    assert angle == pytest.approx(np.linalg.norm(xi[3:]) * 0.6, rel=0.01)
    st = cell.link.stats()
    assert cell.answers[INTRUDER] == 0
    assert st.packets_foreign == int(round(1.1 / CYCLE)) == cell.senders[INTRUDER]._seqno
    assert st.last_foreign == INTRUDER and st.controller == CONTROLLER
    assert st.sessions == 1 and st.packets_lost == 0
    assert st.packets_received == st.packets_sent == cell.answers[CONTROLLER]
    # the intruder itself was never commanded: it holds where it stands
    np.testing.assert_allclose(cell.senders[INTRUDER].base_T_tool, W_T_E_FOREIGN, atol=1e-12)


def test_one_foreign_packet_first_in_a_cycle_neither_reanchors_nor_moves():
    """The issue's single packet (seqno 1, 5 mm off) arriving just before the controller's."""
    cell = Cell()
    ctl = cell.add(CONTROLLER, W_T_E0)
    cell.run(0.1, order=[CONTROLLER])
    intruder = EgmControllerCore(W_T_E_FOREIGN, now=cell.t)
    assert cell.send(INTRUDER, intruder.robot_message(cell.t)) is None
    cell.run(0.1, order=[CONTROLLER])
    np.testing.assert_allclose(cell.core.reference, W_T_E0, atol=1e-12)
    np.testing.assert_allclose(ctl.base_T_tool, W_T_E0, atol=1e-12)
    assert cell.link.stats().sessions == 1 and cell.link.stats().packets_foreign == 1


def test_configured_port_and_address_filter_before_any_pin():
    cell = Cell(controller_address='192.168.125.1', controller_port=40001)
    cell.add(('192.168.125.1', 40001), W_T_E0)
    cell.add(('192.168.125.7', 40001), W_T_E_FOREIGN)        # another host
    cell.add(('192.168.125.1', 40009), W_T_E_FOREIGN)        # the controller, another port
    cell.run(0.1)
    st = cell.link.stats()
    assert st.controller == ('192.168.125.1', 40001) and st.packets_foreign == 50
    assert cell.answers[('192.168.125.7', 40001)] == cell.answers[('192.168.125.1', 40009)] == 0
    # before any pin the first valid sender wins; junk does not pin
    cell = Cell()
    assert cell.send(INTRUDER, b'\x08\x01junk') is None
    assert cell.link.controller is None and cell.link.stats().packets_malformed == 1
    cell.add(CONTROLLER, W_T_E0)
    cell.run(0.02)
    assert cell.link.controller == CONTROLLER


def test_the_pin_is_released_after_silence_and_a_restart_is_recognised():
    cell = Cell(session_timeout=0.5)
    ctl = cell.add(CONTROLLER, W_T_E0)
    cell.run(0.2)
    assert cell.link.connected(cell.t)
    # a controller restart on the pinned address and port: seqno back to 1, at once
    restarted = EgmControllerCore(W_T_E_FOREIGN, now=cell.t)
    cell.senders[CONTROLLER] = restarted
    cell.run(0.02)
    st = cell.link.stats()
    assert st.sessions == 2 and st.controller == CONTROLLER
    np.testing.assert_allclose(cell.core.anchor_pose, W_T_E_FOREIGN, atol=1e-12)
    # the controller goes silent; another port of its address is foreign until the pin
    # has expired (session_timeout), then it pins and starts a session of its own
    del cell.senders[CONTROLLER]
    new_port = ('127.0.0.1', 40077)
    cell.add(new_port, ctl.base_T_flange)
    cell.run(0.48)
    assert cell.answers[new_port] == 0 and cell.link.controller == CONTROLLER
    assert not cell.link.connected(cell.t + 0.03)
    cell.run(0.04)
    st = cell.link.stats()
    assert st.controller == new_port and st.sessions == 3 and cell.answers[new_port] > 0
    assert 'released' in ' '.join(text for _, text in cell.link.events)
    # an explicit release (any thread): the next accepted packet pins anew
    cell.link.release_pin()
    cell.add(CONTROLLER, W_T_E0)
    cell.run(0.02, order=[CONTROLLER, new_port])
    assert cell.link.controller == CONTROLLER and cell.answers[new_port] > 0
    assert format_address(cell.link.controller) == '127.0.0.1:40001'


def test_lost_packets_count_gaps_and_never_jump():
    cell = Cell()
    ctl = cell.add(CONTROLLER, W_T_E0)
    cell.run(0.04)
    for gap in (2, 5):                                         # 1 + 4 packets lost
        for _ in range(gap - 1):
            ctl.robot_message(cell.t)                          # sent, never arrives
        cell.run(CYCLE)
    assert cell.link.stats().packets_lost == 5
    # a forward jump no loss can explain (2**31 - 1: the wrap-around half) and one that a
    # restart with a large seqno would give: a new session each, no loss added
    for jump in (0x7FFFFFFF, 5000):
        ctl._seqno = (ctl._seqno + jump) & 0xFFFFFFFF
        cell.run(0.02)
    st = cell.link.stats()
    assert st.packets_lost == 5 and st.sessions == 3
    # foreign packets never touch the count, whatever their seqno
    other = cell.add(INTRUDER, W_T_E0)
    other._seqno = 0x7FFFFFF0
    cell.run(0.1)
    assert cell.link.stats().packets_lost == 5 and cell.link.stats().sessions == 3
    assert math.isfinite(cell.link.stats().cycle_time)
