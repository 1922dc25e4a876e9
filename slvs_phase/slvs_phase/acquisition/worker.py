"""The capture worker: one thread that owns the devices and runs sequences on request.

The trigger_driver node is a thin shell around this object: the `capture` service calls
`CaptureWorker.capture()` (which blocks the calling thread, not the executor's others),
and in free-running mode the worker starts a new sequence whenever no request waits.
Devices are opened lazily in the worker thread (windows and USB handles stay on one thread)
and closed after a device failure, so the next request opens them again: a camera unplugged
and plugged back, or a display that appears later, recovers without restarting the node.

One capture is one sequence, or with an exposure planner (slvs_phase.acquisition.exposure)
that brackets, one sequence per exposure of the plan, run back to back and published only
when every one of them is complete. After a published capture the planner sees its frames
and may change the next capture's exposure (one logged line per capture).

No ROS here.
"""

import collections
from dataclasses import dataclass
import threading
import time

from slvs_phase.acquisition.base import AcquisitionError
from slvs_phase.acquisition.sequencer import (
    AbortReason, Sequencer, SequenceResult)


@dataclass(frozen=True)
class Settings:
    """What the next sequence uses (read anew for every sequence).

    Attributes
    ----------
    pattern_set : slvs_phase.patterns.PatternSet
        Used unless the frame source dictates its own (a recording).
    config : slvs_phase.acquisition.sequencer.SequencerConfig
    sequence_timeout_s : float
        Deadline of a sequence when the request gives none, s; 0: none.
    """

    pattern_set: object
    config: object
    sequence_timeout_s: float = 0.0


class _Request:
    def __init__(self, timeout_s, sequence=None):
        self.timeout_s = timeout_s
        self.sequence = sequence
        self.done = threading.Event()
        self.result = None


