"""slvs_sim.pose_tracker: event waits on the newest message (a fake node, no ROS graph)."""

import math
import threading
from types import SimpleNamespace

import numpy as np
from slvs_sim.pose_tracker import LatestMessage, pose_close, PoseTracker


class FakeNode:
    """Records the subscription callback so the test can deliver messages itself."""

    def __init__(self):
        self.callbacks = {}

    def create_subscription(self, msg_type, topic, callback, depth):
        self.callbacks[topic] = callback


def _pose_stamped(x):
    p = SimpleNamespace(x=x, y=0.0, z=0.0)
    q = SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0)
    return SimpleNamespace(pose=SimpleNamespace(position=p, orientation=q))


def test_wait_for_wakes_on_the_message_not_on_a_poll():
    node = FakeNode()
    latest = LatestMessage(node, object, 'status', lambda m: int(m))
    assert latest.get() == (None, -math.inf)
    t0 = latest.clock()
    assert latest.wait_for(lambda v: v == 3, after=t0, timeout=0.05) is None     # bounded
    deliver = threading.Timer(0.2, node.callbacks['status'], args=(3,))
    deliver.start()
    got = latest.wait_for(lambda v: v == 3, after=t0, timeout=10.0)
    woke = latest.clock()
    assert got == 3 and latest.count == 1
    assert woke - latest.stamp < 0.05       # woken by the message itself
    # a value received before `after` does not count
    assert latest.wait_for(after=woke, timeout=0.05) is None
    deliver.join()


def test_pose_tracker_history_and_wait_close():
    node = FakeNode()
    tracker = PoseTracker(node, 'pose', keep_history=True)
    tracker.recording = True
    target = np.eye(4)
    target[0, 3] = 0.5
    feeder = threading.Thread(target=lambda: [node.callbacks['pose'](_pose_stamped(0.05 * k))
                                              for k in range(11)])
    t0 = tracker.clock()
    feeder.start()
    T = tracker.wait_close(target, t0, timeout=10.0)
    feeder.join()
    assert T is not None and pose_close(T, target)
    assert len(tracker.history) == 11 and tracker.history[-1][1][0] == 0.5
    node.callbacks['pose'](_pose_stamped(math.nan))            # dropped, not stored
    assert tracker.count == 11
