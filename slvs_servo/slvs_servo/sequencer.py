"""The servo goal sequencer: step and continuous mode as a pure machine, events in, actions out.

No rclpy, no messages, no clock of its own: the caller (the servo_controller node, or a test
with a fake clock) feeds events and carries out the actions each event returns.

Time
----
Every event takes `now`, an int number of nanoseconds on the caller's clock (the node's ROS
clock: `Clock.now().nanoseconds`); feature stamps are int nanoseconds on the same clock
(`stamp_to_ns(sec, nanosec)` converts a builtin_interfaces/Time and refuses invalid ones).
Durations in `ServoParams` are float seconds.

Events (methods of `Sequencer`)
-------------------------------
- `start(now, ...)`: a goal was accepted, with its desired features, tolerances and
  iteration limit (0: the controller's default);
- `on_features(now, feature_set)`: a feature set arrived (`FeatureSet`, stamp and validity);
- `on_capture_done(now, capture_id, success, message)`: the capture service answered;
- `cancel(now)`, `abort(now, reason)`, `shutdown(now)`: the client canceled, something
  outside ended the goal, the node stops;
- `tick(now)`: time passed (the node calls it at `republish_rate` and at `next_deadline()`);
- `close(now)`: the caller has settled the action after a `Finish`;
- `teach(now, feature_set=None)`: store s* from the latest features or from given ones.

Actions (frozen dataclasses, carried out in order)
--------------------------------------------------
`Command(twist)` publish a non-zero twist (repeated on every tick while moving), `Stop()`
publish a zero twist at once, `RequestCapture(capture_id)`, `Status(...)` publish the
status, `Feedback(...)` publish action feedback, `Log(level, text)`, and
`Finish(outcome, message, ...)` end the action (succeeded, aborted or canceled).

Step mode (the paper's): capture, wait for features stamped after the stop, move for
`step_time` at the law's twist, stop, wait `settle_time`, capture again. Continuous mode: one
iteration per new valid feature set, with a stop and a lost set counted when no fresh valid
features came for `feature_max_age`; sets stamped before the goal's start that are already
older than `feature_max_age` when they arrive (a backlog of a slow process) are skipped,
neither used nor counted as lost.

Safety: a non-zero twist only comes from a feature set flagged valid, finite, inside the
working volume (`WorkingVolume`), not degenerate, younger than `feature_max_age` and, in
step mode, stamped after the last stop. A feature set with an invalid stamp (sec < 0,
nanosec >= 1e9) or stamped more than `max_future_stamp` ahead of `now` is rejected: never
used, never the latest set, never a continuous-mode "newest stamp", counted in `rejected`,
logged once per burst (a burst ends at an accepted set, at the end of a goal and when a
rejection comes under another goal than the burst began under); in continuous mode it
stops a motion at once. A normal stale stop still applies (nothing fresh came).

Memory: a goal holds O(1) state (the session keeps the last and the smallest normalised
error, not a history); the sequencer keeps one goal, the latest accepted feature set and the
taught s*. Nothing grows with the number of goals or iterations.
"""

from dataclasses import dataclass, field
import enum
import math
from typing import Any, Optional

import numpy as np

from slvs_phase.features import as_features, seam_point
from slvs_phase.parameters import param
from slvs_servo.control import (ControlLaw, InteractionChoice, ServoLawParams, ServoSession,
                                SessionState, StopCriteria)
from slvs_servo.gains import AdaptiveGain, ConstantGain
from slvs_servo.interaction import check_features

#: Nanoseconds per second.
NS = 1_000_000_000
#: The sequencing modes.
MODES = ('step', 'continuous')
#: Status error fields before any valid feature set of a goal (error magnitudes are >= 0,
#: so -1 is unambiguous; the status's error array is then all zero).
UNKNOWN_ERROR = -1.0
#: Goal overrides are refused outside these ranges (the node parameters' ranges).
POSITION_TOLERANCE_RANGE = (1e-9, 0.1)        # m
ANGLE_TOLERANCE_RANGE = (1e-9, 0.5)           # rad
MAX_ITERATIONS_RANGE = (1, 1_000_000)