class CaptureWorker:
    """Runs capture sequences in a thread of its own.

    Parameters
    ----------
    open_backends : callable
        open_backends(pattern_set) -> (projector, source), both opened; raises
        AcquisitionError (or anything) when a device cannot be used. Called in the worker
        thread.
    settings : callable
        settings() -> Settings, read at the start of every sequence.
    publish : callable
        publish(result, pattern_set) with a successful SequenceResult; called in the worker
        thread before `capture()` returns. An exception fails the request.
    free_running : bool
        Capture continuously when no request waits.
    period_s : float
        Free-running: shortest time between sequence starts, s.
    log_info, log_warn : callable, optional
        log(str).
    first_sequence_id : int
        Id of the first sequence; every started sequence takes the next id.
    on_result : callable, optional
        on_result(result) after every capture attempt, successful or not (diagnostics;
        for an HDR bracket the last sequence's result); called in the worker thread,
        exceptions are logged and ignored.
    exposure : slvs_phase.acquisition.exposure.ExposurePlanner, optional
        Plans each capture's exposures (`plan()`, s, None = leave the camera's) and learns
        from the published captures (`observe`); None: one sequence, exposure untouched.
    """

    def __init__(self, open_backends, settings, publish, free_running=False, period_s=0.0,
                 log_info=None, log_warn=None, first_sequence_id=1, on_result=None,
                 exposure=None):
        self._open_backends = open_backends
        self._settings = settings
        self._publish = publish
        self.free_running = bool(free_running)
        self.period_s = float(period_s)
        self._info = log_info or (lambda msg: None)
        self._warn = log_warn or (lambda msg: None)
        self._next_id = int(first_sequence_id)
        self._on_result = on_result
        self.exposure = exposure
        self.adjustment = None
        self._requests = collections.deque()
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._thread = None
        self._current = None
        self._backends = None
        self._backend_pattern_set = None
        self.sequencer = None
        self.published = 0
        self.aborted = 0

    def start(self):
        """Start the worker thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name='capture_worker',
                                            daemon=True)
            self._thread.start()

    def stop(self, timeout_s=5.0):
        """Stop the thread (cancelling a running sequence) and close the devices.

        Waiting requests fail. Returns True when the thread ended within `timeout_s`.
        """
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        ended = True
        if self._thread is not None:
            self._thread.join(timeout_s)
            ended = not self._thread.is_alive()
        else:
            self._close_backends()
        with self._cv:
            pending = list(self._requests)
            self._requests.clear()
            # a request the thread is still serving (it did not end in time): its caller
            # must not wait out the sequence's bound (a service thread the interpreter
            # joins at exit)
            if self._current is not None:
                pending.append(self._current)
        for req in pending:
            self._finish(req, self._failed(AbortReason.CANCELLED,
                                           'the trigger driver is shutting down'))
        return ended

    def capture(self, timeout_s=0.0, wait_s=None, sequence=None):
        """Capture one sequence; return its SequenceResult once published (or failed).

        Thread-safe; requests are served in order.

        Parameters
        ----------
        timeout_s : float
            Deadline of the sequence, s; 0: the settings' default.
        wait_s : float, optional
            Longest wait for the result (queueing included), s; None: until done.
        sequence : optional
            What to project instead of the settings' pattern set, for this request only
            (a slvs_phase.patterns.CalibrationSequence, or anything with `patterns()` and
            `count`): one sequence, the exposure left as it is (no HDR bracket, nothing
            learnt by the exposure planner); `publish` gets it as its second argument.
            A source that dictates its own set (a recording) refuses it.
        """
        if timeout_s < 0:
            raise ValueError(f'capture timeout must be >= 0 s, got {timeout_s!r}')
        req = _Request(float(timeout_s), sequence)
        with self._cv:
            if self._stop.is_set():
                return self._failed(AbortReason.CANCELLED,
                                    'the trigger driver is shutting down')
            self._requests.append(req)
            self._cv.notify_all()
        if not req.done.wait(wait_s):
            return self._failed(AbortReason.DEADLINE,
                                f'no capture result within {wait_s} s')
        return req.result

    # -- worker thread --------------------------------------------------------------

    def _loop(self):
        last_start = None
        while not self._stop.is_set():
            req = None
            with self._cv:
                if not self._requests:
                    if self.free_running:
                        wait = 0.0 if last_start is None else \
                            last_start + self.period_s - time.monotonic()
                    else:
                        wait = None
                    if wait is None or wait > 0:
                        self._cv.wait(wait)
                        continue
                else:
                    req = self._current = self._requests.popleft()
            last_start = time.monotonic()
            result = (self._run_one(req.timeout_s, req.sequence) if req is not None
                      else self._run_one(0.0))
            if self._on_result is not None:
                try:
                    self._on_result(result)
                except Exception as exc:
                    self._warn(f'result callback failed: {type(exc).__name__}: {exc}')
            if req is not None:
                with self._cv:
                    self._current = None
                self._finish(req, result)
            elif not result.success and not self._stop.is_set():
                # a broken device must not spin the free-running loop
                self._stop.wait(max(1.0, self.period_s))
        self._close_backends()

    def _finish(self, req, result):
        with self._cv:
            if req.done.is_set():       # failed by `stop` already
                return
            req.result = result
            req.done.set()

    def _failed(self, reason, message):
        return SequenceResult(self._next_id, 0, reason=reason, message=message)

    def _run_one(self, timeout_s, sequence=None):
        settings = self._settings()
        try:
            if self._backends is None:
                self._backends = self._open_backends(settings.pattern_set)
                source = self._backends[1]
                self._backend_pattern_set = getattr(source, 'pattern_set', None)
                self._info('camera and projector opened')
        except Exception as exc:
            self._backends = None
            kind = '' if isinstance(exc, AcquisitionError) else f'{type(exc).__name__}: '
            result = self._failed(AbortReason.DEVICE,
                                  f'cannot open the camera/projector: {kind}{exc}')
            self._warn(result.message)
            self.aborted += 1
            return result
        pattern_set = self._backend_pattern_set or settings.pattern_set
        if sequence is not None:
            if self._backend_pattern_set is not None:
                return self._failed(AbortReason.DEVICE,
                                    'the frame source replays a recording of its own '
                                    'pattern set; it cannot capture another sequence')
            pattern_set = sequence
        projector, source = self._backends
        try:
            projector.use(pattern_set)
        except AcquisitionError as exc:
            self.aborted += 1
            return self._failed(AbortReason.DEVICE, f'the projector cannot show the '
                                f'sequence: {exc}')
        plan = (None,) if self.exposure is None or sequence is not None \
            else tuple(self.exposure.plan())
        deadline = timeout_s if timeout_s > 0 else (settings.sequence_timeout_s or None)
        members = []
        for k, exposure in enumerate(plan):
            result = self._run_sequence(projector, source, pattern_set, settings, deadline,
                                        exposure, k, len(plan))
            if not result.success:
                break
            members.append(result)
        if result.success:
            try:
                for member in members:
                    self._publish(member, pattern_set)
                    self.published += 1
            except Exception as exc:
                result.reason = AbortReason.DEVICE
                result.message = (f'sequence {result.sequence_id} was captured but publishing '
                                  f'it failed: {type(exc).__name__}: {exc}')
            else:
                if sequence is None:
                    self._observe(members)
                return result
        self.aborted += 1
        self._warn(f'sequence {result.sequence_id} aborted ({result.reason.value}): '
                   f'{result.message}')
        if result.reason is AbortReason.DEVICE:
            self._close_backends()
        return result

    def _run_sequence(self, projector, source, pattern_set, settings, deadline, exposure,
                      index, count):
        sequence_id = self._next_id
        self._next_id += 1
        where = '' if count == 1 else f'exposure {index + 1} of {count}: '
        if exposure is not None:
            try:
                source.set_exposure(float(exposure))
            except Exception as exc:
                kind = '' if isinstance(exc, AcquisitionError) else f'{type(exc).__name__}: '
                return SequenceResult(sequence_id, pattern_set.count, reason=AbortReason.DEVICE,
                                      message=f'{where}cannot set the exposure to '
                                              f'{exposure * 1e3:.3f} ms: {kind}{exc}',
                                      exposure_index=index, exposure_count=count)
        sequencer = Sequencer(projector, source, pattern_set, settings.config,
                              log=self._warn)
        self.sequencer = sequencer
        result = sequencer.run(sequence_id, deadline_s=deadline, cancel=self._stop)
        result.exposure_time = 0.0 if exposure is None else float(exposure)
        result.exposure_index, result.exposure_count = index, count
        if not result.success and where:
            result.message = where + result.message
        return result

    def _observe(self, members):
        if self.exposure is None:
            return
        try:
            adj = self.exposure.observe(
                ([cf.frame.image for cf in m.frames], [cf.pattern for cf in m.frames])
                for m in members)
        except Exception as exc:
            self._warn(f'exposure control skipped this capture: {type(exc).__name__}: {exc}')
            return
        if adj is not None:
            self.adjustment = adj
            self._info(adj.message)

    def _close_backends(self):
        backends, self._backends = self._backends, None
        if backends is None:
            return
        for obj in {id(b): b for b in backends}.values():
            try:
                obj.close()
            except Exception as exc:
                self._warn(f'closing {type(obj).__name__} failed: {exc}')
