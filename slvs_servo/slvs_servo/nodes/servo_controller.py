"""servo_controller: servo the camera until the pipe features equal the desired ones.

Interfaces (namespace /slvs, docs/CONVENTIONS.md):
- subscribes `features` (slvs_msgs/ServoFeatures);
- publishes `cmd_vel` (geometry_msgs/Twist, camera velocity in the camera optical frame)
  and `servo/status` (slvs_msgs/ServoStatus, reliable, transient local, depth 10: a late
  joiner gets the last statuses, newest last) on every change and iteration, and every
  `status_period` while idle;
- action server `servo/servo_to` (slvs_msgs/action/ServoTo), one goal at a time; a goal
  with bad tolerances, iteration limit or desired features is accepted and aborted at once
  with the reason in the result's `message`;
- service `servo/teach` (slvs_msgs/srv/TeachFeatures): store s*;
- client `capture` (slvs_msgs/srv/Capture, the trigger driver) in step mode.

The sequencing (step and continuous mode, timeouts, what may move the robot) is the pure
`slvs_servo.sequencer.Sequencer`; this node converts messages to its events, calls it under
one lock, and carries out the actions it returns (publish, call the capture service, settle
the action). Time is the node clock's, in int nanoseconds. A tick timer at `republish_rate`
and a one-shot wake timer at `Sequencer.next_deadline()` (the exact end of a step-mode move
or settle) drive it. No exception escapes a callback: one that would is logged, the robot
gets a zero twist and an active goal aborts with the reason.

The action's execute callback waits for the goal's end: under a MultiThreadedExecutor (what
`main` uses; compose it in one with >= 2 threads) it blocks one pool thread on an Event;
under a single-threaded executor it falls back to awaiting an rclpy Future, which works but
keeps that executor polling. Finished goals are kept by the action server for
`RESULT_TIMEOUT` s (rclpy's default is 900 s, which grew the process by every goal of the
last 15 minutes).
"""

import threading

from geometry_msgs.msg import Twist
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from slvs_msgs.action import ServoTo
from slvs_msgs.msg import ServoFeatures, ServoStatus
from slvs_msgs.srv import Capture, TeachFeatures
from slvs_phase.ros.conversions import array_to_twist as twist_to_msg, features_to_array
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters
from slvs_servo.control import ServoLawParams, StopCriteria
from slvs_servo.sequencer import (Command, FeatureSet, Feedback, Finish, Log, ns_to_stamp,
                                  RequestCapture, Sequencer, SequencerParams, ServoParams,
                                  Status, Stop)

#: How long the action server keeps a finished goal's result, s.
RESULT_TIMEOUT = 30.0
#: Period of the parked (disarmed) wake timer, ns: an hour.
_WAKE_PARKED_NS = 3600 * 10**9
#: ServoParams fields that are node parameters.
_SERVO_PARAMS = tuple(f for f in ServoParams.__dataclass_fields__
                      if f not in ('max_future_stamp', 'volume'))
#: servo/status: reliable, transient local, keep last 10. Depth 1 ("latched") lost statuses
#: published back to back (a CONVERGED replaced by the IDLE after it before delivery, seen
#: under load): 10 keeps every live status and gives a late joiner the last ones, newest last.
STATUS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)


def feature_set_from_msg(msg):
    """A sequencer FeatureSet of a ServoFeatures message (invalid stamps kept as problems)."""
    return FeatureSet.from_parts(features_to_array(msg),
                                 (msg.header.stamp.sec, msg.header.stamp.nanosec),
                                 msg.valid, msg.reason,
                                 (msg.axis_stamp.sec, msg.axis_stamp.nanosec),
                                 (msg.seam_stamp.sec, msg.seam_stamp.nanosec), source=msg)


def _stamp_msg(msg, ns):
    msg.sec, msg.nanosec = ns_to_stamp(ns)
    return msg


def _guarded(method):
    """Run a callback under the node's lock; an exception stops the robot, never the node."""
    def wrapper(self, *args, **kwargs):
        with self._lock:
            try:
                return method(self, *args, **kwargs)
            except Exception as exc:  # noqa: B902 - a callback must never kill the node
                self._internal_error(method.__name__, exc)
    wrapper.__name__ = method.__name__
    wrapper.__doc__ = method.__doc__
    return wrapper


#: The node's parameter classes, in declaration order (README table, YAML tests).
PARAMETER_CLASSES = (SequencerParams, ServoLawParams, StopCriteria)
#: The former name of the sequencing parameters.
ServoControllerNodeParams = SequencerParams


