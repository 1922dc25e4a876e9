"""The PC side of ABB EGM over UDP: parse EgmRobot, answer with EgmSensor, keep the counts.

Messages are abb-robot-client's generated protobuf classes
(`abb_robot_client._egm_protobuf.egm_pb2`); nothing here is hand-written protobuf.
Wire units: millimetres, degrees, quaternions [u0 = w, u1 = x, u2 = y, u3 = z]. Everything
leaving this module is SI (m, rad, s, 4 x 4 poses).

The controller sends first; the PC answers every packet at once to the sender's address
(`EgmBridgeLink`, a thread of its own, independent of any ROS executor).

One controller owns the session (`EgmLinkCore`, pure: no sockets). A packet is accepted
only from `controller_address` (and `controller_port` if that is non-zero); the first
valid EgmRobot from such a source pins the link to that exact (address, port). While the
pin holds, packets from any other source are foreign: counted, never parsed into the
session, never answered, never a reason to re-anchor. The pin is released when the pinned
controller has been silent for `session_timeout` (its session is over: EGMStop, a
controller restart, a cable pulled) or by `release_pin()`; the next valid packet from an
accepted source then pins the link again and starts a new session there. A controller
that restarts on its pinned address and port (seqno back to a small number) is a new
session at once; one that comes back from another source port (possible only with
`controller_port` 0) is accepted once the old pin has expired, i.e. after
`session_timeout` of silence, which a real controller restart always exceeds. Packets that
do not parse as an EgmRobot with a header and a fed-back cartesian pose are counted and
dropped (and do not pin).
"""

from collections import deque, namedtuple
from dataclasses import dataclass
import math
import socket
import threading
import time

from abb_robot_client._egm_protobuf import egm_pb2
from google.protobuf.message import DecodeError
import numpy as np
from slvs_phase.geometry import matrix_to_quaternion_wxyz, quaternion_wxyz_to_matrix

from slvs_servo.egm_core import EgmCommand

MCI_UNDEFINED, MCI_ERROR, MCI_STOPPED, MCI_RUNNING = 0, 1, 2, 3


def egm_pose_to_matrix(pose, what='pose'):
    """An egm_pb2.EgmPose (mm, quaternion) as a 4 x 4 pose in metres.

    Raises
    ------
    ValueError
        If position or orientation is missing, not finite, or the quaternion is not
        (close to) unit length.
    """
    if not (pose.HasField('pos') and pose.HasField('orient')):
        raise ValueError(f'{what}: an EgmPose needs both pos and orient')
    p = np.array([pose.pos.x, pose.pos.y, pose.pos.z]) / 1000.0
    q = np.array([pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3])
    n = np.linalg.norm(q)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and abs(n - 1.0) < 1e-2):
        raise ValueError(f'{what}: position must be finite and the quaternion of unit length '
                         f'(|q| = {n:.4g})')
    T = np.eye(4)
    T[:3, :3] = quaternion_wxyz_to_matrix(q)
    T[:3, 3] = p
    return T


def fill_egm_pose(pose, T):
    """Write a 4 x 4 pose (m) into an egm_pb2.EgmPose (mm, quaternion u0 = w)."""
    T = np.asarray(T, dtype=np.float64)
    q = matrix_to_quaternion_wxyz(T[:3, :3])  # w >= 0: a reader comparing numbers sees no flips
    pose.pos.x, pose.pos.y, pose.pos.z = (float(v) for v in T[:3, 3] * 1000.0)
    pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3 = (float(v) for v in q)


@dataclass
class RobotSample:
    """One parsed EgmRobot packet (SI).

    Attributes
    ----------
    seqno : int
        The controller's sequence number.
    tm : int or None
        The controller's timestamp, ms (None if absent).
    base_T_tool : ndarray, shape (4, 4)
        Fed-back tool pose, m.
    planned_T_tool : ndarray or None
        The controller's planned tool pose, m.
    joints : ndarray or None
        Fed-back joint positions, rad (absent if the controller sent none).
    rapid_running, motors_on : bool or None
        From rapidExecState and motorState (None if absent).
    mci_state : int
        EgmMCIState (0 undefined, 1 error, 2 stopped, 3 running).
    convergence_met : bool
        mciConvergenceMet.
    """

    seqno: int
    tm: object
    base_T_tool: np.ndarray
    planned_T_tool: object = None
    joints: object = None
    rapid_running: object = None
    motors_on: object = None
    mci_state: int = MCI_UNDEFINED
    convergence_met: bool = False


