r"""An ABB robot controller as EGM sees it (pure core: no sockets, no rclpy).

The emulated controller runs EGMRunPose sessions on one EGM tool:

- Motion: a reference (planned.cartesian + speedRef.cartesians of the last EgmSensor)
  takes effect `lag` seconds after it arrives (transport and servo delay). The commanded
  tool velocity is the controller's EGM law
  v = speedRef + pos_corr_gain * position_gain * (p_ref - p) (likewise for the rotation,
  with the rotation vector of R_ref R^T), capped at the robot's speed limits, and
  integrated in steps of at most one cycle. With no new reference the last one is reused
  (a stale speedRef keeps the robot drifting, as on the real controller). Before the first
  reference of a session the robot holds.
- Session: `start_session` (RAPID reaches EGMRunPose) -> 'running'. It ends
  ('stopped', EGM_STOP_HOLD: the robot stays where it is) on comm timeout (no EgmSensor
  for `comm_timeout` s: ERR_UDPUC_COMM, pendant warning 41822), when the error to the
  reference stayed within the convergence bounds for `cond_time` s (\CondTime; 0 never
  ends a session on convergence), or on `stop_session`. With `auto_restart` a new session
  starts `restart_delay` s later (the RAPID loop retrying).
- MoveL: `move_to` ends any session, moves the flange to a pose (at once or at a set
  speed, 'moving'), then starts a new session from there after `restart_delay` (at least
  3 cycles, so the stopped state is always visible in the stream).

Units: SI inside (m, rad, s, 4 x 4 poses, base = world); the wire's mm / deg / quaternion
[u0 = w, ...] only in `robot_message` and `parse_egm_sensor`. Time `now` is any monotonic
clock in seconds (simulated or real); `tm` in the EgmRobot header is ms since the core was
created.
"""

from collections import deque
from dataclasses import dataclass, field
import math
import threading

from abb_robot_client._egm_protobuf import egm_pb2
from google.protobuf.message import DecodeError
import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from slvs_phase.geometry import check_pose, matrix_to_quaternion_wxyz, quaternion_wxyz_to_matrix
from slvs_phase.geometry import orthonormalise, rotation_exp, rotation_log
from slvs_phase.parameters import param

RUNNING, STOPPED, MOVING = 'running', 'stopped', 'moving'


@dataclass(frozen=True)
class EgmControllerConfig:
    r"""Behaviour of the emulated controller (SI).

    Attributes
    ----------
    cycle : float
        EGM sample time, s (\SampleRate: 4 ms = 250 Hz).
    lag : float
        Delay before a received reference acts, s.
    position_gain : float
        Proportional gain of the position correction, 1/s.
    pos_corr_gain : float
        \PosCorrGain (0: pure speed control, 1: full position correction).
    comm_timeout : float
        \CommTimeout of EGMSetupUC, s.
    cond_time : float
        \CondTime, s; 0 disables ending a session on convergence.
    convergence_linear, convergence_angular : float
        Convergence bounds (egm_minmax) on each position (m) and rotation-vector (rad)
        component of the error between reference and robot.
    max_linear_speed, max_angular_speed : float
        The robot's own speed caps, m/s and rad/s.
    restart_delay : float
        Pause before an ended session restarts, s.
    auto_restart : bool
        Restart sessions that ended (and start one when a MoveL finishes).
    joints_deg : tuple of float
        Joint positions sent as feedBack.joints (deg; the emulator has no kinematics, so
        these are placeholders that stay constant).
    e_T_tool : ndarray, shape (4, 4)
        The EGM tool in the flange frame (identity: tool0).
    """

    cycle: float = param(0.004, 'EGM sample time', 's', lo=0.004, hi=0.1, read_only=True)
    lag: float = param(0.03, 'delay before a received reference acts', 's', lo=0.0, hi=1.0,
                       read_only=True)
    position_gain: float = param(20.0, 'position correction gain', '1/s', lo=0.1, hi=200.0,
                                 read_only=True)
    pos_corr_gain: float = param(1.0, '\\PosCorrGain (0: speed only)', lo=0.0, hi=1.0,
                                 read_only=True)
    comm_timeout: float = param(1.0, '\\CommTimeout', 's', lo=0.01, hi=60.0,
                                read_only=True)
    cond_time: float = param(0.0, '\\CondTime (0: sessions never end on convergence)', 's',
                             lo=0.0, hi=1e6, read_only=True)
    convergence_linear: float = param(1e-4, 'convergence bound per axis', 'm', lo=1e-7,
                                      hi=1.0, read_only=True)
    convergence_angular: float = param(math.radians(0.1), 'convergence bound per '
                                       'rotation-vector component', 'rad', lo=1e-7, hi=1.0,
                                       read_only=True)
    max_linear_speed: float = 1.0
    max_angular_speed: float = math.pi
    restart_delay: float = param(0.5, 'pause before an ended session restarts', 's', lo=0.0,
                                 hi=60.0, read_only=True)
    auto_restart: bool = param(True, 'restart ended sessions', read_only=True)
    joints_deg: tuple = param((0.0, 0.0, 0.0, 0.0, 30.0, 0.0), 'placeholder joint positions '
                              'sent in feedBack.joints', 'deg', read_only=True)
    e_T_tool: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        positive = ('cycle', 'position_gain', 'comm_timeout', 'convergence_linear',
                    'convergence_angular', 'max_linear_speed', 'max_angular_speed')
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'{name} must be a positive finite number, got {v!r}')
        for name in ('lag', 'pos_corr_gain', 'cond_time', 'restart_delay'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f'{name} must be a non-negative finite number, got {v!r}')
        object.__setattr__(self, 'e_T_tool', check_pose(self.e_T_tool, 'e_T_tool'))
        j = np.asarray(self.joints_deg, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(j)):
            raise ValueError(f'joints_deg must be finite numbers, got {self.joints_deg!r}')
        object.__setattr__(self, 'joints_deg', tuple(float(v) for v in j))


