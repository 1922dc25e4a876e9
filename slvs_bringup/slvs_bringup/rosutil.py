"""Small rclpy helpers of the bringup package.

A private-context peer node, pose conversions, bounded waits on futures.
"""

import threading
import time

import numpy as np
from slvs_phase import geometry


def pose_to_vector(T):
    """[x, y, z, qx, qy, qz, qw] (m) of a 4 x 4 pose as a list of float (a parameter value)."""
    return [float(v) for v in geometry.pose_to_vector(T)]


def pose_msg_to_matrix(pose, what='pose'):
    """geometry_msgs/Pose -> 4 x 4; ValueError if it is not finite or its quaternion is 0."""
    p, q = pose.position, pose.orientation
    return geometry.pose_from_vector([p.x, p.y, p.z, q.x, q.y, q.z, q.w], what)


def matrix_to_pose_msg(T, pose=None):
    """4 x 4 -> geometry_msgs/Pose (filled in place when given)."""
    from geometry_msgs.msg import Pose
    pose = Pose() if pose is None else pose
    v = pose_to_vector(T)
    pose.position.x, pose.position.y, pose.position.z = v[:3]
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = v[3:]
    return pose


class GraphPeer:
    """A node on a private Context, spun by a background thread (close() when done)."""

    def __init__(self, name, namespace='slvs', threads=1):
        import rclpy
        from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=['--ros-args', '--disable-rosout-logs'])
        self.node = rclpy.create_node(name, namespace=namespace, context=self.context,
                                      start_parameter_services=False)
        if threads > 1:
            self.executor = MultiThreadedExecutor(num_threads=threads, context=self.context)
        else:
            self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=spin_until_shutdown,
                                        args=(self.executor, self.context), daemon=True)
        self._thread.start()

    def close(self):
        import rclpy
        rclpy.try_shutdown(context=self.context)
        self._thread.join(5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def spin_until_shutdown(executor, context):
    """Spin `executor` until its `context` shuts down (a thread target); errors otherwise."""
    from rclpy.executors import ExternalShutdownException
    try:
        executor.spin()
    except ExternalShutdownException:
        pass
    except Exception:  # the context was shut down under a waiting executor
        if context.ok():
            raise


def wait_future(future, timeout):
    """Block until an rclpy future (spun elsewhere) is done; None after `timeout` s."""
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    if not done.wait(timeout):
        return None
    return future.result()


def wait_until(predicate, timeout, interval=0.02):
    """Poll `predicate()` until truthy (returned) or `timeout` s pass (returns None)."""
    deadline = time.monotonic() + timeout
    while True:
        v = predicate()
        if v is not None and (isinstance(v, np.ndarray) or v):
            return v
        if time.monotonic() > deadline:
            return None
        time.sleep(interval)