def parse_egm_robot(data):
    """Parse a datagram as an EgmRobot.

    Raises
    ------
    ValueError
        If it does not parse, has no header, or has no valid feedBack.cartesian.
    """
    msg = egm_pb2.EgmRobot()
    try:
        msg.ParseFromString(bytes(data))
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise ValueError(f'not an EgmRobot message: {exc}') from exc
    if not msg.HasField('header') or not msg.header.HasField('seqno'):
        raise ValueError('EgmRobot without a header seqno')
    if not (msg.HasField('feedBack') and msg.feedBack.HasField('cartesian')):
        raise ValueError('EgmRobot without feedBack.cartesian (is EGMActPose used?)')
    fb = egm_pose_to_matrix(msg.feedBack.cartesian, 'feedBack.cartesian')
    planned = None
    if msg.HasField('planned') and msg.planned.HasField('cartesian'):
        try:
            planned = egm_pose_to_matrix(msg.planned.cartesian, 'planned.cartesian')
        except ValueError:
            planned = None
    joints = None
    if msg.feedBack.HasField('joints') and len(msg.feedBack.joints.joints):
        joints = np.radians(np.array(msg.feedBack.joints.joints, dtype=np.float64))
        if not np.all(np.isfinite(joints)):
            joints = None
    return RobotSample(
        seqno=int(msg.header.seqno),
        tm=int(msg.header.tm) if msg.header.HasField('tm') else None,
        base_T_tool=fb, planned_T_tool=planned, joints=joints,
        rapid_running=(msg.rapidExecState.state == egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
                       if msg.HasField('rapidExecState') else None),
        motors_on=(msg.motorState.state == egm_pb2.EgmMotorState.MOTORS_ON
                   if msg.HasField('motorState') else None),
        mci_state=int(msg.mciState.state) if msg.HasField('mciState') else MCI_UNDEFINED,
        convergence_met=bool(msg.mciConvergenceMet))


def build_egm_sensor(seqno, tm_ms, command=None):
    """Serialise an EgmSensor (MSGTYPE_CORRECTION) carrying `command`.

    Parameters
    ----------
    seqno : int
        Our sequence number (one per packet sent).
    tm_ms : int
        Our timestamp, ms.
    command : EgmCommand or None
        planned.cartesian (mm, quaternion) and speedRef.cartesians (mm/s, deg/s); None
        sends the header only.

    Returns
    -------
    bytes
    """
    msg = egm_pb2.EgmSensor()
    msg.header.seqno = int(seqno) & 0xFFFFFFFF
    msg.header.tm = int(tm_ms) & 0xFFFFFFFF
    msg.header.mtype = egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    if command is not None:
        fill_egm_pose(msg.planned.cartesian, command.base_T_tool)
        _, _, speed = command.to_wire()
        msg.speedRef.cartesians.value.extend(float(s) for s in speed)
    return msg.SerializeToString()


@dataclass
class LinkStats:
    """Counters and timings of the link (a snapshot; see EgmStatus.msg).

    The counters are Python ints (unbounded); the node saturates them to uint32 on the
    wire. `packets_lost` grows by at most `PacketTracker.restart_jump` - 1 per packet.
    `controller` is the pinned (address, port) or None; `last_foreign` the last foreign
    source, or None.
    """

    packets_received: int = 0
    packets_sent: int = 0
    packets_lost: int = 0
    packets_foreign: int = 0
    packets_malformed: int = 0
    sessions: int = 0
    latency: float = 0.0
    max_latency: float = 0.0
    cycle_time: float = 0.0
    last_arrival: float = -math.inf
    clipped: bool = False
    stale: bool = True
    reasons: tuple = ()
    controller: object = None
    last_foreign: object = None


