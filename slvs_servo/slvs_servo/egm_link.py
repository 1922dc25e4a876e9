"""The PC side of ABB EGM over UDP: parse EgmRobot, answer with EgmSensor, keep the counts.

Messages are abb-robot-client's generated protobuf classes
(`abb_robot_client._egm_protobuf.egm_pb2`); nothing here is hand-written protobuf.
Wire units: millimetres, degrees, quaternions [u0 = w, u1 = x, u2 = y, u3 = z]. Everything
leaving this module is SI (m, rad, s, 4 x 4 poses).

The controller sends first; the PC answers every packet at once to the sender's address
(`EgmBridgeLink`, a thread of its own, independent of any ROS executor). Packets from any
address but the configured controller are counted and ignored; packets that do not parse
as an EgmRobot with a header and a fed-back cartesian pose are counted and dropped.
"""

from collections import deque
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
    """Counters and timings of the link (a snapshot; see EgmStatus.msg)."""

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


class PacketTracker:
    """Sequence numbers, loss, integration steps and session changes of the packet stream.

    A new session starts (the core must re-anchor) on the first packet, after a silence
    longer than `session_timeout`, when the MCI state turns to running, or when the seqno
    jumps back by more than `restart_jump` (the controller restarted).
    """

    def __init__(self, session_timeout=0.5, restart_jump=100):
        self.session_timeout = float(session_timeout)
        self.restart_jump = int(restart_jump)
        self.last_seqno = None
        self.last_tm = None
        self.last_arrival = None
        self.last_mci = None
        self.lost = 0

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
            if 0 < back < 0x80000000 and back > self.restart_jump:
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


class EgmBridgeLink:
    """The UDP server thread of the bridge: one EgmSensor answer per EgmRobot packet.

    Parameters
    ----------
    core : slvs_servo.egm_core.EgmBridgeCore
        Computes the reference; its twist is set from elsewhere (`core.set_twist`).
    bind_address : str
        Local address to bind ('127.0.0.1'; the PC's address on the robot network).
    port : int
        Local UDP port (the controller's UdpUc remote port; 0 picks a free one).
    controller_address : str
        The only address accepted as the controller.
    controller_port : int
        If non-zero, the only source port accepted.
    session_timeout : float
        Silence (s) after which the link counts as disconnected and the next packet starts
        a new session.
    on_sample : callable, optional
        Called in the UDP thread with (RobotSample, EgmCommand or None) after each answer;
        keep it short (store, don't publish).
    clock : callable
        Monotonic time source, s (the one `core.set_twist` is stamped with).
    reanchor_distance, reanchor_angle : float
        A fed-back pose this far (m, rad) from the reference cannot come from tracking it:
        the robot was moved between sessions unseen (a MoveL with no stopped packet or
        silence in between). The link re-anchors there rather than pull the robot back.
    """

    def __init__(self, core, bind_address='127.0.0.1', port=6511,
                 controller_address='127.0.0.1', controller_port=0, session_timeout=0.5,
                 on_sample=None, clock=time.monotonic, reanchor_distance=0.01,
                 reanchor_angle=math.radians(3.0)):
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
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((bind_address, int(port)))
        except OSError as exc:
            self._sock.close()
            raise ValueError(f'cannot bind UDP {bind_address}:{port} for EGM: {exc}') from exc
        self._sock.settimeout(0.05)
        self.address = self._sock.getsockname()
        self._seqno = 0
        self._t0 = clock()
        self._running = threading.Event()
        self._thread = None
        self.last_sample = None
        self.last_sender = None
        self.last_error = ''
        self.last_event = ''

    @property
    def port(self):
        """The bound local port."""
        return self.address[1]

    def stats(self):
        """A copy of the counters."""
        with self._stats_lock:
            return LinkStats(**vars(self._stats))

    def connected(self, now=None):
        """True if a controller packet arrived within the session timeout."""
        now = self.clock() if now is None else now
        with self._stats_lock:
            return now - self._stats.last_arrival <= self.tracker.session_timeout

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

    def _count(self, name):
        with self._stats_lock:
            setattr(self._stats, name, getattr(self._stats, name) + 1)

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
        if addr[0] != self.controller_address or \
                (self.controller_port and addr[1] != self.controller_port):
            self._count('packets_foreign')
            return None
        try:
            sample = parse_egm_robot(data)
        except ValueError:
            self._count('packets_malformed')
            return None
        new_session, newest, dt = self.tracker.update(sample, arrival)
        running = sample.mci_state in (MCI_RUNNING, MCI_UNDEFINED)
        if running and newest and not new_session and self.core.anchored:
            dist, angle = self.core.tracking_error(sample.base_T_tool)
            if dist > self.reanchor_distance or angle > self.reanchor_angle:
                new_session = True
                self.last_event = (f're-anchored: the fed-back pose is {dist * 1e3:.1f} mm / '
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
        try:
            self._sock.sendto(buf, addr)
            sent = True
        except OSError:
            sent = False
        latency = self.clock() - arrival
        with self._stats_lock:
            s = self._stats
            s.packets_received += 1
            s.packets_sent += int(sent)
            s.packets_lost = self.tracker.lost
            if new_session:
                self._arrivals.clear()
            if newest:
                # mean interval over the last second or so of packets (250 at 4 ms)
                self._arrivals.append(arrival)
                if len(self._arrivals) > 1:
                    s.cycle_time = ((self._arrivals[-1] - self._arrivals[0])
                                    / (len(self._arrivals) - 1))
                s.last_arrival = arrival
            s.latency = latency
            s.max_latency = max(s.max_latency, latency)
            if command is not None:
                s.clipped, s.stale, s.reasons = command.clipped, command.stale, command.reasons
        if newest:
            self.last_sample, self.last_sender = sample, addr
        if self.on_sample is not None:
            self.on_sample(sample, command)
        return buf
