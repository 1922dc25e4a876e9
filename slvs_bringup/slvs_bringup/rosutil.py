"""Small rclpy helpers of the bringup package.

A private-context peer node and bounded waits on futures (message conversions:
slvs_phase.ros.conversions).
"""

import threading
import time

import numpy as np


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
    """Spin `executor` until its `context` shuts down (a thread target); errors otherwise.

    An entity destroyed from another thread while the executor builds its wait set (a
    probe closing its subscription) raises InvalidHandle in rclpy, and a timer cancelled
    between the wait and its take raises RCLError 'timer is canceled' (rclpy 7.1.6,
    ros2/rclpy#1485); the executor then spins on without it.
    """
    from rclpy._rclpy_pybind11 import InvalidHandle
    from rclpy.executors import ExternalShutdownException
    while True:
        try:
            executor.spin()
            return
        except ExternalShutdownException:
            return
        except InvalidHandle:
            if not context.ok():
                return
        except Exception as exc:  # the context was shut down under a waiting executor
            if context.ok() and not _timer_cancel_race(exc):
                raise
            if not context.ok():
                return


def _timer_cancel_race(exc):
    """True for rclpy's RCLError of a timer cancelled between wait and take (#1485)."""
    return type(exc).__name__ == 'RCLError' and 'timer is canceled' in str(exc)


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