class PacketTracker:
    """Sequence numbers, loss, integration steps and session changes of the packet stream.

    It sees the packets of the pinned controller only (`EgmLinkCore` filters the rest). A
    new session starts (the core must re-anchor) on the first packet, after a silence
    longer than `session_timeout`, when the MCI state turns to running, when the seqno
    jumps back by more than `reorder_window` (no reordering delays a packet that long:
    the controller restarted and counts from a small number again), or when it jumps
    forward by more than `restart_jump` (a stream that is not the one seen so far). A
    seqno up to `reorder_window` behind is a late (reordered or duplicate) packet; a
    forward step of n <= `restart_jump` counts n - 1 lost packets, so `lost` grows by less
    than `restart_jump` per packet and cannot jump (100 packets are 0.4 s at 4 ms, close
    to the default session timeout).

    Parameters
    ----------
    session_timeout : float
        s.
    restart_jump : int
        Largest forward seqno step still counted as loss.
    reorder_window : int
        Largest backward seqno step still taken as a late packet (25: 100 ms at 4 ms).
    """

    def __init__(self, session_timeout=0.5, restart_jump=100, reorder_window=25):
        self.session_timeout = float(session_timeout)
        self.restart_jump = int(restart_jump)
        self.reorder_window = int(reorder_window)
        self.lost = 0
        self.reset()

    def reset(self):
        """Forget the stream (the next packet starts a session); `lost` is kept."""
        self.last_seqno = None
        self.last_tm = None
        self.last_arrival = None
        self.last_mci = None

    def update(self, sample, arrival):
        """Account for a packet; returns (new_session, newest, dt).

        `newest` is False for a late (reordered or duplicate) packet, which must not move
        the reference; `dt` is the controller time since the previous newest packet, s
        (arrival time if the controller sends no tm).
        """
        new_session = (self.last_seqno is None
                       or arrival - self.last_arrival > self.session_timeout
                       or (sample.mci_state == MCI_RUNNING and self.last_mci is not None
                           and self.last_mci != MCI_RUNNING))
        if not new_session:
            back = (self.last_seqno - sample.seqno) & 0xFFFFFFFF
            ahead = (sample.seqno - self.last_seqno) & 0xFFFFFFFF
            if 0 < back < 0x80000000 and back > self.reorder_window:
                new_session = True
            elif 0 < ahead < 0x80000000 and ahead > self.restart_jump:
                new_session = True
        if new_session:
            self.last_seqno, self.last_tm = sample.seqno, sample.tm
            self.last_arrival, self.last_mci = arrival, sample.mci_state
            return True, True, 0.0
        ahead = (sample.seqno - self.last_seqno) & 0xFFFFFFFF
        if ahead == 0 or ahead >= 0x80000000:
            return False, False, 0.0
        self.lost += ahead - 1
        if sample.tm is not None and self.last_tm is not None:
            dt = ((sample.tm - self.last_tm) & 0xFFFFFFFF) / 1000.0
        else:
            dt = arrival - self.last_arrival
        self.last_seqno, self.last_tm = sample.seqno, sample.tm
        self.last_arrival, self.last_mci = arrival, sample.mci_state
        return False, True, dt


#: What `EgmLinkCore.receive` gives back for a packet that is to be answered.
Reply = namedtuple('Reply', 'data address')

#: `controller_address` values that accept any address (the first sender pins it).
ANY_ADDRESS = ('', '0.0.0.0')


def format_address(addr):
    """'host:port' of a socket address, '' for None."""
    return '' if addr is None else f'{addr[0]}:{addr[1]}'


