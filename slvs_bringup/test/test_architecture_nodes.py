"""Every node, started as a user starts it, through slvs_phase.ros.entry.run_node.

One line and status 2 on a bad parameter; 0 on Ctrl-C (SIGINT) and SIGTERM, every time.

Processes are the installed executables (`ros2 run` equivalent, slvs_bringup.testing).
"""

import random
import re
import signal
import socket
import subprocess
import time

import pytest
from slvs_bringup.testing import NodeProcess

#: (package, executable, the line it logs once constructed, parameters for a quiet start)
NODES = {
    'trigger_driver': ('slvs_phase', 'trigger_driver ready', {}),
    'phase_decoder': ('slvs_phase', 'decoding fringe/frames', {}),
    'feature_extractor': ('slvs_phase', 'feature_extractor ready', {}),
    'servo_controller': ('slvs_servo', 'servo_controller ready', {}),
    'egm_bridge': ('slvs_servo', 'EGM bridge listening', {}),
    'sim_camera': ('slvs_sim', 'motion from', {}),
    'sim_egm_robot': ('slvs_sim', 'EGM controller emulator on UDP', {}),
}

#: one refused start-up value per node: (parameter, value, text the line must hold)
BAD = {
    'trigger_driver': ('timing.frame_timeout', 100.0, '0.001 .. 60 s'),
    'phase_decoder': ('min_modulation_rel', 1.5, '0 .. 0.99'),
    'feature_extractor': ('radius', 5.0, '0.001 .. 2 m'),
    'servo_controller': ('gain', -1.0, '0.001 .. 100 1/s'),
    'egm_bridge': ('max_linear_speed', 2.0, '0.0001 .. 0.5 m/s'),
    'sim_camera': ('bit_depth', 10, 'bit_depth must be one of 8, 12'),
    'sim_egm_robot': ('cycle', 0.001, '0.004 .. 0.1 s'),
}

START_TIMEOUT = 120.0   # s: numba caches load in seconds; a loaded 2-core machine is slower
ROUNDS = 20             # issue 17: every node's start/stop 20 times


def _free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _wait_exit(proc, timeout):
    try:
        return proc.proc.wait(timeout)
    except subprocess.TimeoutExpired:
        return None


def _lines(text):
    return [line for line in text.splitlines() if line.strip()]


@pytest.mark.process
@pytest.mark.parametrize('exe', sorted(BAD))
def test_bad_start_up_parameter_prints_one_line_and_exits_2(exe):
    pkg = NODES[exe][0]
    name, value, allowed = BAD[exe]
    with NodeProcess(pkg, exe, {name: value}) as proc:
        code = _wait_exit(proc, START_TIMEOUT)
        out = proc.output()
    assert code == 2, f'{exe} exited with {code}:\n{out}'
    lines = _lines(out)
    assert len(lines) == 1, f'{exe} printed {len(lines)} lines:\n{out}'
    line = lines[0]
    assert line.startswith(f'{exe}: ') and f"'{name}'" in line and repr(value) in line \
        and allowed in line, line


@pytest.mark.process
def test_wrong_parameter_type_is_one_line_too():
    with NodeProcess('slvs_servo', 'servo_controller', {'gain': 'fast'}) as proc:
        code = _wait_exit(proc, START_TIMEOUT)
        out = proc.output()
    assert code == 2, out
    lines = _lines(out)
    assert len(lines) == 1 and "'gain'" in lines[0] and "'fast'" in lines[0], out


def _start_all(port):
    procs = {}
    for exe, (pkg, _, params) in NODES.items():
        p = dict(params)
        if exe == 'egm_bridge':
            p['port'] = port
        if exe == 'sim_egm_robot':
            p['bridge_port'] = port
        procs[exe] = NodeProcess(pkg, exe, p or None)
    return procs


def _wait_ready(procs, timeout):
    deadline = time.monotonic() + timeout
    pending = dict(procs)
    while pending:
        for exe, proc in list(pending.items()):
            if NODES[exe][1] in proc.output():
                del pending[exe]
            elif not proc.alive():
                raise AssertionError(f'{exe} died while starting:\n{proc.output()}')
        if time.monotonic() > deadline:
            raise AssertionError(f'not ready after {timeout} s: {sorted(pending)}')
        time.sleep(0.05)


@pytest.mark.process
def test_every_node_exits_0_on_sigint_and_sigterm_every_time():
    """Start and stop all seven nodes in parallel, ROUNDS times; every status is 0.

    Each round: start, wait for the ready lines, seeded random delays (the signal lands in
    different callbacks), then SIGINT (every fourth round SIGTERM).
    """
    rng = random.Random(17)
    failures = []
    for rnd in range(ROUNDS):
        sig = signal.SIGTERM if rnd % 4 == 3 else signal.SIGINT
        procs = _start_all(_free_udp_port())
        try:
            _wait_ready(procs, START_TIMEOUT)
            for exe, proc in procs.items():
                time.sleep(rng.uniform(0.0, 0.3 / len(procs)))
                proc.proc.send_signal(sig)
            for exe, proc in procs.items():
                code = _wait_exit(proc, 30.0)
                if code != 0:
                    text = proc.stacks() if code is None else proc.output()
                    failures.append(f'round {rnd} {signal.Signals(sig).name} {exe}: exit '
                                    f'{code}\n{text[-6000:]}')
        finally:
            for proc in procs.values():
                proc.close()
    assert not failures, '\n'.join(failures)


def test_the_one_line_format():
    """'<node>: parameter '<name>' = <value>: <what> (allowed: ...)', without traceback."""
    from slvs_phase.extraction import ExtractionParams
    from slvs_phase.parameters import ParameterError, specs
    spec = {s.name: s for s in specs(ExtractionParams)}['radius']
    with pytest.raises(ParameterError) as info:
        spec.check(5.0)
    assert re.fullmatch(r"parameter 'radius' = 5\.0: out of range \(allowed: 0\.001 \.\. 2 m\)",
                        str(info.value))
