"""The executors the nodes spin on, in their own processes and composed.

`node_executor(node_class, context)` is the one place that decides: a node class that
needs several executor threads says how many in its class attribute `executor_threads`
and gets this module's `MultiThreadedExecutor`; the others a SingleThreadedExecutor.

`MultiThreadedExecutor` is rclpy's with one fault mended (rclpy 7.1, ROS 2 Jazzy). rclpy
keeps each handler it hands to its thread pool in its task list, and until a pool thread
starts it, every pass of the spin loop yields that handler again and submits it again,
without waiting. Whenever the pool threads are slow to start (all busy, or waiting for a
GIL that decoding and extraction want too) the spin thread loops, and the pool's queue
fills with copies that each cost a GIL hand-over before the real work behind them runs:
measured in the composed graph (issue 15), the servo_controller's executor yielded its
50 Hz timer 11388 times and its `features` subscription 10101 times in a run of ~530 timer
periods and 19 feature sets, its spin thread used 4.2 s of CPU, and feature sets waited
50-800 ms for their callback. Here a handler still waiting in the pool is not submitted
again, and the spin thread waits (at most `REPEAT_WAIT` s) for a pool thread to pick one
up instead of looping. A handler that ran and is to be resumed (a coroutine awaiting a
future) is submitted again, as by rclpy.
"""

import threading

from rclpy.executors import (
    ConditionReachedException, ExternalShutdownException, ShutdownException,
    SingleThreadedExecutor, TimeoutException)
from rclpy.executors import MultiThreadedExecutor as _RclpyMultiThreadedExecutor

#: longest wait of the spin thread for a pool thread to pick up a queued handler, s
REPEAT_WAIT = 0.001


class MultiThreadedExecutor(_RclpyMultiThreadedExecutor):
    """rclpy's MultiThreadedExecutor that never queues a handler twice (module docstring)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._queued = set()                 # handlers submitted, no pool thread on them yet
        self._picked = threading.Condition()

    def _run(self, handler):
        with self._picked:
            self._queued.discard(handler)
            self._picked.notify_all()
        handler()

    def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False):
        try:
            handler, entity, node = self.wait_for_ready_callbacks(
                timeout_sec, None, wait_condition)
        except (ExternalShutdownException, ShutdownException, TimeoutException,
                ConditionReachedException):
            return
        with self._picked:
            if handler in self._queued:
                self._picked.wait(REPEAT_WAIT)
                return
            self._queued.add(handler)
        self._executor.submit(self._run, handler)
        if handler not in self._futures:
            self._futures.append(handler)
        for future in self._futures[:]:
            if future.done():
                self._futures.remove(future)
                future.result()  # raise any exceptions


def node_executor(node_class, context):
    """The executor for a node of `node_class` (see the module docstring)."""
    threads = getattr(node_class, 'executor_threads', None)
    if threads:
        return MultiThreadedExecutor(num_threads=int(threads), context=context)
    return SingleThreadedExecutor(context=context)