class EgmLinkCore:
    """The bridge's side of the EGM exchange without a socket: pin, track, step, answer.

    Feed it every datagram with `receive(data, addr, arrival)`; it returns the `Reply` to
    send (EgmSensor bytes and the address to send them to) or None (foreign, malformed),
    and `answered(sent, arrival)` books each Reply once it is sent. `EgmBridgeLink` adds
    the UDP socket and thread; tests drive this class with fake addresses and clocks.
    `events` holds the last 50 (level, text) of pinning, releases and re-anchorings
    (`event_count` counts them all; `last_event` is the newest text).

    Parameters
    ----------
    core : slvs_servo.egm_core.EgmBridgeCore
        Computes the reference; its twist is set from elsewhere (`core.set_twist`).
    controller_address : str
        The only address accepted as the controller ('' or '0.0.0.0': any, the first
        valid sender pins it; not for a cell network).
    controller_port : int
        If non-zero, the only source port accepted; 0: the first valid sender's port is
        pinned for as long as its session lasts (see the module docstring).
    session_timeout : float
        Silence (s) of the pinned controller after which the link counts as disconnected,
        the pin is released and the next packet starts a new session.
    on_sample : callable, optional
        Called with (RobotSample, EgmCommand or None) after each answer of the pinned
        controller; keep it short (store, don't publish).
    clock : callable
        Monotonic time source, s (the one `core.set_twist` is stamped with).
    reanchor_distance, reanchor_angle : float
        A fed-back pose this far (m, rad) from the reference cannot come from tracking it:
        the robot was moved between sessions unseen (a MoveL with no stopped packet or
        silence in between). The link re-anchors there rather than pull the robot back.
    """

    def __init__(self, core, controller_address='127.0.0.1', controller_port=0,
                 session_timeout=0.5, on_sample=None, clock=time.monotonic,
                 reanchor_distance=0.01, reanchor_angle=math.radians(3.0)):
        self.core = core
        self.controller_address = str(controller_address)
        self.controller_port = int(controller_port)
        self.on_sample = on_sample
        self.clock = clock
        self.tracker = PacketTracker(session_timeout)
        self.reanchor_distance = float(reanchor_distance)
        self.reanchor_angle = float(reanchor_angle)
        self._stats = LinkStats()
        self._stats_lock = threading.Lock()
        self._arrivals = deque(maxlen=250)
        self._pin = None
        self._pin_arrival = -math.inf
        self._release = threading.Event()
        self._last_command = (None, None)
        self._seqno = 0
        self._t0 = clock()
        self.last_sample = None
        self.last_sender = None
        self.last_error = ''
        self.last_event = ''
        self.events = deque(maxlen=50)
        self.event_count = 0

    def stats(self):
        """A copy of the counters."""
        with self._stats_lock:
            return LinkStats(**vars(self._stats))

    @property
    def controller(self):
        """The pinned controller's (address, port), or None."""
        with self._stats_lock:
            return self._stats.controller

    def connected(self, now=None):
        """True if the pinned controller sent a packet within the session timeout."""
        now = self.clock() if now is None else now
        with self._stats_lock:
            return (self._stats.controller is not None
                    and now - self._stats.last_arrival <= self.tracker.session_timeout)

    def release_pin(self):
        """Give up the pinned controller (any thread): the next accepted packet pins anew.

        Takes effect at the next datagram, in the thread that calls `receive`.
        """
        self._release.set()

    def _event(self, text, level='warning'):
        self.last_event = text
        self.events.append((level, text))
        self.event_count += 1

    def _count(self, name):
        with self._stats_lock:
            setattr(self._stats, name, getattr(self._stats, name) + 1)

    def _accepted_source(self, addr):
        if self.controller_address not in ANY_ADDRESS and addr[0] != self.controller_address:
            return False
        return not self.controller_port or addr[1] == self.controller_port

    def _unpin(self, why):
        self._event(f'EGM session released from {format_address(self._pin)}: {why}')
        self._pin = None
        self.tracker.reset()
        self.core.release()
        with self._stats_lock:
            self._stats.controller = None

    def _foreign(self, addr):
        with self._stats_lock:
            self._stats.packets_foreign += 1
            self._stats.last_foreign = tuple(addr)

    def receive(self, data, addr, arrival):
        """Process one datagram that arrived at `arrival` (s, `clock`) from `addr`.

        Returns
        -------
        Reply or None
            The EgmSensor to send and where to (the pinned controller); None when the
            packet is dropped (foreign or malformed), which is never answered.
        """
        addr = (str(addr[0]), int(addr[1]))
        if self._release.is_set():
            self._release.clear()
            if self._pin is not None:
                self._unpin('released on request')
        if not self._accepted_source(addr):
            self._foreign(addr)
            return None
        if self._pin is not None and addr != self._pin:
            if arrival - self._pin_arrival <= self.tracker.session_timeout:
                self._foreign(addr)
                return None
            self._unpin(f'silent for {arrival - self._pin_arrival:.3f} s')
        try:
            sample = parse_egm_robot(data)
        except ValueError:
            self._count('packets_malformed')
            return None
        if self._pin is None:
            self._pin, self._pin_arrival = addr, arrival
            self.tracker.reset()
            with self._stats_lock:
                self._stats.controller = addr
            self._event(f'EGM session pinned to the controller at {format_address(addr)}',
                        'info')
        self._pin_arrival = max(self._pin_arrival, arrival)
        return self._serve(sample, addr, arrival)

    def _serve(self, sample, addr, arrival):
        new_session, newest, dt = self.tracker.update(sample, arrival)
        running = sample.mci_state in (MCI_RUNNING, MCI_UNDEFINED)
        if running and newest and not new_session and self.core.anchored:
            dist, angle = self.core.tracking_error(sample.base_T_tool)
            if dist > self.reanchor_distance or angle > self.reanchor_angle:
                new_session = True
                self._event(f're-anchored: the fed-back pose is {dist * 1e3:.1f} mm / '
                            f'{math.degrees(angle):.2f} deg from the reference')
        if running and (new_session or not self.core.anchored):
            self.core.anchor(sample.base_T_tool)
            with self._stats_lock:
                self._stats.sessions += 1
        command = None
        if running:
            if newest:
                command = self.core.step(sample.base_T_tool, dt, arrival)
            else:
                ref = self.core.reference
                command = EgmCommand(ref if ref is not None else sample.base_T_tool)
        else:
            # EGM not running (streaming between sessions): nothing to correct yet.
            self.core.release()
        self._seqno += 1
        tm = int((arrival - self._t0) * 1000.0)
        buf = build_egm_sensor(self._seqno, tm, command)
        with self._stats_lock:
            s = self._stats
            s.packets_lost = self.tracker.lost
            if new_session:
                self._arrivals.clear()
            if newest:
                # mean interval over the last second or so of packets (250 at 4 ms), on the
                # controller's clock (tm) when it sends one: the PC's arrival times bunch
                # up whenever this thread was not scheduled for a while
                self._arrivals.append((arrival, sample.tm))
                if len(self._arrivals) > 1:
                    (a0, tm0), (a1, tm1) = self._arrivals[0], self._arrivals[-1]
                    span = (((tm1 - tm0) & 0xFFFFFFFF) / 1000.0
                            if tm0 is not None and tm1 is not None else a1 - a0)
                    s.cycle_time = span / (len(self._arrivals) - 1)
                s.last_arrival = arrival
            if command is not None:
                s.clipped, s.stale, s.reasons = command.clipped, command.stale, command.reasons
        if newest:
            self.last_sample, self.last_sender = sample, addr
        self._last_command = (sample, command)
        return Reply(buf, addr)

    def answered(self, sent, arrival):
        """Book the answer to the last `Reply`: received and sent (bool) counts, latency.

        Call it once per Reply, after sending; it also runs `on_sample`.
        """
        latency = self.clock() - arrival
        with self._stats_lock:
            s = self._stats
            s.packets_received += 1        # booked with the answer: a snapshot sees both
            s.packets_sent += int(sent)
            s.latency = latency
            s.max_latency = max(s.max_latency, latency)
        if self.on_sample is not None:
            self.on_sample(*self._last_command)