class ServoController(Node):
    """servo_controller: see the module docstring and the package README."""

    #: its executor's threads (`slvs_phase.ros.executor.node_executor`): >= 2, the action's
    #: execute callback blocks one while a goal runs
    executor_threads = 3

    def __init__(self, **kwargs):
        super().__init__('servo_controller', namespace='slvs', **kwargs)
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES,
                                         on_change=self._on_parameters_set)
        self._lock = threading.RLock()
        self._shutting_down = False
        self._seq = Sequencer(self._params())
        self._goal = None            # the _ActiveGoal of the action being served
        self._wake_at = None         # ns the wake timer is armed for
        self._cmd_pub = self.create_publisher(Twist, 'cmd_vel', 10)
        self._status_pub = self.create_publisher(ServoStatus, 'servo/status', STATUS_QOS)
        self._features_sub = self.create_subscription(ServoFeatures, 'features',
                                                      self._on_features, 10)
        self._capture = self.create_client(Capture, 'capture')
        self._teach_srv = self.create_service(TeachFeatures, 'servo/teach', self._on_teach)
        self._action = ActionServer(self, ServoTo, 'servo/servo_to',
                                    execute_callback=self._execute,
                                    goal_callback=self._on_goal,
                                    cancel_callback=self._on_cancel,
                                    callback_group=ReentrantCallbackGroup(),
                                    result_timeout=RESULT_TIMEOUT)
        self._tick = self.create_timer(1.0 / self._seq.params.republish_rate, self._on_tick)
        self._wake = self.create_timer(1.0, self._on_wake, autostart=False)
        with self._lock:
            self._do([self._seq.status('ready', now=self._now())])
        self.get_logger().info(
            f'servo_controller ready ({self._p("mode")} mode): features -> cmd_vel, '
            f'action servo/servo_to')

    # -- parameters --------------------------------------------------------------------------

    def _p(self, name):
        return self.parameters[name]

    def _params(self):
        """Return the ServoParams of the current parameter values."""
        return ServoParams(**{name: self._p(name) for name in _SERVO_PARAMS
                              if name in self.parameters.specs})

    def _on_parameters_set(self, changed):
        seq = getattr(self, '_seq', None)
        if seq is None:
            return
        with self._lock:
            seq.params = self._params()

    # -- conversions -------------------------------------------------------------------------

    def _now(self):
        return self.get_clock().now().nanoseconds

    def _status_msg(self, st):
        msg = ServoStatus()
        _stamp_msg(msg.header.stamp, self._now())
        msg.header.frame_id = self._seq.params.camera_frame
        msg.state = int(st.state)
        msg.message = st.message
        msg.iteration = st.iteration
        msg.error = [float(v) for v in st.error]
        msg.position_error = st.position_error
        msg.angle_error = st.angle_error
        msg.rejected_features = st.rejected
        return msg

    # -- carrying out the sequencer's actions ----------------------------------------------

    def _do(self, actions):
        """Carry out `actions` in order (called under the lock)."""
        g = self._goal
        for a in actions:
            if isinstance(a, Command):
                self._cmd_pub.publish(twist_to_msg(a.twist))
            elif isinstance(a, Stop):
                self._cmd_pub.publish(Twist())
            elif isinstance(a, Status):
                self._status_pub.publish(self._status_msg(a))
            elif isinstance(a, RequestCapture):
                self._request_capture(a.capture_id)
            elif isinstance(a, Feedback):
                if g is not None and g.handle.is_active:
                    fb = ServoTo.Feedback()
                    fb.iteration = a.iteration
                    fb.error = [float(v) for v in a.error]
                    fb.twist = twist_to_msg(a.twist)
                    g.handle.publish_feedback(fb)
            elif isinstance(a, Log):
                # two call sites: rclpy refuses one call site logging at changing severities
                if a.level == 'info':
                    self.get_logger().info(a.text)
                else:
                    self.get_logger().warning(a.text)
            elif isinstance(a, Finish):
                if g is not None:
                    g.finish = a
                    self._drop_capture(g)
                    if a.outcome != 'canceled':
                        g.release()
        self._arm_wake()

    def _arm_wake(self):
        """Arm the one-shot wake timer for the sequencer's next exact deadline."""
        at = self._seq.next_deadline()
        if at == self._wake_at:
            return
        self._wake_at = at
        if at is None:
            self._park_wake()
            return
        self._wake.timer_period_ns = max(at - self._now(), 1_000_000)
        self._wake.reset()

    def _park_wake(self):
        """Disarm the wake timer by pushing it an hour out (a new deadline re-arms it).

        Not cancel(): an executor thread that found the timer ready just before another
        thread cancelled it raises RCLError 'timer is canceled' out of spin (rclpy 7.1.6,
        ros2/rclpy#1485), which would end the node.
        """
        self._wake.timer_period_ns = _WAKE_PARKED_NS
        self._wake.reset()

    def _request_capture(self, capture_id):
        g = self._goal
        if g is None:
            return
        self._drop_capture(g)
        g.pending_capture = capture_id
        if self._capture.service_is_ready():
            self._call_capture(g)
        else:
            # counted as lost at the deadline; the tick sends it when the service appears
            self.get_logger().warning('capture service not available; waiting for it',
                                      throttle_duration_sec=5.0)

    def _call_capture(self, g):
        capture_id, g.pending_capture = g.pending_capture, None
        future = self._capture.call_async(Capture.Request())
        g.capture_future = future
        future.add_done_callback(
            lambda f, goal=g, cid=capture_id: self._on_capture_done(f, goal, cid))

    def _drop_capture(self, g):
        """Forget an unanswered capture request (the client would keep it forever)."""
        g.pending_capture = None
        future, g.capture_future = g.capture_future, None
        if future is not None and not future.done():
            self._capture.remove_pending_request(future)

    def _internal_error(self, where, exc):
        """A callback raised: log it, zero twist, abort an active goal with the reason."""
        self.get_logger().error(f'{where}: {type(exc).__name__}: {exc} (robot stopped)')
        try:
            self._cmd_pub.publish(Twist())
            if self._seq.goal_active:
                self._do(self._seq.abort(self._now(), f'internal error in {where}: {exc}'))
        except Exception as exc2:  # noqa: B902 - the node must go on
            self.get_logger().error(f'after {where}: {type(exc2).__name__}: {exc2}')

    # -- callbacks ---------------------------------------------------------------------------

    @_guarded
    def _on_features(self, msg):
        self._do(self._seq.on_features(self._now(), feature_set_from_msg(msg)))

    @_guarded
    def _on_capture_done(self, future, goal, capture_id):
        if goal is not self._goal or future.cancelled():
            return
        if goal.capture_future is future:
            goal.capture_future = None
        try:
            response = future.result()
        except Exception as exc:  # noqa: B902 - a failed call must not kill the node
            success, message = False, f'capture call failed: {exc}'
        else:
            success, message = bool(response.success), response.message
        self._do(self._seq.on_capture_done(self._now(), capture_id, success, message))

    @_guarded
    def _on_tick(self):
        g = self._goal
        if g is not None:
            if g.finish is not None:
                # A cancel is released here, not in the cancel callback: the goal handle
                # enters CANCELING only after that callback returned.
                if g.handle.is_cancel_requested or not g.handle.is_active:
                    g.release()
            elif g.pending_capture is not None and self._capture.service_is_ready():
                self._call_capture(g)
        self._do(self._seq.tick(self._now()))

    @_guarded
    def _on_wake(self):
        self._wake_at = None
        self._park_wake()
        self._do(self._seq.tick(self._now()))

    def _on_teach(self, request, response):
        with self._lock:
            try:
                return self._teach(request, response)
            except Exception as exc:  # noqa: B902 - a callback must never kill the node
                self._internal_error('teach', exc)
                response.success = False
                response.message = f'not taught: internal error: {exc}'
                return response

    def _teach(self, request, response):
        now = self._now()
        self._seq.params = self._params()
        given = None if request.from_current else feature_set_from_msg(request.features)
        res = self._seq.teach(now, given)
        response.success = res.success
        response.message = res.message
        if not res.success:
            self.get_logger().warning(res.message)
            return response
        taught = ServoFeatures()
        _stamp_msg(taught.header.stamp, res.stamp)
        source = res.source
        taught.header.frame_id = source.header.frame_id if source is not None \
            and source.header.frame_id else self._seq.params.camera_frame
        taught.x_o, taught.y_s, taught.z_o, taught.u, taught.w = (float(v) for v in res.s)
        taught.valid = True
        _stamp_msg(taught.axis_stamp, res.axis_stamp)
        _stamp_msg(taught.seam_stamp, res.seam_stamp)
        response.features = taught
        self.get_logger().info(res.message)
        return response

    # -- the goal ----------------------------------------------------------------------------

    @_guarded
    def _on_goal(self, goal_request):
        if self._goal is not None or self._seq.busy:
            self.get_logger().warning('servo_to refused: another goal is active')
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    @_guarded
    def _on_cancel(self, goal_handle):
        g = self._goal
        if g is not None and g.handle is goal_handle and g.finish is None:
            self._do(self._seq.cancel(self._now()))
        return CancelResponse.ACCEPT

    async def _execute(self, goal_handle):
        g = _ActiveGoal(goal_handle)
        try:
            with self._lock:
                self._start_goal(g)
            if not g.event.is_set():
                if isinstance(self.executor, MultiThreadedExecutor):
                    g.event.wait()
                else:
                    self.get_logger().warning(
                        'servo_controller runs under a single-threaded executor: the goal '
                        'wait polls; use a MultiThreadedExecutor', once=True)
                    await g.done
        except Exception as exc:  # noqa: B902 - the goal must end and the node go on
            with self._lock:
                self._internal_error('execute', exc)
        with self._lock:
            return self._end_goal(g)

    def _start_goal(self, g):
        if self._goal is not None or self._seq.busy:
            g.finish = Finish('aborted', 'goal refused: another goal is active')
            g.release()
            return
        request = g.handle.request
        self._goal = g
        try:
            params = self._params()
        except ValueError as exc:
            self._do([Log('warning', f'goal refused: {exc}'),
                      Finish('aborted', f'goal refused: {exc}')])
            return
        self._do(self._seq.start(self._now(), features_to_array(request.desired),
                                 request.use_taught, request.position_tolerance,
                                 request.angle_tolerance, request.max_iterations, params))

    def _end_goal(self, g):
        """Settle the goal handle and build the Result once the goal is over."""
        result = ServoTo.Result()
        try:
            if self._shutting_down:
                result.message = 'node shutting down'
                return result
            finish = g.finish if g.finish is not None else Finish('aborted', 'goal lost')
            result.converged = finish.converged
            result.iterations = finish.iterations
            if finish.final_error is not None:
                result.final_error = [float(v) for v in finish.final_error]
            if finish.final_source is not None:
                result.final_features = finish.final_source
            result.message = finish.message
            handle = g.handle
            if handle.is_active:
                if finish.outcome == 'succeeded':
                    handle.succeed()
                elif finish.outcome == 'canceled' and handle.is_cancel_requested:
                    handle.canceled()
                else:
                    handle.abort()
        finally:
            # whatever happened above, the next goal must be accepted
            if self._goal is g:
                self._drop_capture(g)
                self._goal = None
                # at shutdown destroy_node has stopped the sequencer and the publishers go
                if self._seq.busy and not self._shutting_down:
                    try:
                        self._do(self._seq.close(self._now()))
                    except Exception as exc:  # noqa: B902 - shutdown may have begun
                        self.get_logger().error(f'closing the goal: {exc}')
        return result

    def destroy_node(self):
        # bounded: a callback wedged while holding the lock must not keep the process alive
        locked = self._lock.acquire(timeout=5.0)
        try:
            self._shutting_down = True
            g = self._goal
            if not locked:
                self.get_logger().error('shutting down while a callback holds the lock')
            try:
                # best effort: the context may already be shut down
                self._do(self._seq.shutdown(self._now()))
            except Exception:  # noqa: B902 - shutdown must go on
                pass
            if g is not None:
                g.release()   # the execute callback must not block the exit
        finally:
            if locked:
                self._lock.release()
        self._action.destroy()
        super().destroy_node()


class _ActiveGoal:
    """The action side of the goal being served (the sequencing state is the Sequencer's)."""

    __slots__ = ('handle', 'event', 'done', 'finish', 'capture_future', 'pending_capture')

    def __init__(self, handle):
        self.handle = handle
        self.event = threading.Event()
        self.done = Future()
        self.finish = None           # the sequencer's Finish action
        self.capture_future = None   # the capture call in flight
        self.pending_capture = None  # capture id waiting for the service

    def release(self):
        """Wake the execute callback."""
        if not self.event.is_set():
            self.done.set_result(self.finish)
            self.event.set()


def main(args=None):
    """Run the servo_controller (exit status: 0, or 2 for a refused start-up parameter)."""
    return run_node(ServoController, args, name='servo_controller')


if __name__ == '__main__':
    raise SystemExit(main())
