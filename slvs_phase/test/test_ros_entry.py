"""run_node's signal handling (slvs_phase.ros.entry)."""

import subprocess
import sys
import textwrap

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