def stamp_to_ns(sec, nanosec):
    """A builtin_interfaces/Time (sec, nanosec) as int nanoseconds.

    Raises
    ------
    ValueError
        If sec < 0 or nanosec is outside [0, 1e9) (the message type allows both; such a
        stamp does not name a time).
    """
    sec, nanosec = int(sec), int(nanosec)
    if sec < 0:
        raise ValueError(f'invalid stamp: sec = {sec} is negative')
    if not 0 <= nanosec < NS:
        raise ValueError(f'invalid stamp: nanosec = {nanosec} is outside [0, 1e9)')
    return sec * NS + nanosec


def ns_to_stamp(ns):
    """Int nanoseconds (>= 0) as (sec, nanosec)."""
    ns = int(ns)
    if ns < 0:
        raise ValueError(f'a stamp cannot be negative, got {ns} ns')
    return ns // NS, ns % NS


class ServoState(enum.IntEnum):
    """The controller's state; the values are those of slvs_msgs/ServoStatus."""

    IDLE = 0              # no goal
    WAITING_FEATURES = 1  # goal active, waiting for fresh valid features
    MOVING = 2            # commanding a non-zero twist
    SETTLING = 3          # step mode: stopped, waiting for the next capture
    CONVERGED = 4         # error within tolerance; zero twist
    ABORTED = 5           # stopped with a reason
    CANCELED = 6          # canceled by the client


@dataclass(frozen=True)
class WorkingVolume:
    """Bounds on the seam centre S = (x_o + u y_s, y_s, z_o + w y_s) of any feature set.

    The rig's working volume (slvs_phase.calibration.default_rig): the projector covers the
    camera's view of the pipe at depths 0.3-0.6 m, and the camera (GO-5000M, 16 mm lens,
    half-angles atan(1280 / 3200) = 21.8 deg and atan(1024 / 3200) = 17.7 deg) sees
    |x| <= 0.24 m, |y| <= 0.19 m at 0.6 m. The defaults leave a margin of about 2 for other
    lenses and stand-offs: |S_x|, |S_y| <= 0.5 m, 0.1 m <= S_z <= 1.5 m. The axis direction
    is bounded by `check_features` (d_y / |d| >= 0.1, so |u|, |w| < 10), hence
    |x_o|, |z_o| <= 5.5 m. Desired features (goals, teach) outside are refused; measured
    ones are invalid (they never move the robot).

    Attributes
    ----------
    max_abs_x, max_abs_y : float
        Limits on |S_x| and |S_y|, m.
    min_depth, max_depth : float
        Limits on S_z, m.
    """

    max_abs_x: float = 0.5
    max_abs_y: float = 0.5
    min_depth: float = 0.1
    max_depth: float = 1.5

    def problem(self, s):
        """'' when the features' seam centre is inside the volume, else why not."""
        S = seam_point(s)
        if abs(S[0]) > self.max_abs_x or abs(S[1]) > self.max_abs_y \
                or not self.min_depth <= S[2] <= self.max_depth:
            return (f'the seam centre ({S[0]:.4g}, {S[1]:.4g}, {S[2]:.4g}) m is outside the '
                    f'working volume |x| <= {self.max_abs_x} m, |y| <= {self.max_abs_y} m, '
                    f'{self.min_depth} m <= z <= {self.max_depth} m')
        return ''

    def check_desired(self, s, what='desired features'):
        """`s` as (5,) float64 if finite, not degenerate and inside; ValueError otherwise."""
        s = check_features(s, what=what)
        reason = self.problem(s)
        if reason:
            raise ValueError(f'{what}: {reason}')
        return s


@dataclass(frozen=True)
class SequencerParams:
    """The servo_controller's sequencing parameters (ROS parameters of the node).

    The law's are `ServoLawParams`, the stop criteria's `StopCriteria` (slvs_servo.control).
    """

    mode: str = param('step', "'step' (move step_time, stop, capture, as in the paper) or "
                      "'continuous' (one iteration per new valid feature set)", choices=MODES)
    feature_max_age: float = param(
        2.0, 'features older than this (now - header.stamp) never move the robot', 's',
        lo=0.01, hi=60.0)
    step_time: float = param(0.2, 'step mode: duration of each move', 's', lo=0.001,
                             hi=60.0)
    settle_time: float = param(0.05, 'step mode: wait after each stop before capturing', 's',
                               lo=0.0, hi=60.0)
    capture_timeout: float = param(
        10.0, 'step mode: longest wait from a capture request to its features (then counted '
        'as lost)', 's', lo=0.1, hi=600.0)
    status_period: float = param(
        1.0, 'while idle, the last status is republished at this period (0: only on change)',
        's', lo=0.0, hi=3600.0)
    republish_rate: float = param(
        50.0, 'rate at which the current twist is republished while moving (downstream '
        'stops 0.1 s after the last Twist)', 'Hz', lo=10.0, hi=1000.0, read_only=True)
    camera_frame: str = param('camera_optical_frame', 'frame_id of the status header',
                              read_only=True)


