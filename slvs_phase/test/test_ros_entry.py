"""run_node's signal handling (slvs_phase.ros.entry)."""

import subprocess
import sys
import textwrap

import pytest

# A signal lands between two bytecodes of the main thread, possibly inside rclpy code that
# holds the context's non-reentrant lock (Context.ok() in the executor's spin): the
# handler must not take that lock itself (it deadlocked sim_camera on Ctrl-C).
_CHILD = textwrap.dedent("""
    import signal, threading
    import rclpy
    from slvs_phase.ros.entry import _Signals

    class Done:
        def __init__(self):
            self.event = threading.Event()

        def set(self):
            self.event.set()

    rclpy.init(args=['--ros-args', '--disable-rosout-logs'])
    ctx = rclpy.get_default_context()
    done = Done()
    ctx.on_shutdown(done.set)
    signals = _Signals()
    with ctx._lock:                       # the main thread inside Context.ok()
        signals._handle(signal.SIGINT, None)
    assert signals.received == signal.SIGINT
    assert done.event.wait(10.0), 'the context was not shut down after the signal'
    assert not ctx.ok()
    print('shut down')
""")


def test_a_signal_inside_rclpy_context_lock_shuts_down_without_deadlock():
    try:
        out = subprocess.run([sys.executable, '-c', _CHILD], capture_output=True, text=True,
                             timeout=30)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError('the signal handler deadlocked on the context lock') from exc
    assert out.returncode == 0 and 'shut down' in out.stdout, out.stdout + out.stderr


# A node whose destroy_node never returns (as the trigger_driver once hung inside rclpy's
# Node.destroy_node on Ctrl-C): run_node must still exit, with its status and the stacks.
_STUCK = textwrap.dedent("""
    import ctypes, sys, threading
    from rclpy.node import Node
    import slvs_phase.ros.entry as entry
    entry.TEARDOWN_TIMEOUT, entry.TEARDOWN_BACKSTOP = 1.0, 6.0
    HOLD_GIL = sys.argv[1] == 'gil'

    class Stuck(Node):
        def __init__(self):
            super().__init__('stuck_teardown', start_parameter_services=False)
            self.ready = False
            self.create_timer(0.05, self.tick)

        def tick(self):
            if not self.ready:
                self.ready = True
                print('ready', flush=True)

        def destroy_node(self):
            if HOLD_GIL:    # a native call that keeps the GIL (ctypes.PyDLL does)
                ctypes.PyDLL(None).sleep(3600)
            threading.Event().wait()

    sys.exit(entry.run_node(Stuck, ['--ros-args', '--disable-rosout-logs']))
""")


@pytest.mark.parametrize('hold_gil, status, text', [
    (False, 0, 'did not finish within 1 s'),     # the Python watchdog: the node's status
    (True, 1, 'Timeout (0:00:06)!')])            # faulthandler's C thread: status 1
def test_a_teardown_that_hangs_is_cut_short_with_the_stacks(hold_gil, status, text):
    import queue
    import signal
    import threading
    with subprocess.Popen([sys.executable, '-c', _STUCK, 'gil' if hold_gil else 'free'],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        try:
            lines = queue.Queue()
            threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout],
                             daemon=True).start()
            assert lines.get(timeout=60).strip() == 'ready'
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=30)
            err = proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert code == status, err
    assert text in err and 'destroy_node' in err, err
