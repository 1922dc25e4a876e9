"""Assemble fringe frames into sequences and decode them as they stream in (no ROS imports).

The phase_decoder node hands every FringeFrame to a `SequenceAssembler` as a `FrameMeta`
plus the image array (or the reason the image could not be read). The assembler checks
each frame against its sequence (sequence id, index order, count, pattern metadata, size,
dtype, frame_id), feeds a `StreamingDecoder`, and returns events: a finished map, a dropped
sequence with the reason, or an ignored frame. A sequence with any fault is dropped whole:
no partial map ever comes out, and frames of another sequence never enter it.

Sequence ids compare in serial-number arithmetic (uint32, RFC 1982): while a sequence is
being assembled, a frame of a newer sequence drops it (its frames are missing) and starts
the new one; frames of older sequences are ignored. When no sequence is in progress an
index-0 frame starts a new one whatever its id, so a restarted driver is followed.
"""

from dataclasses import dataclass, field
import math
import time
from typing import Optional

import numpy as np

from slvs_phase.decode import DecoderParams, PhaseResult, StreamingDecoder
from slvs_phase.patterns import from_metadata


@dataclass(frozen=True)
class FrameMeta:
    """What a FringeFrame says about itself (everything but the pixels)."""

    sequence_id: int
    index: int
    count: int
    group: int
    period_px: float
    steps: int
    step: int
    width_px: int
    height_px: int
    group_periods_px: tuple
    group_steps: tuple
    stamp_ns: int = 0
    frame_id: str = ''


@dataclass
class SequenceEvent:
    """Outcome of a frame: kind 'map' (result set), 'dropped' or 'ignored' (reason set)."""

    kind: str
    sequence_id: int
    reason: str = ''
    result: Optional[PhaseResult] = None
    stamp_ns: int = 0
    frame_id: str = ''
    #: time from the last frame's hand-over to the finished map, s
    finish_time: float = 0.0
    #: mean time to fold one frame into the running sums, s
    frame_time: float = 0.0
    pattern_set: object = None


def newer(a, b):
    """True when uint32 sequence id `a` is newer than `b` (serial-number arithmetic)."""
    d = (int(a) - int(b)) % (1 << 32)
    return 0 < d < (1 << 31)


@dataclass
class _Sequence:
    sequence_id: int
    meta0: FrameMeta
    decoder: Optional[StreamingDecoder] = None
    pattern_set: object = None
    patterns: list = field(default_factory=list)
    state: str = 'active'          # 'active', 'done' (map returned) or 'dropped'
    frame_times: list = field(default_factory=list)