_L, _C, _S = ServoLawParams, StopCriteria, SequencerParams


@dataclass(frozen=True)
class ServoParams:
    """Every setting of one goal's sequencing, flat (the node builds it from its parameters).

    Each default is that of the parameter class holding it (SequencerParams, ServoLawParams,
    StopCriteria): one home. `max_future_stamp` and `volume` are not ROS parameters.
    Units: s, m, rad, 1/s, Hz as named.

    Raises
    ------
    ValueError
        From construction on an unknown mode or interaction choice, gain_at_infinity above
        gain_at_zero, or any value the law or the stop criteria refuse.
    """

    mode: str = _S.mode
    interaction: str = _L.interaction
    gain: float = _L.gain
    adaptive_gain: bool = _L.adaptive_gain
    gain_at_zero: float = _L.gain_at_zero
    gain_at_infinity: float = _L.gain_at_infinity
    gain_slope_at_zero: float = _L.gain_slope_at_zero
    max_linear_speed: float = _L.max_linear_speed
    max_angular_speed: float = _L.max_angular_speed
    max_linear_acceleration: float = _L.max_linear_acceleration
    max_angular_acceleration: float = _L.max_angular_acceleration
    position_tolerance: float = _C.position_tolerance
    angle_tolerance: float = _C.angle_tolerance
    max_iterations: int = _C.max_iterations
    divergence_iterations: int = _C.divergence_iterations
    divergence_ratio: float = _C.divergence_ratio
    max_lost_features: int = _C.max_lost
    feature_max_age: float = _S.feature_max_age
    step_time: float = _S.step_time
    settle_time: float = _S.settle_time
    capture_timeout: float = _S.capture_timeout
    status_period: float = _S.status_period
    republish_rate: float = _S.republish_rate
    camera_frame: str = _S.camera_frame
    max_future_stamp: float = 0.1           # s, tolerated clock skew of feature stamps
    volume: WorkingVolume = field(default_factory=WorkingVolume)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f'mode must be one of {MODES}, got {self.mode!r}')
        InteractionChoice.parse(self.interaction)
        if self.gain_at_infinity > self.gain_at_zero:
            raise ValueError(f'gain_at_infinity ({self.gain_at_infinity}) must not exceed '
                             f'gain_at_zero ({self.gain_at_zero})')
        for name in ('feature_max_age', 'step_time', 'capture_timeout', 'republish_rate'):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0.0):
                raise ValueError(f'{name} must be a positive number, got '
                                 f'{getattr(self, name)!r}')
        for name in ('settle_time', 'status_period', 'max_future_stamp'):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f'{name} must be a number >= 0, got {getattr(self, name)!r}')
        self.law()
        self.criteria()

    @property
    def step_mode(self):
        return self.mode == 'step'

    def law(self):
        """The ControlLaw of these settings (acceleration 0 means no limit)."""
        if self.adaptive_gain:
            gain = AdaptiveGain(self.gain_at_zero, self.gain_at_infinity,
                                self.gain_slope_at_zero)
        else:
            gain = ConstantGain(self.gain)
        return ControlLaw(InteractionChoice.parse(self.interaction), gain,
                          self.max_linear_speed, self.max_angular_speed,
                          self.max_linear_acceleration or math.inf,
                          self.max_angular_acceleration or math.inf)

    def criteria(self, position_tolerance=0.0, angle_tolerance=0.0, max_iterations=0):
        """The StopCriteria, with a goal's overrides (0: these settings' value).

        Raises
        ------
        ValueError
            An override is NaN, infinite, negative or outside POSITION_TOLERANCE_RANGE,
            ANGLE_TOLERANCE_RANGE or MAX_ITERATIONS_RANGE.
        """
        pos = _override('position_tolerance', position_tolerance, self.position_tolerance,
                        POSITION_TOLERANCE_RANGE, 'm')
        ang = _override('angle_tolerance', angle_tolerance, self.angle_tolerance,
                        ANGLE_TOLERANCE_RANGE, 'rad')
        its = _override('max_iterations', max_iterations, self.max_iterations,
                        MAX_ITERATIONS_RANGE, '')
        return StopCriteria(pos, ang, int(its), int(self.divergence_iterations),
                            float(self.divergence_ratio), int(self.max_lost_features))