@dataclass
class SensorSample:
    """One parsed EgmSensor (SI): pose reference and speed reference, either may be None."""

    seqno: int
    tm: int
    base_T_tool: object = None
    linear_velocity: object = None
    angular_velocity: object = None


def parse_egm_sensor(data):
    """Parse an EgmSensor datagram.

    Raises
    ------
    ValueError
        If it does not parse, has no header, or its pose / speed is not valid.
    """
    msg = egm_pb2.EgmSensor()
    try:
        msg.ParseFromString(bytes(data))
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise ValueError(f'not an EgmSensor message: {exc}') from exc
    if not msg.HasField('header') or not msg.header.HasField('seqno'):
        raise ValueError('EgmSensor without a header seqno')
    out = SensorSample(int(msg.header.seqno), int(msg.header.tm))
    if msg.HasField('planned') and msg.planned.HasField('cartesian'):
        c = msg.planned.cartesian
        if not (c.HasField('pos') and c.HasField('orient')):
            raise ValueError('planned.cartesian needs pos and orient')
        p = np.array([c.pos.x, c.pos.y, c.pos.z]) / 1000.0
        q = np.array([c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3])
        n = np.linalg.norm(q)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and abs(n - 1.0) < 1e-2):
            raise ValueError('planned.cartesian: finite position and unit quaternion needed')
        T = np.eye(4)
        T[:3, :3] = quaternion_wxyz_to_matrix(q)
        T[:3, 3] = p
        out.base_T_tool = T
    if msg.HasField('speedRef') and msg.speedRef.HasField('cartesians'):
        s = np.array(msg.speedRef.cartesians.value, dtype=np.float64)
        if s.shape != (6,) or not np.all(np.isfinite(s)):
            raise ValueError('speedRef.cartesians must be 6 finite values (mm/s, deg/s)')
        out.linear_velocity = s[:3] / 1000.0
        out.angular_velocity = np.radians(s[3:])
    return out


