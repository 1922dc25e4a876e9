"""The capture sequencer: one fringe sequence, frame by frame, with timeouts and retries.

For every pattern of the set, in projection order, one *attempt* is

    SHOWING   projector.show(pattern)
    SETTLING  wait `settle_s` (projector refresh, camera exposure start, LED rise)
    GRABBING  source.trigger(); source.grab(frame_timeout_s)

An attempt that ends in `FrameTimeout` or `BadFrame` (wrong size or dtype, a frame of a
different size than the sequence's first one) is repeated up to `max_retries` times; then
the sequence is ABORTED with the reason. A `DeviceError`, or any unexpected exception from
a backend, aborts at once. A sequence also aborts when its overall deadline passes or when
it is cancelled. An aborted result carries the frames captured so far, but its `success`
is false and callers must not publish it: a fringe sequence with a frame missing is
worthless.

No ROS here: the node and the tests drive the same object.
"""

import dataclasses
from dataclasses import dataclass, field
import enum
import math
import threading
import time

import numpy as np

from slvs_phase.acquisition.base import (
    AcquisitionError, BadFrame, check_image, DeviceError, FrameTimeout)


class State(enum.Enum):
    """Where the sequencer is; `Sequencer.state` reads it from another thread."""

    IDLE = 'idle'
    SHOWING = 'showing'
    SETTLING = 'settling'
    GRABBING = 'grabbing'
    DONE = 'done'
    ABORTED = 'aborted'


class AbortReason(enum.Enum):
    """Why a sequence was aborted."""

    TIMEOUT = 'timeout'        # a frame never arrived within the retries
    BAD_FRAME = 'bad_frame'    # frames arrived but were unusable within the retries
    DEVICE = 'device'          # the projector or camera failed
    DEADLINE = 'deadline'      # the whole sequence took longer than allowed
    CANCELLED = 'cancelled'    # stop requested (node shutting down)


@dataclass(frozen=True)
class SequencerConfig:
    """Timing and checks of a capture sequence.

    Attributes
    ----------
    settle_s : float
        Delay between showing a pattern and triggering the camera, s (>= 0).
    frame_timeout_s : float
        Longest wait for one frame after its trigger, s (> 0).
    max_retries : int
        Extra attempts per frame after a timeout or bad frame (>= 0).
    frame_shape : tuple of int or None
        Required (rows, columns) of every frame; None accepts any size, but every frame
        of one sequence must have the size and dtype of its first frame.
    """

    settle_s: float = 0.0
    frame_timeout_s: float = 1.0
    max_retries: int = 2
    frame_shape: tuple = None

    def __post_init__(self):
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f'settle_s must be a finite delay >= 0 s, got {self.settle_s!r}')
        if not (math.isfinite(self.frame_timeout_s) and self.frame_timeout_s > 0):
            raise ValueError(f'frame_timeout_s must be a finite time > 0 s, '
                             f'got {self.frame_timeout_s!r}')
        if not (isinstance(self.max_retries, (int, np.integer)) and self.max_retries >= 0):
            raise ValueError(f'max_retries must be an integer >= 0, got {self.max_retries!r}')
        if self.frame_shape is not None:
            shape = tuple(int(v) for v in self.frame_shape)
            if len(shape) != 2 or min(shape) < 1:
                raise ValueError(f'frame_shape must be (rows, columns) > 0, '
                                 f'got {self.frame_shape!r}')
            object.__setattr__(self, 'frame_shape', shape)


@dataclass(frozen=True)
class CapturedFrame:
    """A frame of a sequence with the pattern that lit it.

    `shown_at` and `triggered_at` are host monotonic times (s) of the successful attempt;
    `attempts` counts the attempts this frame needed (1 = no retry).
    """

    pattern: object
    frame: object
    attempts: int
    shown_at: float
    triggered_at: float


@dataclass
class SequenceResult:
    """Outcome of `Sequencer.run`.

    Attributes
    ----------
    sequence_id : int
    count : int
        Frames the complete sequence has.
    frames : list of CapturedFrame
        In projection order; all `count` of them when `success`, the ones captured
        before the abort otherwise.
    reason : AbortReason or None
        None when the sequence is complete.
    message : str
        Why it was aborted (a sentence naming the frame and the cause); empty on success.
    retries : int
        Attempts beyond the first, summed over the frames.
    exposure_time : float
        Exposure the camera was set to for this sequence, s; 0: left as it was (unknown).
    exposure_index, exposure_count : int
        Place of this sequence in its capture: exposure_index 0 .. exposure_count - 1 of
        an HDR bracket (slvs_phase.acquisition.exposure); 0 and 1 for a plain capture.
    """

    sequence_id: int
    count: int
    frames: list = field(default_factory=list)
    reason: AbortReason = None
    message: str = ''
    retries: int = 0
    exposure_time: float = 0.0
    exposure_index: int = 0
    exposure_count: int = 1

    @property
    def success(self):
        """True when every frame of the set was captured."""
        return self.reason is None and len(self.frames) == self.count


class _Abort(Exception):
    def __init__(self, reason, message):
        super().__init__(message)
        self.reason = reason
        self.message = message