def _override(name, value, default, bounds, unit):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {value!r}') from None
    if v == 0.0:
        return default
    lo, hi = bounds
    if not (math.isfinite(v) and lo <= v <= hi):
        unit = f' {unit}' if unit else ''
        raise ValueError(f'{name} must be 0 (the controller default) or within [{lo:g}, '
                         f'{hi:g}]{unit}, got {value!r}')
    return v


@dataclass(frozen=True)
class FeatureSet:
    """One measured (or given) feature set, as the sequencer sees it.

    Attributes
    ----------
    s : (5,) ndarray
        [x_o, y_s, z_o, u, w] (m, m, m, 1, 1), possibly non-finite.
    stamp : int or None
        header.stamp in ns; None when the stamp was invalid (see `stamp_problem`).
    valid : bool
        The producer's validity flag.
    reason : str
        The producer's reason when invalid.
    axis_stamp, seam_stamp : int or None
        Stamps of the axis and seam measurements, ns (None: invalid).
    stamp_problem : str
        Why `stamp` is None ('' otherwise).
    source : object
        An opaque token carried back in `Finish.final_source` (the node passes the message).
    """

    s: np.ndarray
    stamp: Optional[int]
    valid: bool = True
    reason: str = ''
    axis_stamp: Optional[int] = None
    seam_stamp: Optional[int] = None
    stamp_problem: str = ''
    source: Any = None

    @classmethod
    def from_parts(cls, s, stamp, valid=True, reason='', axis_stamp=(0, 0),
                   seam_stamp=(0, 0), source=None):
        """Build from (sec, nanosec) pairs; an invalid header stamp is kept as a problem."""
        try:
            arr = np.asarray(s, dtype=np.float64).reshape(5)
        except (TypeError, ValueError):
            arr = np.full(5, math.nan)
        problem = ''
        try:
            ns = stamp_to_ns(*stamp)
        except (TypeError, ValueError) as exc:
            ns, problem = None, str(exc)

        def opt(pair):
            try:
                return stamp_to_ns(*pair)
            except (TypeError, ValueError):
                return None
        return cls(arr, ns, bool(valid), str(reason), opt(axis_stamp), opt(seam_stamp),
                   problem, source)


# -- actions ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Command:
    """Publish this non-zero twist (6,) [v (m/s), omega (rad/s)], camera optical frame."""

    twist: np.ndarray


@dataclass(frozen=True)
class Stop:
    """Publish a zero twist now; no more republishing."""


@dataclass(frozen=True)
class RequestCapture:
    """Call the capture service; answer with on_capture_done(capture_id, ...)."""

    capture_id: int


@dataclass(frozen=True)
class Status:
    """Publish the status.

    `error` is s - s* (5,) [m, m, m, 1, 1] of the last valid features of the current (or,
    when idle, the last) goal; zeros with position_error = angle_error = UNKNOWN_ERROR
    before any. `rejected` counts rejected feature sets since the start.
    """

    state: ServoState
    message: str
    iteration: int
    error: np.ndarray
    position_error: float
    angle_error: float
    rejected: int


@dataclass(frozen=True)
class Feedback:
    """Publish action feedback: the iteration, s - s* (5,) and the commanded twist (6,)."""

    iteration: int
    error: np.ndarray
    twist: np.ndarray


@dataclass(frozen=True)
class Log:
    """Log `text` at `level` ('info' or 'warning')."""

    level: str
    text: str


@dataclass(frozen=True)
class Finish:
    """End the action.

    Attributes
    ----------
    outcome : str
        'succeeded', 'aborted' or 'canceled'.
    message : str
    iterations : int
    final_error : (5,) ndarray or None
        s - s* of the last valid features (None: none came).
    final_source : object
        `FeatureSet.source` of the last feature set the law used (None: none).
    """

    outcome: str
    message: str
    iterations: int = 0
    final_error: Optional[np.ndarray] = None
    final_source: Any = None

    @property
    def converged(self):
        return self.outcome == 'succeeded'