class EgmControllerCore:
    """The emulated controller's state machine and motion (see the module docstring).

    All public methods take the internal lock, so a UDP thread and a ROS thread may share
    one core.

    Parameters
    ----------
    base_T_flange : array_like, shape (4, 4)
        Initial flange pose in the base (world) frame.
    config : EgmControllerConfig, optional
    now : float
        The clock's current time, s.
    start : bool
        Start a session at once (RAPID already in EGMRunPose).
    """

    def __init__(self, base_T_flange, config=None, now=0.0, start=True):
        self.config = EgmControllerConfig() if config is None else config
        self._lock = threading.RLock()
        self._tool_T_e = np.linalg.inv(self.config.e_T_tool)
        self._T = check_pose(base_T_flange, 'base_T_flange') @ self.config.e_T_tool
        self._t = float(now)
        self._t0 = float(now)
        self._seqno = 0
        self._queue = deque()
        self._ref = None
        self.session = STOPPED
        self.end_reason = ''
        self.sessions = 0
        self.comm_timeouts = 0
        self.converged = False
        self._converged_since = None
        self._last_rx = self._t
        self._restart_at = None
        self._move = None
        self.events = deque(maxlen=50)
        self.event_count = 0
        if start:
            self.start_session(now)

    # -- state ---------------------------------------------------------------------------
    @property
    def base_T_tool(self):
        """The EGM tool pose in base (4 x 4, m)."""
        with self._lock:
            return self._T.copy()

    @property
    def base_T_flange(self):
        """The flange pose in base (4 x 4, m)."""
        with self._lock:
            return self._T @ self._tool_T_e

    @property
    def reference(self):
        """The active pose reference of the tool as a 4 x 4 matrix, or None."""
        with self._lock:
            return None if self._ref is None else self._ref[0].copy()

    @property
    def running(self):
        return self.session == RUNNING

    def _event(self, text):
        self.events.append((self._t, text))
        self.event_count += 1

    # -- RAPID ---------------------------------------------------------------------------
    def start_session(self, now):
        """Start a session (RAPID reaches EGMRunPose): references now move the robot."""
        with self._lock:
            self._t = max(self._t, float(now))
            self.session = RUNNING
            self.end_reason = ''
            self.sessions += 1
            self._queue.clear()
            self._ref = None
            self._last_rx = self._t
            self._converged_since = None
            self._restart_at = None
            self._event(f'session {self.sessions} started')

    def stop_session(self, now, reason='stopped', restart=None):
        """End the session (EGM_STOP_HOLD): the robot stays where it is.

        `restart` None follows `auto_restart`; False (RAPID's EGMStop: the program goes on
        to its next MoveL) keeps the session stopped until the next `move_to`.
        """
        with self._lock:
            self._end(float(now), reason, restart)

    def _end(self, t, reason, restart=None):
        if self.session != RUNNING:
            return
        self.session = STOPPED
        self.end_reason = reason
        self._queue.clear()
        self._ref = None
        self.converged = False
        restart = self.config.auto_restart if restart is None else bool(restart)
        self._restart_at = t + self.config.restart_delay if restart else None
        if reason == 'comm_timeout':
            self.comm_timeouts += 1
            self._event('41822 No data from the UdpUc device: session ended (ERR_UDPUC_COMM)')
        else:
            self._event(f'session ended: {reason}')

    def move_to(self, base_T_flange, now, linear_speed=0.0, angular_speed=0.0):
        """Emulate MoveL of the flange to `base_T_flange` (a jump if a speed is 0), then a session.

        Parameters
        ----------
        base_T_flange : array_like, shape (4, 4)
            Target flange pose in base, m.
        now : float
            Current time, s.
        linear_speed, angular_speed : float
            MoveL speeds, m/s and rad/s; the move takes as long as the slower of the two
            needs. 0 (either) jumps there.
        """
        target = check_pose(base_T_flange, 'base_T_flange') @ self.config.e_T_tool
        if not (math.isfinite(linear_speed) and math.isfinite(angular_speed)
                and linear_speed >= 0 and angular_speed >= 0):
            raise ValueError('MoveL speeds must be non-negative finite numbers (m/s, rad/s)')
        with self._lock:
            t = max(self._t, float(now))
            self._end(t, 'move')
            self._restart_at = None
            if linear_speed == 0.0 or angular_speed == 0.0:
                self._T = target
                self._finish_move(t)
                return
            dist = np.linalg.norm(target[:3, 3] - self._T[:3, 3])
            angle = np.linalg.norm(rotation_log(target[:3, :3] @ self._T[:3, :3].T))
            duration = max(dist / linear_speed, angle / angular_speed, 1e-9)
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix([self._T[:3, :3], target[:3, :3]]))
            self._move = (t, duration, self._T[:3, 3].copy(), target[:3, 3].copy(), slerp)
            self.session = MOVING
            self._event(f'MoveL started ({duration:.3f} s)')

    def _finish_move(self, t):
        # RAPID goes on to EGMActPose / EGMRunPose: the new session starts restart_delay
        # (at least 3 cycles) later, so a PC sees EGM stopped in between even after a jump
        self._move = None
        self.session = STOPPED
        self._restart_at = t + max(self.config.restart_delay, 3 * self.config.cycle)
        self._event('MoveL done')

    # -- EGM input -----------------------------------------------------------------------
    def receive(self, sample, now):
        """An EgmSensor arrived at `now`: it acts after the lag (ignored outside sessions)."""
        with self._lock:
            if self.session != RUNNING:
                return
            self._last_rx = max(self._last_rx, float(now))
            self._queue.append((float(now) + self.config.lag, sample))

    # -- time ----------------------------------------------------------------------------
    def step(self, now):
        """Advance the robot to `now` in steps of at most one cycle."""
        with self._lock:
            now = float(now)
            while self._t < now - 1e-12:
                dt = min(self.config.cycle, now - self._t)
                self._advance(self._t + dt, dt)

    def _advance(self, t, dt):
        cfg = self.config
        self._t = t
        if self.session == MOVING:
            t0, duration, p0, p1, slerp = self._move
            s = min(1.0, (t - t0) / duration)
            self._T[:3, 3] = p0 + s * (p1 - p0)
            self._T[:3, :3] = slerp([s]).as_matrix()[0]
            if s >= 1.0:
                self._finish_move(t)
            return
        if self.session == STOPPED:
            if self._restart_at is not None and t >= self._restart_at:
                self.start_session(t)
            return
        while self._queue and self._queue[0][0] <= t:
            sample = self._queue.popleft()[1]
            if self._ref is None:
                self._ref = [self._T.copy(), np.zeros(3), np.zeros(3)]
            if sample.base_T_tool is not None:
                self._ref[0] = sample.base_T_tool
            self._ref[1] = np.zeros(3) if sample.linear_velocity is None \
                else sample.linear_velocity
            self._ref[2] = np.zeros(3) if sample.angular_velocity is None \
                else sample.angular_velocity
        if self._ref is not None:
            T_ref, v_ff, w_ff = self._ref
            k = cfg.pos_corr_gain * cfg.position_gain
            v = v_ff + k * (T_ref[:3, 3] - self._T[:3, 3])
            w = w_ff + k * rotation_log(T_ref[:3, :3] @ self._T[:3, :3].T)
            vn, wn = np.linalg.norm(v), np.linalg.norm(w)
            if vn > cfg.max_linear_speed:
                v = v * (cfg.max_linear_speed / vn)
            if wn > cfg.max_angular_speed:
                w = w * (cfg.max_angular_speed / wn)
            self._T[:3, 3] += v * dt
            R = rotation_exp(w * dt) @ self._T[:3, :3]
            self._T[:3, :3] = orthonormalise(R)
            e_p = T_ref[:3, 3] - self._T[:3, 3]
            e_r = rotation_log(T_ref[:3, :3] @ self._T[:3, :3].T)
            self.converged = bool(np.all(np.abs(e_p) <= cfg.convergence_linear)
                                  and np.all(np.abs(e_r) <= cfg.convergence_angular))
        else:
            self.converged = True
        if self.converged:
            if self._converged_since is None:
                self._converged_since = t
            if cfg.cond_time > 0 and t - self._converged_since >= cfg.cond_time - 1e-9:
                self._end(t, 'converged')
                return
        else:
            self._converged_since = None
        if t - self._last_rx > cfg.comm_timeout:
            self._end(t, 'comm_timeout')

    # -- EGM output ----------------------------------------------------------------------
    def robot_message(self, now):
        """The EgmRobot packet for this cycle (serialised); one seqno per call."""
        with self._lock:
            self._seqno = (self._seqno + 1) & 0xFFFFFFFF
            msg = egm_pb2.EgmRobot()
            msg.header.seqno = self._seqno
            msg.header.tm = int(round((float(now) - self._t0) * 1000.0)) & 0xFFFFFFFF
            msg.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
            fb = msg.feedBack
            fb.joints.joints.extend(self.config.joints_deg)
            _fill_pose(fb.cartesian, self._T)
            sec = math.floor(now)
            fb.time.sec = int(sec)
            fb.time.usec = int((now - sec) * 1e6)
            planned = self._T if self._ref is None else self._ref[0]
            msg.planned.joints.joints.extend(self.config.joints_deg)
            _fill_pose(msg.planned.cartesian, planned)
            msg.motorState.state = egm_pb2.EgmMotorState.MOTORS_ON
            msg.mciState.state = (egm_pb2.EgmMCIState.MCI_RUNNING if self.session == RUNNING
                                  else egm_pb2.EgmMCIState.MCI_STOPPED)
            msg.mciConvergenceMet = bool(self.converged and self.session == RUNNING)
            msg.rapidExecState.state = egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
            msg.utilizationRate = 10.0
            return msg.SerializeToString()


def _fill_pose(pose, T):
    q = matrix_to_quaternion_wxyz(T[:3, :3])
    pose.pos.x, pose.pos.y, pose.pos.z = (float(v) for v in T[:3, 3] * 1000.0)
    pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3 = (float(v) for v in q)
