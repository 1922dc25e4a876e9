"""servo_controller: servo the camera until the pipe features equal the desired ones.

Interfaces (namespace /slvs, docs/CONVENTIONS.md):
- subscribes `features` (slvs_msgs/ServoFeatures);
- publishes `cmd_vel` (geometry_msgs/Twist, camera velocity in the camera optical frame)
  and `servo/status` (slvs_msgs/ServoStatus) on every change and iteration;
- action server `servo/servo_to` (slvs_msgs/action/ServoTo), one goal at a time;
- service `servo/teach` (slvs_msgs/srv/TeachFeatures): store s*;
- client `capture` (slvs_msgs/srv/Capture, the trigger driver) in step mode.

Step mode (the paper's): capture, wait for features stamped after the stop, move for
`step_time` at the law's twist, publish zero, wait `settle_time`, capture again. Continuous
mode: one iteration per new valid feature set. While moving, the twist is republished at
`republish_rate` (downstream stops after 0.1 s without a Twist) and a zero Twist goes out at
every stop, cancel, abort and shutdown. A non-zero twist only ever comes from a valid
feature set whose stamp is newer than the last stop (step mode) and younger than
`feature_max_age`.

The law itself (slvs_servo.control) is pure; this node converts, times and publishes. It
does no heavy work (a 5 x 6 pseudo-inverse per iteration), so its callbacks run on the
executor. The action's execute callback waits for the goal's end: under a
MultiThreadedExecutor (what `main` uses; compose it in one with >= 2 threads) it blocks one
pool thread on an Event; under a single-threaded executor it falls back to awaiting an rclpy
Future, which works but keeps that executor polling. One lock guards the goal state.
"""

from dataclasses import dataclass
import math
import threading

from geometry_msgs.msg import Twist
import numpy as np
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.duration import Duration
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.task import Future
from rclpy.time import Time
from slvs_msgs.action import ServoTo
from slvs_msgs.msg import ServoFeatures, ServoStatus
from slvs_msgs.srv import Capture, TeachFeatures
from slvs_phase.features import as_features
from slvs_phase.parameters import param
from slvs_phase.ros.conversions import (
    array_to_features, array_to_twist as twist_to_msg, features_to_array)
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters
from slvs_servo.control import ServoLawParams, ServoSession, SessionState, StopCriteria
from slvs_servo.interaction import check_features, DegenerateFeaturesError

MODES = ('step', 'continuous')


def _locked(method):
    """Run a callback under the node's lock (the action runs on another thread)."""
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    wrapper.__name__ = method.__name__
    wrapper.__doc__ = method.__doc__
    return wrapper


