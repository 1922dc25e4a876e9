"""The emulated controller's UdpUc device: EgmRobot out at the EGM rate, EgmSensor in.

A thread of its own steps an `EgmControllerCore` on a fixed schedule and sends one
EgmRobot per cycle to the PC's address (the UdpUc remote address and port). Answers
arriving on the same socket go to the core.

One clock: the server's `clock` is the only time source of the core. The cycle times are
the grid core.time + k * cycle read on that clock (if the thread falls more than 5 cycles
behind it skips whole cycles, as a controller drops samples, and stays on the grid, so
`tm` steps by multiples of the cycle); arrivals are stamped with the same clock. RAPID's
instructions from other threads (`move_to`, `stop_session`, `start_session`) are queued
and run by the cycle thread at its next cycle time, never on a reading of the caller's
clock; each returns a `concurrent.futures.Future` that the caller may wait on.

For tests of the PC side it can impair the link: each packet in either direction is lost
with probability `loss`, and each outgoing packet is delayed by a uniform random time in
[0, `jitter`] s (which reorders them, as a congested network would).
"""

from collections import deque
from concurrent.futures import Future
import heapq
import math
import random
import select
import socket
import threading
import time

from slvs_sim.egm_controller import parse_egm_sensor, RUNNING


class EgmControllerServer:
    """UDP front end of an `EgmControllerCore`.

    Parameters
    ----------
    core : slvs_sim.egm_controller.EgmControllerCore
        The controller (its clock must be `clock`).
    remote_address, remote_port : str, int
        Where the PC (egm_bridge) listens.
    local_address, local_port : str, int
        The controller's own socket (0: a free port).
    stream : bool
        Send EgmRobot also between sessions (EGMStreamStart); otherwise only while running.
    loss, jitter : float
        Link impairment (probability, s).
    seed : int or None
        Seed of the impairment's random generator.
    clock : callable
        Monotonic time source, s.
    """

    def __init__(self, core, remote_address='127.0.0.1', remote_port=6511,
                 local_address='127.0.0.1', local_port=0, stream=True, loss=0.0, jitter=0.0,
                 seed=None, clock=time.monotonic):
        if not (0.0 <= loss < 1.0) or not (0.0 <= jitter):
            raise ValueError(f'loss must be in [0, 1) and jitter >= 0 s, got {loss}, {jitter}')
        self.core = core
        self.remote = (str(remote_address), int(remote_port))
        self.stream = bool(stream)
        self.loss, self.jitter = float(loss), float(jitter)
        self.clock = clock
        self._rng = random.Random(seed)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((local_address, int(local_port)))
        except OSError as exc:
            self._sock.close()
            raise ValueError(f'cannot bind UDP {local_address}:{local_port} for the EGM '
                             f'emulator: {exc}') from exc
        self._sock.setblocking(False)
        self.address = self._sock.getsockname()
        self._pending = []
        self._pending_seq = 0
        self._calls = deque()
        self._running = threading.Event()
        self._thread = None
        self._lock = threading.Lock()
        self.sent = 0
        self.received = 0
        self.malformed = 0
        self.dropped = 0
        self.send_errors = 0

    @property
    def port(self):
        """The bound local port."""
        return self.address[1]

    def start(self):
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name='egm_controller_udp',
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self):
        """Stop sending and close the socket (the controller goes away)."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self._sock.close()

    # -- RAPID instructions, from any thread -----------------------------------------------
    def move_to(self, base_T_flange, linear_speed=0.0, angular_speed=0.0):
        """Queue `EgmControllerCore.move_to` for the next cycle; returns its Future."""
        return self._post(lambda t: self.core.move_to(base_T_flange, t, linear_speed,
                                                      angular_speed))

    def stop_session(self, reason='stopped', restart=None):
        """Queue `EgmControllerCore.stop_session` for the next cycle; returns its Future."""
        return self._post(lambda t: self.core.stop_session(t, reason, restart))

    def start_session(self):
        """Queue `EgmControllerCore.start_session` for the next cycle; returns its Future."""
        return self._post(self.core.start_session)

    def _post(self, call):
        """Run `call(cycle_time)` in the cycle thread (at once if it is not running)."""
        fut = Future()
        self._calls.append((fut, call))
        if not self._running.is_set():
            self._run_calls(max(self.clock(), self.core.time))
        return fut

    def _run_calls(self, tick):
        while self._calls:
            fut, call = self._calls.popleft()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(call(tick))
            except Exception as exc:  # a bad instruction fails its caller, not the cycle
                fut.set_exception(exc)

    def send_raw(self, data):
        """Send any datagram to the PC from the controller's own socket (tests: junk)."""
        self._sock.sendto(bytes(data), self.remote)

    def _drain(self, now):
        while True:
            try:
                data, _ = self._sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable surfacing as ECONNREFUSED
                continue
            if self.loss and self._rng.random() < self.loss:
                self.dropped += 1
                continue
            try:
                sample = parse_egm_sensor(data)
            except ValueError:
                self.malformed += 1
                continue
            self.received += 1
            self.core.receive(sample, now)

    def _send(self, data):
        try:
            self._sock.sendto(data, self.remote)
            self.sent += 1
        except OSError:
            self.send_errors += 1

    def _queue(self, data, now):
        if self.loss and self._rng.random() < self.loss:
            self.dropped += 1
            return
        if self.jitter <= 0.0:
            self._send(data)
            return
        self._pending_seq += 1
        heapq.heappush(self._pending, (now + self._rng.uniform(0.0, self.jitter),
                                       self._pending_seq, data))

    def _flush(self, now):
        while self._pending and self._pending[0][0] <= now:
            self._send(heapq.heappop(self._pending)[2])

    def _loop(self):
        cycle = self.core.config.cycle
        next_t = self.core.time + cycle
        while self._running.is_set():
            now = self.clock()
            wake = next_t if not self._pending else min(next_t, self._pending[0][0])
            if now < wake:
                ready, _, _ = select.select([self._sock], [], [], min(wake - now, cycle))
                if ready:
                    self._drain(self.clock())
                continue
            self._drain(now)
            self._flush(now)
            if now >= next_t:
                if now - next_t > 5 * cycle:
                    next_t += cycle * math.floor((now - next_t) / cycle)
                tick = next_t
                self._run_calls(tick)
                self.core.step(tick)
                if self.core.session == RUNNING or self.stream:
                    self._queue(self.core.robot_message(tick), now)
                next_t = tick + cycle
        self._fail_calls()

    def _fail_calls(self):
        while self._calls:
            fut = self._calls.popleft()[0]
            if fut.set_running_or_notify_cancel():
                fut.set_exception(RuntimeError('the EGM emulator stopped'))
