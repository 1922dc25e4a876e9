"""`run_node`: the one main() of every SLVS node.

    def main(args=None):
        return run_node(PhaseDecoder, args)

rclpy init with `args`, node construction, spin, and the Jazzy shutdown idiom (except
KeyboardInterrupt / ExternalShutdownException; finally destroy_node and try_shutdown),
with two guarantees:

- a bad value given at start-up (ParameterError, or any ValueError / TypeError raised
  while the node is built: a malformed rig file, a missing path) prints ONE line,
  '<node>: <sentence naming the parameter, the value and what is allowed>', on stderr
  and the process exits with status 2;
- SIGINT (Ctrl-C) and SIGTERM end the process with status 0 whatever it is doing. rclpy's
  handler shuts the context down; Python's own handlers are replaced by a flag, so no
  KeyboardInterrupt lands in the middle of construction or destroy_node, and the
  executor's race with the shutdown (an RCLError 'failed to initialize wait set: the
  given context is not valid' from a wait set built just after the handler ran) is
  recognised by the context no longer being ok and taken as the shutdown it is.

`kill -USR1 <pid>` prints every thread's stack on stderr (faulthandler), for a node that
seems stuck; the node goes on.

The teardown is bounded: the signal's shutdown thread is joined (for up to 5 s) before the
node is destroyed, so that rclpy's context shutdown and `destroy_node` do not run at once
in the usual case, and when
`destroy_node` + `try_shutdown` have not returned after `TEARDOWN_TIMEOUT` s (seen about
once in 140 Ctrl-C's, trigger_driver and servo_controller, inside rclpy's
`Node.destroy_node` in the native node finalisation), every thread's stack and one line
saying so go to stderr and the process exits with the status it had. A native call that
holds the GIL stops that Python watchdog too; faulthandler's C thread then dumps the
stacks and exits with status 1 at `TEARDOWN_BACKSTOP` s. The node's own work is done by
then (results are written atomically as they come); only the middleware's teardown is cut
short.

Console scripts call `sys.exit(main())`, so the returned status is the exit code.
"""

import faulthandler
import os
import signal
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException

from slvs_phase.ros.executor import node_executor

#: exit status for a refused start-up parameter (as argparse uses for bad arguments)
EXIT_BAD_PARAMETER = 2
#: longest wait for destroy_node + try_shutdown before the process exits anyway, s
TEARDOWN_TIMEOUT = 10.0
#: the same without the GIL (faulthandler's thread; exit status 1), s
TEARDOWN_BACKSTOP = 15.0


def _try_shutdown():
    try:
        rclpy.try_shutdown()
    except Exception:  # noqa: B902 - nothing to report to: the process is ending
        pass


class _Signals:
    """Python-level SIGINT / SIGTERM handlers that only record (rclpy does the shutdown)."""

    def __init__(self):
        self.received = None
        self._old = {}
        self._threads = []

    def install(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        self.received = signum
        # Before rclpy.init (or after its handlers were removed) nobody else shuts down.
        # Not from here: the handler runs in the main thread between two bytecodes, maybe
        # inside rclpy code that holds the context's non-reentrant lock (Context.ok() in
        # the executor's spin): shutting down here deadlocked the node (seen in sim_camera:
        # spin -> Context.ok -> this handler -> try_shutdown). A thread waits its turn.
        t = threading.Thread(target=_try_shutdown, name='signal_shutdown', daemon=True)
        self._threads.append(t)
        t.start()

    def join(self, timeout):
        """Wait (at most `timeout` s in all) for the shutdown threads the signals started."""
        deadline = time.monotonic() + timeout
        for t in list(self._threads):
            t.join(max(0.0, deadline - time.monotonic()))

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


class _TeardownWatchdog:
    """Exit the process if the teardown has not finished within `timeout` s."""

    def __init__(self, label, timeout, status):
        self._label, self._timeout, self._status = label, timeout, status
        self._timer = threading.Timer(timeout, self._fire)
        self._timer.daemon = True
        self._timer.start()
        faulthandler.dump_traceback_later(TEARDOWN_BACKSTOP, exit=True)

    def _fire(self):
        print(f'{self._label}: the middleware teardown (destroy_node, try_shutdown) did not '
              f'finish within {self._timeout:g} s; exiting without it. Stacks:',
              file=sys.stderr, flush=True)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(self._status())

    def cancel(self):
        self._timer.cancel()
        faulthandler.cancel_dump_traceback_later()


def run_node(node_factory, args=None, name=None):
    """Run one node until SIGINT / SIGTERM or an external shutdown; returns the exit status.

    Parameters
    ----------
    node_factory : callable
        Builds the node (usually the Node subclass), called after rclpy.init; its
        executor is `slvs_phase.ros.executor.node_executor(node_factory, ...)`.
    args : list of str, optional
        Command line (rclpy.init's args; None: sys.argv).
    name : str, optional
        Name printed before a start-up error (default: the factory's name).

    Returns
    -------
    int
        0 after a shutdown, 2 (EXIT_BAD_PARAMETER) when the node refused its start-up
        parameters. Any other error propagates (a traceback, status 1).
    """
    label = name or getattr(node_factory, '__name__', 'node')
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    signals = _Signals()
    signals.install()
    rclpy.init(args=args)
    context = rclpy.get_default_context()
    node = executor = None
    status = 0
    try:
        try:
            node = node_factory()
        except (ValueError, TypeError) as exc:
            if not context.ok():
                return 0                  # a signal came during construction
            print(f'{label}: {exc}', file=sys.stderr, flush=True)
            status = EXIT_BAD_PARAMETER
            return status
        if signals.received is not None or not context.ok():
            return 0
        executor = node_executor(node_factory, context)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: B902 - re-raised unless it is the shutdown race
        if context.ok():
            status = 1          # what the watchdog exits with if the teardown hangs too
            raise
    finally:
        if executor is not None:
            try:
                executor.shutdown(timeout_sec=2.0)
            except Exception:  # noqa: B902 - the context may be gone already
                if context.ok():
                    raise
        signals.join(5.0)
        watchdog = _TeardownWatchdog(label, TEARDOWN_TIMEOUT, lambda: status)
        try:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            watchdog.cancel()
        signals.restore()
    return status