class EgmBridgeLink(EgmLinkCore):
    """The UDP server thread of the bridge: one EgmSensor answer per pinned EgmRobot packet.

    Parameters
    ----------
    core : slvs_servo.egm_core.EgmBridgeCore
        Computes the reference; its twist is set from elsewhere (`core.set_twist`).
    bind_address : str
        Local address to bind ('127.0.0.1'; the PC's address on the robot network).
    port : int
        Local UDP port (the controller's UdpUc remote port; 0 picks a free one).
    controller_address, controller_port, session_timeout, on_sample, clock,
    reanchor_distance, reanchor_angle
        As `EgmLinkCore` (`on_sample` runs in the UDP thread).
    """

    def __init__(self, core, bind_address='127.0.0.1', port=6511,
                 controller_address='127.0.0.1', controller_port=0, session_timeout=0.5,
                 on_sample=None, clock=time.monotonic, reanchor_distance=0.01,
                 reanchor_angle=math.radians(3.0)):
        super().__init__(core, controller_address, controller_port, session_timeout,
                         on_sample, clock, reanchor_distance, reanchor_angle)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((bind_address, int(port)))
        except OSError as exc:
            self._sock.close()
            raise ValueError(f'cannot bind UDP {bind_address}:{port} for EGM: {exc}') from exc
        self._sock.settimeout(0.05)
        self.address = self._sock.getsockname()
        self._running = threading.Event()
        self._thread = None

    @property
    def port(self):
        """The bound local port."""
        return self.address[1]

    def start(self):
        """Start the UDP thread."""
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name='egm_bridge_udp', daemon=True)
        self._thread.start()
        return self

    def stop(self):
        """Stop the thread and close the socket."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self._sock.close()

    def _loop(self):
        while self._running.is_set():
            try:
                data, addr = self._sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                if not self._running.is_set():
                    break
                continue
            try:
                self.handle(data, addr, self.clock())
            except Exception as exc:  # never let one packet end the thread: count, go on
                self.last_error = f'{type(exc).__name__}: {exc}'
                self._count('packets_malformed')

    def handle(self, data, addr, arrival):
        """Process one datagram: filter, parse, step the core, answer. Returns the answer."""
        reply = self.receive(data, addr, arrival)
        if reply is None:
            return None
        try:
            self._sock.sendto(reply.data, reply.address)
            sent = True
        except OSError:
            sent = False
        self.answered(sent, arrival)
        return reply.data