@dataclass(frozen=True)
class TeachResult:
    """The answer to `Sequencer.teach`: s* (5,) and its stamps (ns), or why not."""

    success: bool
    message: str
    s: Optional[np.ndarray] = None
    stamp: int = 0
    axis_stamp: int = 0
    seam_stamp: int = 0
    source: Any = None


# -- the sequencer ---------------------------------------------------------------------------

class _Phase(enum.Enum):
    AWAITING = 'awaiting'      # step: a capture is out, waiting for features after stop_ns
    MOVING = 'moving'          # a non-zero twist is commanded
    SETTLING = 'settling'      # step: stopped, waiting settle_time before the capture
    WAITING = 'waiting'        # continuous: waiting for fresh valid features
    DONE = 'done'              # Finish emitted, waiting for close()


class _Goal:
    """State of the active goal (O(1) in iterations)."""

    __slots__ = ('session', 'params', 'phase', 'stop_ns', 'capture_id', 'capture_deadline',
                 'last_stamp', 'last_update', 'last_command', 'move_until', 'settle_until',
                 'twist', 'final_source', 'outcome')

    def __init__(self, session, params, now):
        self.session = session
        self.params = params
        self.phase = _Phase.WAITING
        self.stop_ns = now
        self.capture_id = None
        self.capture_deadline = None
        self.last_stamp = None
        self.last_update = now
        self.last_command = None
        self.move_until = None
        self.settle_until = None
        self.twist = np.zeros(6)
        self.final_source = None
        self.outcome = None