class SequenceAssembler:
    """Frame-by-frame sequence checking and streaming decoding (see the module docstring).

    Parameters
    ----------
    params : DecoderParams, optional
        Decoder thresholds; `set_params` changes them from the next sequence on.
    clock : callable, optional
        Monotonic time in s (default time.perf_counter), for the timing figures and
        `expire`.
    """

    def __init__(self, params=None, clock=time.perf_counter):
        self._params = DecoderParams() if params is None else params
        self._clock = clock
        self._seq = None
        self._last_frame_time = None
        self._decoders = {}

    def set_params(self, params):
        """Decoder parameters for sequences that start from now on."""
        if not isinstance(params, DecoderParams):
            raise TypeError(f'params must be a DecoderParams, got {type(params).__name__}')
        self._params = params

    @property
    def in_progress(self):
        """Sequence id being assembled, or None."""
        return self._seq.sequence_id if self._seq is not None and \
            self._seq.state == 'active' else None

    def expire(self, timeout_s):
        """Drop the sequence in progress if no frame came for `timeout_s` s (events list)."""
        if self.in_progress is None or self._last_frame_time is None:
            return []
        idle = self._clock() - self._last_frame_time
        if idle <= timeout_s:
            return []
        s = self._seq
        return [self._drop(f'sequence {s.sequence_id} dropped: no frame for {idle:.1f} s '
                           f'after frame {s.decoder.next_index - 1 if s.decoder else "?"} '
                           f'of {s.meta0.count}')]

    def add(self, meta, image, error=None):
        """Hand over one frame; returns a list of SequenceEvent (possibly empty).

        Parameters
        ----------
        meta : FrameMeta
        image : ndarray (H, W) uint8 / uint16, or None when it could not be read
        error : str, optional
            Why the image could not be read (the sequence is then dropped with it).
        """
        t0 = self._clock()
        self._last_frame_time = t0
        events = []
        seq = self._seq
        sid = int(meta.sequence_id)
        if seq is not None and sid != seq.sequence_id:
            if seq.state == 'active':
                if not newer(sid, seq.sequence_id):
                    return [SequenceEvent('ignored', sid, f'frame {meta.index} of older '
                                          f'sequence {sid} ignored (assembling sequence '
                                          f'{seq.sequence_id})')]
                got = seq.decoder.next_index if seq.decoder else 0
                events.append(self._drop(
                    f'sequence {seq.sequence_id} dropped incomplete ({got} of '
                    f'{seq.meta0.count} frames): sequence {sid} began'))
            elif meta.index != 0 and not newer(sid, seq.sequence_id):
                return [SequenceEvent('ignored', sid, f'late frame {meta.index} of older '
                                      f'sequence {sid} ignored')]
            seq = None
        if seq is not None and seq.state != 'active':
            return [SequenceEvent('ignored', sid, f'frame {meta.index} of sequence {sid} '
                                  f'ignored: the sequence is already {seq.state}')]
        if seq is None:
            seq = self._seq = _Sequence(sid, meta)
            problem = self._start(seq, meta, image)
            if problem:
                events.append(self._drop(problem))
                return events
        problem = error and f'frame {meta.index}: {error}'
        problem = problem or self._check(seq, meta, image)
        if problem:
            events.append(self._drop(f'sequence {sid} dropped: {problem}'))
            return events
        try:
            seq.decoder.add(meta.index, image)
        except ValueError as e:
            events.append(self._drop(f'sequence {sid} dropped: {e}'))
            return events
        dt = self._clock() - t0
        if seq.decoder.complete:
            seq.state = 'done'
            result = seq.decoder.finish()
            events.append(SequenceEvent(
                'map', sid, result=result, stamp_ns=meta.stamp_ns,
                frame_id=seq.meta0.frame_id, finish_time=dt,
                frame_time=float(np.mean(seq.frame_times)) if seq.frame_times else dt,
                pattern_set=seq.pattern_set))
        else:
            seq.frame_times.append(dt)
        return events

    # -- internals ---------------------------------------------------------------------

    def _drop(self, reason):
        s = self._seq
        s.state = 'dropped'
        if s.decoder is not None:
            s.decoder.reset()
        return SequenceEvent('dropped', s.sequence_id, reason, stamp_ns=s.meta0.stamp_ns,
                             frame_id=s.meta0.frame_id)

    def _start(self, seq, meta, image):
        sid = seq.sequence_id
        try:
            ps = from_metadata(meta.group_periods_px, meta.group_steps, meta.width_px,
                               meta.height_px)
        except (TypeError, ValueError) as e:
            return f'sequence {sid} dropped: its pattern metadata is invalid: {e}'
        if meta.count != ps.count:
            return (f'sequence {sid} dropped: count {meta.count} does not match the '
                    f'{ps.count} frames of its pattern set {list(meta.group_steps)}')
        if image is None or getattr(image, 'ndim', 0) != 2:
            return None     # _check reports it
        h, w = image.shape
        key = (ps, h, w)
        dec = self._decoders.get(key)
        if dec is None or dec.params != self._params:
            # one decoder (40 MB of sums at full resolution) per set and size, reused
            try:
                dec = StreamingDecoder(ps, h, w, self._params)
            except (TypeError, ValueError) as e:
                return f'sequence {sid} dropped: no decoder for it: {e}'
            self._decoders = {key: dec}
        dec.reset()
        seq.decoder = dec
        seq.pattern_set = ps
        seq.patterns = ps.patterns()
        return None

    def _check(self, seq, meta, image):
        m0 = seq.meta0
        i = meta.index
        if image is None:
            return f'frame {i} has no image'
        if seq.decoder is None:
            return f'frame {i}: the image is not a 2-D mono8 / mono16 array'
        if meta.count != m0.count:
            return f'frame {i} says the sequence has {meta.count} frames, frame 0 said {m0.count}'
        if (tuple(meta.group_periods_px) != tuple(m0.group_periods_px)
                or tuple(meta.group_steps) != tuple(m0.group_steps)
                or (meta.width_px, meta.height_px) != (m0.width_px, m0.height_px)):
            return f'frame {i} carries a different pattern set from frame 0'
        if meta.frame_id != m0.frame_id:
            return f'frame {i} has frame_id {meta.frame_id!r}, frame 0 had {m0.frame_id!r}'
        if 0 <= i < len(seq.patterns):
            p = seq.patterns[i]
            if (meta.group, meta.steps, meta.step) != (p.group, p.steps, p.step) or \
                    not math.isclose(meta.period_px, p.period_px, rel_tol=1e-9):
                return (f'frame {i} shows pattern group {meta.group} step {meta.step}/'
                        f'{meta.steps} (period {meta.period_px} px) where the set has group '
                        f'{p.group} step {p.step}/{p.steps} (period {p.period_px} px)')
        return None