class Sequencer:
    """Runs capture sequences of one pattern set on one projector and frame source.

    Parameters
    ----------
    projector : slvs_phase.acquisition.base.Projector
        Already opened.
    source : slvs_phase.acquisition.base.FrameSource
        Already opened; may be the same object as `projector`.
    pattern_set : slvs_phase.patterns.PatternSet
    config : SequencerConfig
    clock : callable, optional
        Monotonic time in s (default time.monotonic); tests inject their own.
    log : callable, optional
        log(str) for per-attempt warnings (retries); default: silent.
    """

    def __init__(self, projector, source, pattern_set, config=None, clock=time.monotonic,
                 log=None):
        self.projector = projector
        self.source = source
        self.pattern_set = pattern_set
        self.config = SequencerConfig() if config is None else config
        self._clock = clock
        self._log = log if log is not None else (lambda msg: None)
        self._state = State.IDLE

    @property
    def state(self):
        """The current `State`."""
        return self._state

    def run(self, sequence_id, deadline_s=None, cancel=None):
        """Capture the whole pattern set once.

        Parameters
        ----------
        sequence_id : int
            Id given to the backends (`begin`) and to the result.
        deadline_s : float, optional
            Longest duration of the whole sequence, s; None: no limit beyond the
            per-frame timeouts.
        cancel : threading.Event, optional
            Set it to abort (reason CANCELLED) at the next step; it also cuts the
            settling delay short.

        Returns
        -------
        SequenceResult
            Never raises for device trouble: failures are in `reason` / `message`.
        """
        if deadline_s is not None and not (deadline_s > 0):
            raise ValueError(f'sequence deadline must be > 0 s, got {deadline_s!r}')
        cancel = threading.Event() if cancel is None else cancel
        patterns = self.pattern_set.patterns()
        result = SequenceResult(int(sequence_id), len(patterns))
        end = None if deadline_s is None else self._clock() + deadline_s
        try:
            for obj in _unique((self.projector, self.source)):
                begin = getattr(obj, 'begin', None)
                if begin is not None:
                    begin(int(sequence_id), len(patterns))
            for pattern in patterns:
                result.frames.append(self._capture_one(pattern, result, end, cancel))
            self._state = State.DONE
        except _Abort as abort:
            result.reason, result.message = abort.reason, abort.message
            self._state = State.ABORTED
        except AcquisitionError as exc:  # begin() of a backend
            result.reason = AbortReason.DEVICE
            result.message = f'sequence {sequence_id} could not start: {exc}'
            self._state = State.ABORTED
        return result

    def _capture_one(self, pattern, result, end, cancel):
        cfg = self.config
        where = (f'frame {pattern.index + 1} of {result.count} (group {pattern.group}, '
                 f'step {pattern.step})')
        attempts = cfg.max_retries + 1
        last = None
        for attempt in range(1, attempts + 1):
            self._check_time(end, cancel, where)
            try:
                self._state = State.SHOWING
                self.projector.show(pattern)
                shown_at = self._clock()
                self._state = State.SETTLING
                if cfg.settle_s > 0 and cancel.wait(cfg.settle_s):
                    raise _Abort(AbortReason.CANCELLED, f'capture cancelled at {where}')
                self._check_time(end, cancel, where)
                self._state = State.GRABBING
                self.source.trigger()
                triggered_at = self._clock()
                timeout = cfg.frame_timeout_s
                if end is not None:
                    timeout = min(timeout, max(end - triggered_at, 1e-3))
                frame = self.source.grab(timeout)
                frame = self._check_frame(frame, result, where)
            except (FrameTimeout, BadFrame) as exc:
                last = exc
                result.retries += attempt < attempts
                self._log(f'{where}, attempt {attempt} of {attempts}: {exc}')
                continue
            except _Abort:
                raise
            except DeviceError as exc:
                raise _Abort(AbortReason.DEVICE, f'{where}: device failed: {exc}') from exc
            except Exception as exc:  # a backend bug must not kill the driver
                raise _Abort(AbortReason.DEVICE,
                             f'{where}: backend raised {type(exc).__name__}: {exc}') from exc
            return CapturedFrame(pattern, frame, attempt, shown_at, triggered_at)
        self._check_time(end, cancel, where)
        reason = AbortReason.TIMEOUT if isinstance(last, FrameTimeout) else AbortReason.BAD_FRAME
        raise _Abort(reason, f'{where}: {last} (gave up after {attempts} attempts)')

    def _check_time(self, end, cancel, where):
        if cancel.is_set():
            raise _Abort(AbortReason.CANCELLED, f'capture cancelled at {where}')
        if end is not None and self._clock() >= end:
            raise _Abort(AbortReason.DEADLINE, f'capture deadline passed at {where}')

    def _check_frame(self, frame, result, where):
        image = check_image(frame.image)
        want = self.config.frame_shape
        if want is None and result.frames:
            want = result.frames[0].frame.image.shape
        if want is not None and image.shape != tuple(want):
            raise BadFrame(f'camera frame is {image.shape[1]} x {image.shape[0]} px, '
                           f'expected {want[1]} x {want[0]} px')
        if result.frames and image.dtype != result.frames[0].frame.image.dtype:
            raise BadFrame(f'camera frame dtype {image.dtype} differs from the first frame '
                           f'of the sequence ({result.frames[0].frame.image.dtype})')
        return frame if image is frame.image else dataclasses.replace(frame, image=image)


def _unique(objs):
    seen = []
    for o in objs:
        if all(o is not s for s in seen):
            seen.append(o)
    return seen