@dataclass(frozen=True)
class ServoControllerNodeParams:
    """The servo_controller's sequencing parameters.

    The law's are ServoLawParams, the stop criteria's StopCriteria.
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
    republish_rate: float = param(
        50.0, 'rate at which the current twist is republished while moving (downstream '
        'stops 0.1 s after the last Twist)', 'Hz', lo=10.0, hi=1000.0, read_only=True)
    camera_frame: str = param('camera_optical_frame', 'frame_id of the status header',
                              read_only=True)


#: the parameter classes of this node, in declaration order (README table, YAML tests)
PARAMETER_CLASSES = (ServoControllerNodeParams, ServoLawParams, StopCriteria)


class _Goal:
    """Book-keeping of the active goal."""

    def __init__(self, handle, session, s_star_msg):
        self.handle = handle
        self.session = session
        self.s_star_msg = s_star_msg
        self.done = Future()
        self.event = threading.Event()
        self.outcome = None          # ('succeeded' | 'aborted' | 'canceled', message)
        self.stop_time = None        # rclpy Time of the last stop (step mode)
        self.awaiting = False        # step mode: waiting for features newer than stop_time
        self.capture_deadline = None
        self.last_stamp = None       # stamp of the last feature set used (continuous)
        self.last_update = None      # when the session last received a feature set
        self.last_command_time = None
        self.final_features = None
        self.moving_until = None
        self.capture_pending = False


class ServoController(Node):
    """servo_controller: see the module docstring and the package README."""

    def __init__(self, **kwargs):
        super().__init__('servo_controller', namespace='slvs', **kwargs)
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES)

        self._cmd_pub = self.create_publisher(Twist, 'cmd_vel', 10)
        self._status_pub = self.create_publisher(ServoStatus, 'servo/status', 10)
        self._features_sub = self.create_subscription(ServoFeatures, 'features',
                                                      self._on_features, 10)
        self._capture = self.create_client(Capture, 'capture')
        self._teach_srv = self.create_service(TeachFeatures, 'servo/teach', self._on_teach)
        self._lock = threading.RLock()
        self._shutting_down = False
        self._action = ActionServer(self, ServoTo, 'servo/servo_to',
                                    execute_callback=self._execute,
                                    goal_callback=self._on_goal,
                                    cancel_callback=self._on_cancel,
                                    callback_group=ReentrantCallbackGroup())
        self._latest = None          # latest ServoFeatures message
        self._taught = None          # ServoFeatures message of s*
        self._goal = None
        self._twist = np.zeros(6)    # the twist being commanded now
        self._state = ServoStatus.IDLE
        self._step_timer = None      # step mode: ends a move after step_time
        self._settle_timer = None    # step mode: capture after settle_time
        rate = self._p('republish_rate')
        self._tick = self.create_timer(1.0 / rate, self._on_tick)
        self._publish_status('ready')
        self.get_logger().info(f'servo_controller ready ({self._p("mode")} mode)')

    # -- parameters --------------------------------------------------------------------------

    def _p(self, name):
        return self.parameters[name]

    def _make_law(self):
        return self.parameters.build(ServoLawParams).law()

    def _make_criteria(self, goal):
        return StopCriteria(goal.position_tolerance or self._p('position_tolerance'),
                            goal.angle_tolerance or self._p('angle_tolerance'),
                            int(goal.max_iterations or self._p('max_iterations')),
                            int(self._p('divergence_iterations')),
                            float(self._p('divergence_ratio')),
                            int(self._p('max_lost_features')))

    # -- publishing --------------------------------------------------------------------------

    def _command(self, twist):
        self._twist = np.array(twist, dtype=np.float64)
        self._cmd_pub.publish(twist_to_msg(self._twist))

    def _stop(self):
        """Zero twist at once, and no more republishing of the old one."""
        self._cancel_timers()
        self._command(np.zeros(6))
        if self._goal is not None:
            self._goal.moving_until = None

    def _publish_status(self, message='', state=None):
        if state is not None:
            self._state = state
        msg = ServoStatus()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self._p('camera_frame')
        msg.state = self._state
        msg.message = message
        msg.position_error = math.nan
        msg.angle_error = math.nan
        if self._goal is not None:
            last = self._goal.session.last
            msg.iteration = self._goal.session.iteration
            if last is not None and last.error is not None:
                msg.error = [float(v) for v in last.error]
                msg.position_error = float(last.position_error)
                msg.angle_error = float(last.angle_error)
        self._status_pub.publish(msg)

    # -- features, teach -------------------------------------------------------------------

    def _age(self, msg):
        """Age of a feature set, s (inf when it carries no stamp)."""
        stamp = Time.from_msg(msg.header.stamp, clock_type=self.get_clock().clock_type)
        if stamp.nanoseconds == 0:
            return math.inf
        return (self.get_clock().now() - stamp).nanoseconds * 1e-9

    def _usable(self, msg):
        """'' when `msg` may drive the robot, else the reason it may not."""
        if not msg.valid:
            return f'features flagged invalid: {msg.reason or "no reason given"}'
        try:
            as_features(features_to_array(msg), 'features')
        except ValueError as exc:
            return str(exc)
        age = self._age(msg)
        if age > self._p('feature_max_age'):
            return (f'stale features (age {age:.3f} s > feature_max_age '
                    f'{self._p("feature_max_age")} s)')
        return ''

    @_locked
    def _on_features(self, msg):
        self._latest = msg
        g = self._goal
        if g is None or g.outcome is not None:
            return
        stamp = Time.from_msg(msg.header.stamp, clock_type=self.get_clock().clock_type)
        if self._p('mode') == 'step':
            if not g.awaiting or g.stop_time is None or stamp <= g.stop_time:
                return
            g.awaiting = False
        else:
            if g.last_stamp is not None and stamp <= g.last_stamp:
                return
            g.last_stamp = stamp
        self._iterate(msg)

    @_locked
    def _on_teach(self, request, response):
        if request.from_current:
            msg = self._latest
            reason = 'no features received yet' if msg is None else self._usable(msg)
        else:
            msg = request.features
            reason = ''
        if not reason:
            try:
                check_features(features_to_array(msg), what='taught features')
            except ValueError as exc:
                reason = str(exc)
        if reason:
            response.success = False
            response.message = f'not taught: {reason}'
            self.get_logger().warning(response.message)
            return response
        taught = array_to_features(features_to_array(msg), msg.header)
        self._taught = taught
        response.success = True
        response.features = taught
        response.message = 'taught s* = [' + ', '.join(
            f'{v:.6g}' for v in features_to_array(taught)) + ']'
        self.get_logger().info(response.message)
        return response

    # -- the goal ----------------------------------------------------------------------------

    @_locked
    def _on_goal(self, goal_request):
        if self._goal is not None:
            self.get_logger().warning('servo_to refused: another goal is active')
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    @_locked
    def _on_cancel(self, goal_handle):
        g = self._goal
        if g is not None and g.handle is goal_handle and g.outcome is None:
            self._stop()
            g.session.abort('canceled by the client')
            self._finish('canceled', 'canceled by the client', ServoStatus.CANCELED)
        return CancelResponse.ACCEPT

    async def _execute(self, goal_handle):
        with self._lock:
            g = self._start_goal(goal_handle)
        if isinstance(g, ServoTo.Result):
            return g
        if isinstance(self.executor, MultiThreadedExecutor):
            g.event.wait()
        else:
            self.get_logger().warning('servo_controller runs under a single-threaded executor: '
                                      'the goal wait polls; use a MultiThreadedExecutor',
                                      once=True)
            await g.done
        with self._lock:
            if self._shutting_down:
                return ServoTo.Result(message='node shutting down')
            return self._end_goal(g)

    def _start_goal(self, goal_handle):
        """Set the goal up; returns its _Goal, or the Result when it was refused."""
        request = goal_handle.request
        result = ServoTo.Result()
        if request.use_taught:
            s_star_msg = self._taught
            problem = 'no taught features (call servo/teach first)' if s_star_msg is None \
                else ''
        else:
            s_star_msg = request.desired
            problem = ''
        session = None
        if self._goal is not None:
            problem = 'another goal is active'
        if not problem:
            try:
                s_star = check_features(features_to_array(s_star_msg),
                                        what='desired features')
                session = ServoSession(s_star, self._make_law(), self._make_criteria(request))
            except (TypeError, ValueError) as exc:
                problem = str(exc)
        if problem:
            result.message = f'goal refused: {problem}'
            self.get_logger().warning(result.message)
            goal_handle.abort()
            return result

        self._goal = g = _Goal(goal_handle, session, s_star_msg)
        g.last_update = self.get_clock().now()
        self.get_logger().info(f'servo_to: mode {self._p("mode")}, s* = '
                               f'{np.round(session.s_star, 6).tolist()}')
        self._make_step_timers()
        self._publish_status('goal accepted', ServoStatus.WAITING_FEATURES)
        if self._p('mode') == 'step':
            self._request_capture()
        return g

    def _end_goal(self, g):
        """Settle the goal handle and build the Result once the goal is over."""
        goal_handle, session = g.handle, g.session
        outcome, message = g.outcome
        result = ServoTo.Result()
        last = session.last
        result.converged = outcome == 'succeeded'
        result.iterations = session.iteration
        if last is not None and last.error is not None:
            result.final_error = [float(v) for v in last.error]
        if g.final_features is not None:
            result.final_features = g.final_features
        result.message = message
        if outcome == 'succeeded':
            goal_handle.succeed()
        elif outcome == 'canceled' and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        self._goal = None
        self._publish_status(message, ServoStatus.IDLE)
        return result

    def _finish(self, outcome, message, state):
        g = self._goal
        if g is None or g.outcome is not None:
            return
        self._stop()
        g.outcome = (outcome, message)
        # Two call sites: rclpy refuses one call site logging at changing severities.
        text = f'servo_to {outcome} after {g.session.iteration} iterations: {message}'
        if outcome == 'succeeded':
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        self._publish_status(message, state)
        if outcome != 'canceled':
            self._release(g)

    @staticmethod
    def _release(g):
        """Wake the execute callback of goal `g`."""
        if not g.event.is_set():
            g.done.set_result(g.outcome)
            g.event.set()

    def _iterate(self, msg):
        """One control iteration on the feature set `msg` (already known to be new)."""
        g = self._goal
        now = self.get_clock().now()
        reason = self._usable(msg)
        dt = None
        if g.last_command_time is not None:
            dt = (now - g.last_command_time).nanoseconds * 1e-9
        g.last_update = now
        if reason:
            self.get_logger().warning(f'not moving: {reason}')
            step = g.session.update(None, valid=False, reason=reason)
        else:
            g.final_features = msg
            try:
                step = g.session.update(features_to_array(msg), dt=dt if dt else None)
            except DegenerateFeaturesError as exc:  # pragma: no cover - session catches it
                step = g.session.abort(str(exc))
        if step.state is SessionState.CONVERGED:
            self._finish('succeeded', f'converged in {step.iteration} iterations '
                         f'(position error {step.position_error * 1e3:.4f} mm, angle error '
                         f'{math.degrees(step.angle_error):.4f} deg)', ServoStatus.CONVERGED)
            return
        if step.state is SessionState.ABORTED:
            self._finish('aborted', step.reason, ServoStatus.ABORTED)
            return
        if step.state is SessionState.WAITING:
            self._stop()
            self._publish_status(step.reason, ServoStatus.WAITING_FEATURES)
            if self._p('mode') == 'step':
                self._request_capture()
            return
        # MOVING: a valid, fresh feature set gave a twist
        g.last_command_time = now
        self._command(step.twist)
        feedback = ServoTo.Feedback()
        feedback.iteration = step.iteration
        feedback.error = [float(v) for v in step.error]
        feedback.twist = twist_to_msg(step.twist)
        g.handle.publish_feedback(feedback)
        self._publish_status(f'iteration {step.iteration}', ServoStatus.MOVING)
        if self._p('mode') == 'step':
            self._step_timer.reset()

    # -- step mode sequence -------------------------------------------------------------------

    def _make_step_timers(self):
        """(Re)create the step and settle timers, disarmed, with the current periods.

        Persistent timers armed with reset() and disarmed with cancel(): destroying a timer
        from inside its own callback under the multi-threaded executor can stall the others.
        """
        for timer in (self._step_timer, self._settle_timer):
            if timer is not None:
                self.destroy_timer(timer)
        self._step_timer = self.create_timer(self._p('step_time'), self._end_step)
        self._step_timer.cancel()
        self._settle_timer = self.create_timer(max(self._p('settle_time'), 1e-3),
                                               self._end_settle)
        self._settle_timer.cancel()

    def _cancel_timers(self):
        for timer in (self._step_timer, self._settle_timer):
            if timer is not None:
                timer.cancel()

    @_locked
    def _end_settle(self):
        self._settle_timer.cancel()
        self._request_capture()

    @_locked
    def _end_step(self):
        g = self._goal
        self._step_timer.cancel()
        self._stop()
        if g is None or g.outcome is not None:
            return
        self._publish_status('stopped; settling', ServoStatus.SETTLING)
        settle = self._p('settle_time')
        if settle > 0.0:
            self._settle_timer.reset()
        else:
            self._request_capture()

    @_locked
    def _request_capture(self):
        g = self._goal
        if g is None or g.outcome is not None:
            return
        now = self.get_clock().now()
        g.stop_time = now
        g.awaiting = True
        g.capture_deadline = now + Duration(seconds=self._p('capture_timeout'))
        self._publish_status('capturing', ServoStatus.WAITING_FEATURES)
        if not self._capture.service_is_ready():
            # Counted as lost at the deadline; the tick retries when the service appears.
            self.get_logger().warning('capture service not available; waiting for it',
                                      throttle_duration_sec=5.0)
            g.capture_pending = True
            return
        g.capture_pending = False
        future = self._capture.call_async(Capture.Request())
        future.add_done_callback(lambda f, goal=g: self._on_capture_done(f, goal))

    @_locked
    def _on_capture_done(self, future, goal):
        if goal is not self._goal or goal.outcome is not None or not goal.awaiting:
            return
        try:
            response = future.result()
        except Exception as exc:  # noqa: B902 - a failed call must not kill the node
            response = None
            message = f'capture call failed: {exc}'
        else:
            message = response.message
        if response is None or not response.success:
            self._lost(f'capture failed: {message or "no reason given"}')

    def _lost(self, reason):
        """A step-mode iteration that produced no features: count it, then capture again."""
        g = self._goal
        g.awaiting = False
        self.get_logger().warning(f'no features: {reason}')
        step = g.session.update(None, valid=False, reason=reason)
        if step.state is SessionState.ABORTED:
            self._finish('aborted', step.reason, ServoStatus.ABORTED)
        else:
            self._publish_status(reason, ServoStatus.WAITING_FEATURES)
            self._request_capture()

    # -- periodic ----------------------------------------------------------------------------

    @_locked
    def _on_tick(self):
        g = self._goal
        if g is None:
            return
        if g.outcome is not None:
            # A cancel is released here, not in the cancel callback: the goal handle
            # enters CANCELING only after that callback returned.
            if g.handle.is_cancel_requested or not g.handle.is_active:
                self._release(g)
            return
        now = self.get_clock().now()
        if self._state == ServoStatus.MOVING and np.any(self._twist):
            if self._p('mode') == 'continuous' and (
                    self._latest is None or self._usable(self._latest)):
                # the features behind this twist went stale (or turned invalid)
                self._stop()
                reason = 'features stale or lost while moving'
                step = g.session.update(None, valid=False, reason=reason)
                g.last_update = now
                if step.state is SessionState.ABORTED:
                    self._finish('aborted', step.reason, ServoStatus.ABORTED)
                else:
                    self._publish_status(reason, ServoStatus.WAITING_FEATURES)
                return
            self._cmd_pub.publish(twist_to_msg(self._twist))
            return
        if self._p('mode') == 'step':
            if g.awaiting and getattr(g, 'capture_pending', False) \
                    and self._capture.service_is_ready():
                g.capture_pending = False
                future = self._capture.call_async(Capture.Request())
                future.add_done_callback(lambda f, goal=g: self._on_capture_done(f, goal))
            if g.awaiting and g.capture_deadline is not None and now > g.capture_deadline:
                self._lost(f'no features within capture_timeout '
                           f'{self._p("capture_timeout")} s of the capture request')
        else:
            age = (now - g.last_update).nanoseconds * 1e-9
            if age > self._p('feature_max_age'):
                g.last_update = now
                step = g.session.update(None, valid=False,
                                        reason=f'no new features for {age:.2f} s')
                if step.state is SessionState.ABORTED:
                    self._finish('aborted', step.reason, ServoStatus.ABORTED)
                else:
                    self._publish_status(step.reason, ServoStatus.WAITING_FEATURES)

    def destroy_node(self):
        with self._lock:
            self._shutting_down = True
            g = self._goal
            if g is not None:
                if g.outcome is None:
                    g.session.abort('node shutting down')
                    g.outcome = ('aborted', 'node shutting down')
                self._release(g)   # the execute callback must not block the exit
            try:
                self._stop()       # best effort: the context may already be shut down
            except Exception:  # noqa: B902 - shutdown must go on
                pass
        self._action.destroy()
        super().destroy_node()


def main(args=None):
    """Run the servo_controller (exit status: 0, or 2 for a refused start-up parameter).

    >= 2 executor threads: the action's execute callback blocks one while a goal runs.
    """
    return run_node(ServoController, args, threads=3, name='servo_controller')


if __name__ == '__main__':
    raise SystemExit(main())
