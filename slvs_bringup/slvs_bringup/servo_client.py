"""The path optimiser's client of the servo graph: capture, teach, servo_to; pose tracking.

`ServoClient` calls `capture`, `servo/teach` and the `servo/servo_to` action from a node
that another thread spins (slvs_bringup.rosutil.GraphPeer); every call waits on its
future with a bound. `PoseTracker` (slvs_sim.pose_tracker, re-exported here as the public
name for the optimiser's trajectory source) keeps the newest pose of a topic and waits
for poses as events.
"""

import logging
import threading
import time

from slvs_bringup.cells import CellError
from slvs_bringup.rosutil import wait_future
from slvs_sim.pose_tracker import pose_close, PoseTracker

__all__ = ['PoseTracker', 'pose_close', 'ServoClient']

_log = logging.getLogger('slvs_bringup.servo_client')


class ServoClient:
    """servo/servo_to and servo/teach from a node spun elsewhere.

    rclpy's ActionClient registers a request only after sending it, so a response handled
    at once by the spinning thread is dropped ("Ignoring unexpected goal response"). With
    `executor` given, goal, result and cancel requests are sent from inside that executor.

    Parameters
    ----------
    node : rclpy Node
    executor : rclpy Executor, optional
        The executor spinning `node`.
    retry_interval : float
        Pause between two goal offers the controller refused (a goal left running by a
        killed client is refused until it ends), s; `close()` interrupts it.
    """

    def __init__(self, node, executor=None, retry_interval=0.5):
        self._executor = executor
        from rclpy.action import ActionClient
        from slvs_msgs.action import ServoTo
        from slvs_msgs.srv import Capture, TeachFeatures
        self._node = node
        self._ServoTo = ServoTo
        self._action = ActionClient(node, ServoTo, 'servo/servo_to')
        self._teach = node.create_client(TeachFeatures, 'servo/teach')
        self._capture = node.create_client(Capture, 'capture')
        self.retry_interval = float(retry_interval)
        self._closed = threading.Event()

    def close(self):
        """Interrupt a pending goal retry and refuse further calls (the client is going away).

        Call it before the executor spinning the node shuts down: a call still waiting in
        another thread then ends with a CellError instead of reaching a dead executor.
        """
        self._closed.set()

    def _call(self, make_future, timeout):
        """The result of the future `make_future()`, created in the executor when known."""
        if self._closed.is_set():
            raise CellError('the servo client is closed (its graph peer is shutting down)')
        if self._executor is None:
            return wait_future(make_future(), timeout)

        async def run():
            return await make_future()
        return wait_future(self._executor.create_task(run), timeout)

    def wait_ready(self, timeout=30.0):
        """Wait (bounded) for the servo_to action server."""
        if not self._action.wait_for_server(timeout_sec=timeout):
            raise CellError(f'action servo/servo_to not available after {timeout} s')

    def capture(self, timeout=30.0):
        """One capture through the `capture` service; returns its response."""
        from slvs_msgs.srv import Capture
        if not self._capture.wait_for_service(timeout_sec=timeout):
            raise CellError('service capture not available')
        res = wait_future(self._capture.call_async(Capture.Request(timeout=timeout)), timeout)
        if res is None or not res.success:
            raise CellError(f'capture failed: {getattr(res, "message", "no response")}')
        return res

    def teach(self, features=None, timeout=10.0):
        """Store s*: the latest valid features (None) or the given ServoFeatures."""
        from slvs_msgs.srv import TeachFeatures
        if not self._teach.wait_for_service(timeout_sec=timeout):
            raise CellError('service servo/teach not available')
        req = TeachFeatures.Request(from_current=features is None)
        if features is not None:
            req.features = features
        res = wait_future(self._teach.call_async(req), timeout)
        if res is None or not res.success:
            raise CellError(f'teach failed: {getattr(res, "message", "no response")}')
        return res.features

    def _send_goal(self, goal, fb, accept_timeout):
        deadline = time.monotonic() + accept_timeout
        while True:
            handle = self._call(
                lambda: self._action.send_goal_async(goal, feedback_callback=fb), 10.0)
            if handle is not None and handle.accepted:
                return handle
            if time.monotonic() + self.retry_interval > deadline:
                raise CellError(f'the servo controller refused the goal for '
                                f'{accept_timeout} s (another goal active?)')
            _log.info('servo goal refused (another goal active?); offering it again in '
                      '%.1f s', self.retry_interval)
            if self._closed.wait(self.retry_interval):
                raise CellError('the servo client was closed while offering a goal')

    def servo(self, desired=None, position_tolerance=0.0, angle_tolerance=0.0,
              max_iterations=0, timeout=300.0, on_feedback=None, accept_timeout=120.0):
        """Run one goal to its end; returns (result, feedback list [(t, fb)], status)."""
        goal = self._ServoTo.Goal(use_taught=desired is None,
                                  position_tolerance=float(position_tolerance),
                                  angle_tolerance=float(angle_tolerance),
                                  max_iterations=int(max_iterations))
        if desired is not None:
            goal.desired = desired
        feedback = []

        def fb(msg):
            feedback.append((time.monotonic(), msg.feedback))
            if on_feedback is not None:
                on_feedback(msg.feedback)
        handle = self._send_goal(goal, fb, accept_timeout)
        res = self._call(handle.get_result_async, timeout)
        if res is None:
            self._call(handle.cancel_goal_async, 5.0)
            raise CellError(f'servo goal did not finish within {timeout} s (canceled)')
        return res.result, feedback, res.status
