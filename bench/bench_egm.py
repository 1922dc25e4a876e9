#!/usr/bin/env python3
"""EGM bridge benchmark: answer latency of egm_bridge's UDP link beside a trivial UDP echo.

A client socket on 127.0.0.1 plays the controller: it sends real EgmRobot packets (from
slvs_sim's emulator core) one at a time and waits for the answer. Measured in the same run:

- baseline: a process that echoes each datagram back (recvfrom + sendto, nothing else);
- bridge: `EgmBridgeLink` + `EgmBridgeCore` in a process of its own (parse, filter,
  integrate a twist, limits, build and send the EgmSensor), with a twist that never goes
  stale so the full path runs;
- the core alone (parse + step + build, no sockets), to split compute from transport.

Round-trip times are client-side (send to answer received); the link's own latency
(arrival to answer sent) is printed too. The EGM cycle is 4 ms: the figure that matters is
the bridge's answer time against that budget and against the echo.

Usage: bench/bench_egm.py [--packets N]
"""

import argparse
import multiprocessing
import socket
import time

import numpy as np
from slvs_servo.egm_core import EgmBridgeCore
from slvs_servo.egm_link import build_egm_sensor, EgmBridgeLink, parse_egm_robot
from slvs_sim.egm_controller import EgmControllerCore

from machine import print_machine  # bench/machine.py (beside this script)


def _echo_loop(sock, stop):
    while not stop.is_set():
        try:
            data, addr = sock.recvfrom(65536)
        except socket.timeout:
            continue
        sock.sendto(data, addr)


def _serve(kind, port_queue, stop):
    """Child process: an echo socket or the bridge link; reports its port, runs until stop."""
    if kind == 'echo':
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(('127.0.0.1', 0))
        sock.settimeout(0.05)
        port_queue.put(sock.getsockname()[1])
        _echo_loop(sock, stop)
        sock.close()
        return
    core = EgmBridgeCore(np.eye(4))
    core.set_twist([0.001, 0.0, 0.0, 0.0, 0.0, 0.001], time.monotonic() + 1e9)  # never stale
    link = EgmBridgeLink(core, port=0).start()
    port_queue.put(link.port)
    stop.wait()
    st = link.stats()
    link.stop()
    port_queue.put((st.latency, st.max_latency))


def _server(kind):
    """(port, close) of a server of `kind` in its own process (like a real PC's bridge)."""
    ctx = multiprocessing.get_context('spawn')
    q, stop = ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=_serve, args=(kind, q, stop), daemon=True)
    proc.start()
    port = q.get(timeout=60)

    def close():
        stop.set()
        extra = q.get(timeout=10) if kind == 'bridge' else None
        proc.join(10)
        return extra
    return port, close


def _round_trips(port, packets):
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(('127.0.0.1', 0))
    client.settimeout(1.0)
    ctl = EgmControllerCore(np.eye(4), now=0.0)
    out = []
    for k in range(packets + 20):
        data = ctl.robot_message(0.004 * (k + 1))
        t0 = time.perf_counter()
        client.sendto(data, ('127.0.0.1', port))
        client.recvfrom(65536)
        if k >= 20:                                  # warm-up
            out.append(time.perf_counter() - t0)
    client.close()
    return np.array(out)


def _core_only(packets):
    ctl = EgmControllerCore(np.eye(4), now=0.0)
    core = EgmBridgeCore(np.eye(4))
    core.set_twist([0.001, 0.0, 0.0, 0.0, 0.0, 0.001], 0.0)
    data = [ctl.robot_message(0.004 * (k + 1)) for k in range(packets)]
    out = []
    for k, d in enumerate(data):
        t0 = time.perf_counter()
        sample = parse_egm_robot(d)
        build_egm_sensor(k, k, core.step(sample.base_T_tool, 0.004, 0.0))
        out.append(time.perf_counter() - t0)
    return np.array(out)


def _row(name, x, base=None):
    med, p99 = np.median(x) * 1e6, np.percentile(x, 99) * 1e6
    ratio = '' if base is None else f'   x{np.median(x) / np.median(base):5.2f} median'
    print(f'{name:<34} median {med:8.1f} us   p99 {p99:8.1f} us{ratio}')


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--packets', type=int, default=2000)
    ns = ap.parse_args()
    port, close = _server('echo')
    try:
        echo = _round_trips(port, ns.packets)
    finally:
        close()
    port, close = _server('bridge')
    try:
        bridge = _round_trips(port, ns.packets)
    finally:
        latency, max_latency = close()
    compute = _core_only(ns.packets)
    print(f'EGM answer round trips on 127.0.0.1, {ns.packets} packets each '
          f'(EGM cycle: 4000 us)')
    _row('baseline: UDP echo process', echo)
    _row('egm_bridge link (full answer)', bridge, echo)
    _row('bridge core only (no sockets)', compute)
    print(f'{"link latency, last / max":<34} {latency * 1e6:8.1f} us / '
          f'{max_latency * 1e6:.1f} us (arrival to answer sent)')


if __name__ == '__main__':
    main()