class Sequencer:
    """The servo controller's sequencing, one goal at a time (see the module docstring).

    Parameters
    ----------
    params : ServoParams, optional
        Settings for idle-time decisions (teach, heartbeat) and the default for goals;
        `start` may pass newer ones. Replace `params` at any time between goals.

    Attributes
    ----------
    state : ServoState
    rejected : int
        Feature sets rejected for their stamps since construction.
    """

    def __init__(self, params=None):
        self.params = params if params is not None else ServoParams()
        self.state = ServoState.IDLE
        self.message = 'ready'
        self.rejected = 0
        self._burst = 0
        self._burst_reason = ''
        self._burst_goal = None     # the goal (or None) the burst began under
        self._latest = None
        self._taught = None
        self._goal = None
        self._capture_seq = 0
        self._figures = (0, None, UNKNOWN_ERROR, UNKNOWN_ERROR)
        self._last_status = None

    # -- queries -------------------------------------------------------------------------

    @property
    def busy(self):
        """A goal is active or finished but not closed yet."""
        return self._goal is not None

    @property
    def goal_active(self):
        return self._goal is not None and self._goal.outcome is None

    @property
    def twist(self):
        """The twist commanded now (6,) (zero when not moving)."""
        g = self._goal
        return g.twist.copy() if g is not None else np.zeros(6)

    @property
    def taught(self):
        """The taught s* (TeachResult) or None."""
        return self._taught

    @property
    def latest(self):
        """The latest accepted FeatureSet or None."""
        return self._latest

    def status(self, message=None, now=None):
        """The Status of now (without changing the state)."""
        if message is not None:
            self.message = message
        iteration, error, pe, ae = self._figures
        if self._goal is not None:
            last = self._goal.session.last
            iteration = self._goal.session.iteration
            if last is not None and last.error is not None:
                error, pe, ae = last.error, last.position_error, last.angle_error
        st = Status(self.state, self.message, int(iteration),
                    np.zeros(5) if error is None else np.array(error, dtype=np.float64),
                    float(pe), float(ae), self.rejected)
        if now is not None:
            self._last_status = now
        return st

    def next_deadline(self):
        """The next time (ns) at which `tick` has something to do for the goal, or None.

        The ends of step-mode moves and settles, the capture deadline, the continuous-mode
        staleness limit. The node arms a one-shot timer for it, so that a move lasts
        `step_time` rather than a multiple of the tick period.
        """
        g = self._goal
        if g is None or g.outcome is not None:
            return None
        if g.phase is _Phase.MOVING:
            return g.move_until          # None in continuous mode: every tick checks
        if g.phase is _Phase.SETTLING:
            return g.settle_until
        if g.phase is _Phase.AWAITING:
            return g.capture_deadline
        if not g.params.step_mode:
            return g.last_update + round(g.params.feature_max_age * NS)
        return None

    # -- events --------------------------------------------------------------------------

    def start(self, now, s_star=None, use_taught=False, position_tolerance=0.0,
              angle_tolerance=0.0, max_iterations=0, params=None):
        """A goal was accepted; returns its first actions (a Finish when it is refused).

        Parameters
        ----------
        now : int
            ns.
        s_star : (5,) array_like, optional
            Desired features (ignored when `use_taught`).
        use_taught : bool
            Servo to the taught s*.
        position_tolerance, angle_tolerance, max_iterations
            The goal's overrides, m, rad and count; 0: the settings' value.
        params : ServoParams, optional
            Settings for this goal (default: `self.params`); kept for later goals.
        """
        if params is not None:
            self.params = params
        p = self.params
        if self._goal is not None:
            return self._refuse('another goal is active')
        try:
            if use_taught:
                if self._taught is None:
                    return self._refuse('no taught features (call servo/teach first)')
                target = self._taught.s
            else:
                target = p.volume.check_desired(s_star, 'desired features')
            criteria = p.criteria(position_tolerance, angle_tolerance, max_iterations)
            session = ServoSession(target, p.law(), criteria)
        except (TypeError, ValueError) as exc:
            return self._refuse(str(exc))
        self._goal = g = _Goal(session, p, now)
        self._figures = (0, None, UNKNOWN_ERROR, UNKNOWN_ERROR)
        self.message = 'goal accepted'
        out = [Log('info', f'servo_to: mode {p.mode}, s* = '
                   f'{np.round(session.s_star, 6).tolist()}'),
               self._set_status(now, 'goal accepted', ServoState.WAITING_FEATURES)]
        if p.step_mode:
            out += self._request_capture(now, g)
        return out

    def on_features(self, now, fs):
        """A feature set arrived."""
        now = int(now)
        problem = fs.stamp_problem or ('invalid stamp' if fs.stamp is None else '')
        if not problem and fs.stamp > now + round(self.params.max_future_stamp * NS):
            problem = (f'stamped {(fs.stamp - now) / NS:.3f} s in the future (more than '
                       f'max_future_stamp {self.params.max_future_stamp} s ahead)')
        if problem:
            return self._reject(now, problem)
        out = self._end_burst()
        self._latest = fs
        g = self._goal
        if g is None or g.outcome is not None:
            return out
        if g.params.step_mode:
            if g.phase is not _Phase.AWAITING or fs.stamp <= g.stop_ns:
                return out
        else:
            if g.last_stamp is not None and fs.stamp <= g.last_stamp:
                return out
            if g.last_stamp is None and fs.stamp < g.stop_ns and \
                    now - fs.stamp > round(g.params.feature_max_age * NS):
                return out    # a backlog from before the goal: not used, not a lost set
            g.last_stamp = fs.stamp
        return out + self._iterate(now, g, fs)

    def on_capture_done(self, now, capture_id, success, message=''):
        """The capture service answered request `capture_id` (failure: a lost set)."""
        g = self._goal
        if g is None or g.outcome is not None or g.phase is not _Phase.AWAITING \
                or capture_id != g.capture_id:
            return []
        if success:
            return []
        return self._lost(now, g, f'capture failed: {message or "no reason given"}')

    def cancel(self, now):
        """The client canceled: zero twist, CANCELED, Finish('canceled')."""
        g = self._goal
        if g is None or g.outcome is not None:
            return []
        g.session.abort('canceled by the client')
        return self._finish(now, g, 'canceled', 'canceled by the client', ServoState.CANCELED)

    def shutdown(self, now):
        """The node stops: zero twist and, with a goal, Finish('aborted')."""
        return self.abort(now, 'node shutting down')

    def abort(self, now, reason):
        """End an active goal from outside: zero twist, ABORTED, Finish('aborted')."""
        g = self._goal
        if g is None or g.outcome is not None:
            return [Stop()]
        g.session.abort(reason)
        return self._finish(now, g, 'aborted', reason, ServoState.ABORTED)

    def close(self, now):
        """The action was settled after a Finish: IDLE, with the goal's message."""
        g = self._goal
        if g is None:
            return []
        last = g.session.last
        if last is not None and last.error is not None:
            self._figures = (g.session.iteration, last.error, last.position_error,
                             last.angle_error)
        else:
            self._figures = (g.session.iteration, None, UNKNOWN_ERROR, UNKNOWN_ERROR)
        message = g.outcome.message if g.outcome is not None else self.message
        self._goal = None
        out = [self._set_status(now, message, ServoState.IDLE)]
        return out + self._end_burst()

    def tick(self, now):
        """Time passed: republish, end moves and settles, count timeouts, heartbeat."""
        now = int(now)
        g = self._goal
        if g is None or g.outcome is not None:
            period = self.params.status_period
            if period > 0.0 and (self._last_status is None
                                 or now - self._last_status >= round(period * NS)):
                return [self.status(now=now)]
            return []
        p = g.params
        if g.phase is _Phase.MOVING:
            if p.step_mode:
                if now >= g.move_until:
                    return self._end_step(now, g)
                return [Command(g.twist.copy())]
            if self._latest is None or self._usable(now, self._latest, p):
                reason = 'features stale or lost while moving'
                out = self._stop(g)
                step = g.session.update(None, valid=False, reason=reason)
                g.last_update = now
                g.phase = _Phase.WAITING
                if step.state is SessionState.ABORTED:
                    return out + self._finish(now, g, 'aborted', step.reason,
                                              ServoState.ABORTED)
                return out + [self._set_status(now, reason, ServoState.WAITING_FEATURES)]
            return [Command(g.twist.copy())]
        if g.phase is _Phase.SETTLING:
            if now >= g.settle_until:
                return self._request_capture(now, g)
            return []
        if p.step_mode:
            if g.phase is _Phase.AWAITING and now >= g.capture_deadline:
                return self._lost(now, g, f'no features within capture_timeout '
                                  f'{p.capture_timeout} s of the capture request')
            return []
        age = (now - g.last_update) / NS
        if now - g.last_update >= round(p.feature_max_age * NS):
            g.last_update = now
            step = g.session.update(None, valid=False,
                                    reason=f'no new features for {age:.2f} s')
            if step.state is SessionState.ABORTED:
                return self._finish(now, g, 'aborted', step.reason, ServoState.ABORTED)
            return [self._set_status(now, step.reason, ServoState.WAITING_FEATURES)]
        return []

    def teach(self, now, fs=None):
        """Store s* from `fs`, or (None) from the latest accepted set if usable now.

        Returns a TeachResult. Its stamps are the source set's; where one is zero or invalid,
        the header stamp stands in for the axis and seam stamps, and `now` for the header.
        """
        p = self.params
        if fs is None:
            fs = self._latest
            if fs is None:
                return TeachResult(False, 'not taught: no features received yet')
            reason = self._usable(now, fs, p)
            if reason:
                return TeachResult(False, f'not taught: {reason}')
        try:
            s = p.volume.check_desired(fs.s, 'taught features')
        except (TypeError, ValueError) as exc:
            return TeachResult(False, f'not taught: {exc}')

        stamp = int(fs.stamp) if fs.stamp else int(now)
        self._taught = TeachResult(True, 'taught s* = [' + ', '.join(f'{v:.6g}' for v in s)
                                   + ']', s, stamp, int(fs.axis_stamp or stamp),
                                   int(fs.seam_stamp or stamp), fs.source)
        return self._taught

    # -- internals -----------------------------------------------------------------------

    def _set_status(self, now, message, state=None):
        if state is not None:
            self.state = state
        return self.status(message, now=now)

    def _refuse(self, problem):
        message = f'goal refused: {problem}'
        return [Log('warning', message), Finish('aborted', message)]

    def _reject(self, now, problem):
        self.rejected += 1
        g = self._goal
        # a burst belongs to one goal (or to the time between goals): a late set of the
        # last goal must not hide the first rejection of the next one from the log
        out = self._end_burst() if self._burst and self._burst_goal is not g else []
        self._burst += 1
        if self._burst == 1:
            self._burst_reason, self._burst_goal = problem, g
            out.append(Log('warning', f'feature set rejected: {problem}; holding zero '
                           'velocity (further rejections are counted until a set is '
                           'accepted)'))
        if g is not None and g.outcome is None and g.phase is _Phase.MOVING \
                and not g.params.step_mode:
            out += self._stop(g)
            g.phase = _Phase.WAITING
            out.append(self._set_status(now, f'features rejected: {problem}',
                                        ServoState.WAITING_FEATURES))
        return out

    def _end_burst(self):
        n, self._burst, self._burst_goal = self._burst, 0, None
        if n > 1:
            return [Log('warning', f'{n} feature sets rejected in a row (first: '
                        f'{self._burst_reason})')]
        return []

    def _usable(self, now, fs, p):
        """'' when `fs` may drive the robot at `now`, else the reason it may not."""
        if not fs.valid:
            return f'features flagged invalid: {fs.reason or "no reason given"}'
        try:
            s = as_features(fs.s, 'features')
        except (TypeError, ValueError) as exc:
            return str(exc)
        outside = p.volume.problem(s)
        if outside:
            return f'features: {outside}'
        age = math.inf if not fs.stamp else (now - fs.stamp) / NS
        if age > p.feature_max_age:
            return (f'stale features (age {age:.3f} s > feature_max_age '
                    f'{p.feature_max_age} s)')
        return ''

    def _stop(self, g):
        g.twist = np.zeros(6)
        g.move_until = None
        return [Stop()]

    def _request_capture(self, now, g):
        self._capture_seq += 1
        g.stop_ns = now
        g.phase = _Phase.AWAITING
        g.capture_id = self._capture_seq
        g.capture_deadline = now + round(g.params.capture_timeout * NS)
        g.settle_until = None
        return [self._set_status(now, 'capturing', ServoState.WAITING_FEATURES),
                RequestCapture(g.capture_id)]

    def _end_step(self, now, g):
        out = self._stop(g)
        out.append(self._set_status(now, 'stopped; settling', ServoState.SETTLING))
        if g.params.settle_time > 0.0:
            g.phase = _Phase.SETTLING
            g.settle_until = now + round(g.params.settle_time * NS)
            return out
        return out + self._request_capture(now, g)

    def _lost(self, now, g, reason):
        """A step-mode iteration without features: count it, then capture again."""
        g.phase = _Phase.WAITING
        out = [Log('warning', f'no features: {reason}')]
        step = g.session.update(None, valid=False, reason=reason)
        if step.state is SessionState.ABORTED:
            return out + self._finish(now, g, 'aborted', step.reason, ServoState.ABORTED)
        out.append(self._set_status(now, reason, ServoState.WAITING_FEATURES))
        return out + self._request_capture(now, g)

    def _iterate(self, now, g, fs):
        p = g.params
        g.phase = _Phase.WAITING
        reason = self._usable(now, fs, p)
        dt = (now - g.last_command) / NS if g.last_command is not None else None
        g.last_update = now
        out = []
        if reason:
            out.append(Log('warning', f'not moving: {reason}'))
            step = g.session.update(None, valid=False, reason=reason)
        else:
            g.final_source = fs.source
            step = g.session.update(fs.s, dt=dt if dt else None)
        if step.state is SessionState.CONVERGED:
            return out + self._finish(
                now, g, 'succeeded', f'converged in {step.iteration} iterations (position '
                f'error {step.position_error * 1e3:.4f} mm, angle error '
                f'{math.degrees(step.angle_error):.4f} deg)', ServoState.CONVERGED)
        if step.state is SessionState.ABORTED:
            return out + self._finish(now, g, 'aborted', step.reason, ServoState.ABORTED)
        if step.state is SessionState.WAITING:
            out += self._stop(g)
            out.append(self._set_status(now, step.reason, ServoState.WAITING_FEATURES))
            if p.step_mode:
                out += self._request_capture(now, g)
            return out
        # MOVING: a valid, fresh feature set gave a twist
        g.last_command = now
        g.twist = np.array(step.twist, dtype=np.float64)
        g.phase = _Phase.MOVING
        if p.step_mode:
            g.move_until = now + round(p.step_time * NS)
        out += [Command(g.twist.copy()), Feedback(step.iteration, step.error.copy(),
                                                  g.twist.copy()),
                self._set_status(now, f'iteration {step.iteration}', ServoState.MOVING)]
        return out

    def _finish(self, now, g, outcome, message, state):
        out = self._stop(g)
        g.phase = _Phase.DONE
        last = g.session.last
        error = None if last is None or last.error is None else last.error.copy()
        g.outcome = Finish(outcome, message, g.session.iteration, error, g.final_source)
        out.append(Log('info' if outcome == 'succeeded' else 'warning',
                       f'servo_to {outcome} after {g.session.iteration} iterations: '
                       f'{message}'))
        out.append(self._set_status(now, message, state))
        out.append(g.outcome)
        return out
