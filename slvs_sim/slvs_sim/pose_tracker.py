"""The newest message of a topic, with bounded event waits (for test and cell helpers).

`LatestMessage` subscribes to a topic on a node that is spun elsewhere and keeps the
newest value with its receive time (monotonic clock, s); `wait_for` blocks on a condition
variable until a value received after a given time satisfies a predicate, or a timeout
passes: no polling, no sleeps. `PoseTracker` does this for geometry_msgs/PoseStamped as
4 x 4 matrices (m) and can record a position history. Used by the path optimiser's cells
and servo client (slvs_bringup) and by the RAPID program emulator (`rapid_emulator`).
"""

import math
import threading
import time

import numpy as np
from slvs_phase.geometry import rotation_log
from slvs_phase.ros.conversions import pose_to_matrix


def pose_close(A, B, position=1e-4, angle=1e-3):
    """True when two 4 x 4 poses differ by less than `position` m and `angle` rad."""
    dA = np.linalg.inv(A) @ B
    return (np.linalg.norm(dA[:3, 3]) < position
            and np.linalg.norm(rotation_log(dA[:3, :3])) < angle)


class LatestMessage:
    """Keeps the newest message of `topic` as (receive time, converted value).

    Parameters
    ----------
    node : rclpy Node
        Spun by another thread.
    msg_type : type
        The message class.
    topic : str
    convert : callable, optional
        Message -> stored value (default: the message itself). A conversion that raises
        ValueError drops the message.
    clock : callable
        Monotonic time source, s (receive times and the `after` of waits).
    """

    def __init__(self, node, msg_type, topic, convert=None, clock=time.monotonic, depth=10):
        self._cond = threading.Condition()
        self._convert = convert
        self.clock = clock
        self.value = None
        self.stamp = -math.inf
        self.count = 0
        node.create_subscription(msg_type, topic, self._on, depth)

    def _on(self, msg):
        try:
            value = msg if self._convert is None else self._convert(msg)
        except ValueError:
            return
        now = self.clock()
        with self._cond:
            self.value, self.stamp = value, now
            self.count += 1
            self._received(now, value)
            self._cond.notify_all()

    def _received(self, now, value):
        """Hook for subclasses, called under the lock."""

    def get(self):
        """(value, receive time); (None, -inf) before the first message."""
        with self._cond:
            return self.value, self.stamp

    def fresh(self, after):
        """The value if one arrived after `after` (s, `clock`), else None."""
        with self._cond:
            return self.value if self.stamp > after else None

    def wait_for(self, predicate=None, after=-math.inf, timeout=10.0):
        """Block until a value received after `after` satisfies `predicate`; None on timeout.

        Parameters
        ----------
        predicate : callable, optional
            value -> bool; None accepts any value.
        after : float
            Only values received later than this time (s, `clock`) count.
        timeout : float
            Bound, s.
        """
        deadline = time.monotonic() + timeout

        def ok():
            return self.stamp > after and (predicate is None or predicate(self.value))
        with self._cond:
            while not ok():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self.value


def pose_stamped_to_matrix(msg):
    """geometry_msgs/PoseStamped -> 4 x 4 (m); ValueError when not finite."""
    return pose_to_matrix(msg.pose)


class PoseTracker(LatestMessage):
    """The newest PoseStamped of a topic as a 4 x 4 matrix (m), with optional history.

    With `keep_history`, positions received while `recording` is true are appended to
    `history` as (receive time s, position (3,) m).
    """

    def __init__(self, node, topic, keep_history=False, clock=time.monotonic):
        from geometry_msgs.msg import PoseStamped
        self.history = [] if keep_history else None
        self.recording = False
        super().__init__(node, PoseStamped, topic, pose_stamped_to_matrix, clock)

    def _received(self, now, T):
        if self.history is not None and self.recording:
            self.history.append((now, T[:3, 3].copy()))

    def wait_close(self, target, after=-math.inf, timeout=10.0, position=1e-4, angle=1e-3):
        """Block until a pose received after `after` is within the bounds of `target`."""
        return self.wait_for(lambda T: pose_close(T, target, position, angle), after, timeout)
