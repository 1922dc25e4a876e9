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

Untrusted input is screened before any work or allocation (`SequenceLimits`): frame and
step counts, group counts, image and projector sizes have upper bounds, and every frame's
stamp must be a valid builtin_interfaces/Time (sec >= 0, nanosec < 1e9) not far ahead of
the clock, so a bad frame costs microseconds and a map's stamp is always one a frame
carried. Every dropped sequence has a reason and a cause (`CAUSES`), counted per cause.

High-dynamic-range captures (FringeFrame.exposure_count > 1) are sequences with
consecutive ids, one per exposure; `CaptureAssembler` takes the assembler's events, keeps
the maps of a capture until its last exposure is decoded and returns one fused map
(slvs_phase.hdr) stamped with the last exposure. A capture with a member dropped, missing
or out of place is dropped whole, with a reason.
"""

from collections import Counter
from dataclasses import dataclass, field
import math
import time
from typing import Optional

import numpy as np

from slvs_phase.decode import DecoderParams, PhaseResult, StreamingDecoder
from slvs_phase.hdr import fused_result
from slvs_phase.patterns import from_metadata


#: why a sequence was dropped (`SequenceEvent.cause`, `SequenceAssembler.drop_counts`)
CAUSES = ('limits', 'stamp', 'metadata', 'order', 'image', 'superseded', 'timeout')

_INT32_MAX = 2**31 - 1
#: most exposures of one HDR capture (FringeFrame.exposure_count)
MAX_EXPOSURES = 8


@dataclass(frozen=True)
class SequenceLimits:
    """Upper bounds a sequence must keep, checked before any work is done for it.

    Attributes
    ----------
    max_frames : int
        Frames of a set (FringeFrame.count); the default sets have 20.
    max_groups : int
        Frequency groups of a set.
    max_steps : int
        Phase steps of one group.
    max_image_side : int
        Camera image width or height, pixels.
    max_image_pixels : int
        Camera image width x height, pixels: a streaming decoder keeps about 17 bytes per
        pixel (float32 sums and outputs), 570 MB at the default 2^25.
    max_projector_side : int
        Projector width_px / height_px of the pattern metadata, pixels.
    max_future_s : float
        A frame stamped more than this ahead of the stamp clock is refused, s.
    """

    max_frames: int = 256
    max_groups: int = 16
    max_steps: int = 64
    max_image_side: int = 16384
    max_image_pixels: int = 2**25
    max_projector_side: int = 65535
    max_future_s: float = 5.0

    def __post_init__(self):
        for name in ('max_frames', 'max_groups', 'max_steps', 'max_image_side',
                     'max_image_pixels', 'max_projector_side'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f'{name} must be an integer >= 1, got {v!r}')
        if not (math.isfinite(self.max_future_s) and self.max_future_s >= 0):
            raise ValueError(f'max_future_s must be a finite number >= 0 s, '
                             f'got {self.max_future_s!r}')


def stamp_problem(sec, nanosec, now_ns, max_future_s):
    """Why a builtin_interfaces/Time stamp is refused, or None when it is valid.

    Parameters
    ----------
    sec, nanosec : int
        The stamp's fields as received (the message types are int32 and uint32).
    now_ns : int
        The stamp clock's time, ns; 0 (a simulated clock not started yet) skips the
        future check.
    max_future_s : float
        Largest allowed lead of the stamp over `now_ns`, s.
    """
    if not (0 <= sec <= _INT32_MAX):
        return f'stamp sec {sec} is outside 0 .. {_INT32_MAX}'
    if not (0 <= nanosec < 10**9):
        return f'stamp nanosec {nanosec} is outside 0 .. 999999999'
    lead = sec * 10**9 + nanosec - int(now_ns)
    if now_ns > 0 and lead > max_future_s * 1e9:
        return (f'stamp {sec}.{nanosec:09d} s is {lead * 1e-9:.3g} s ahead of the clock '
                f'(at most {max_future_s:g} s allowed)')
    return None


@dataclass(frozen=True)
class FrameMeta:
    """What a FringeFrame says about itself (everything but the pixels), unvalidated.

    `stamp_sec` and `stamp_nanosec` are the header stamp's fields as received.
    """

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
    stamp_sec: int = 0
    stamp_nanosec: int = 0
    frame_id: str = ''
    exposure_time: float = 0.0     # s; 0: unknown
    exposure_index: int = 0        # this sequence's exposure within its capture
    exposure_count: int = 1        # exposures of the capture (1: no HDR)

    @property
    def stamp_ns(self):
        """The stamp in ns (meaningful once `stamp_problem` accepted it)."""
        return int(self.stamp_sec) * 10**9 + int(self.stamp_nanosec)


@dataclass
class SequenceEvent:
    """Outcome of a frame: kind 'map' (result set), 'dropped' or 'ignored' (reason set).

    A dropped sequence's `cause` is one of `CAUSES`; `stamp_ns` is a valid stamp (that of
    the map's last frame, or of the dropped sequence's first frame if it was valid, else 0).
    """

    kind: str
    sequence_id: int
    reason: str = ''
    cause: str = ''
    result: Optional[PhaseResult] = None
    stamp_ns: int = 0
    frame_id: str = ''
    #: time from the last frame's hand-over to the finished map, s
    finish_time: float = 0.0
    #: mean time to fold one frame into the running sums, s
    frame_time: float = 0.0
    pattern_set: object = None
    exposure_time: float = 0.0
    exposure_index: int = 0
    exposure_count: int = 1
    #: pixels of the fused map taken from each exposure (HDR maps only)
    exposure_pixels: tuple = ()
    #: the region of interest the map was published with (slvs_phase.roi.Crop; the node
    #: sets it when it publishes the map)
    crop: object = None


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
    stamp_ns: int = 0              # frame 0's stamp once it was found valid
    dtype: object = None           # frame 0's image dtype


class SequenceAssembler:
    """Frame-by-frame sequence checking and streaming decoding (see the module docstring).

    Parameters
    ----------
    params : DecoderParams, optional
        Decoder thresholds; `set_params` changes them from the next sequence on.
    clock : callable, optional
        Monotonic time in s (default time.perf_counter), for the timing figures and
        `expire`.
    limits : SequenceLimits, optional
        Bounds on sizes, counts and stamps (default `SequenceLimits()`).
    stamp_clock : callable, optional
        The clock frame stamps are compared with, ns (default time.time_ns; a node passes
        its ROS clock, which reads 0 while simulated time has not started).
    """

    def __init__(self, params=None, clock=time.perf_counter, limits=None,
                 stamp_clock=time.time_ns):
        self._params = DecoderParams() if params is None else params
        self._limits = SequenceLimits() if limits is None else limits
        if not isinstance(self._limits, SequenceLimits):
            raise TypeError(f'limits must be a SequenceLimits, got '
                            f'{type(self._limits).__name__}')
        self._clock = clock
        self._stamp_clock = stamp_clock
        self._seq = None
        self._last_frame_time = None
        self._decoders = {}
        self._drops = Counter()

    def set_params(self, params):
        """Decoder parameters for sequences that start from now on."""
        if not isinstance(params, DecoderParams):
            raise TypeError(f'params must be a DecoderParams, got {type(params).__name__}')
        self._params = params

    @property
    def limits(self):
        """The SequenceLimits in force."""
        return self._limits

    @property
    def drop_counts(self):
        """Sequences dropped so far, per cause: {cause: count} over all of `CAUSES`."""
        return {c: self._drops[c] for c in CAUSES}

    @property
    def in_progress(self):
        """Sequence id being assembled, or None."""
        return self._seq.sequence_id if self._seq is not None and \
            self._seq.state == 'active' else None

    def expire(self, timeout_s):
        """Drop the sequence in progress if no frame came for `timeout_s` s (events list).

        Idle time counts from when the last frame was done with, not from its arrival: a
        slow `add` (a first decode loading its kernels, a starved process) is not a gap
        in the stream, and the frames behind it may not have been queued yet.
        """
        if self.in_progress is None or self._last_frame_time is None:
            return []
        idle = self._clock() - self._last_frame_time
        if idle <= timeout_s:
            return []
        s = self._seq
        return [self._drop('timeout',
                           f'sequence {s.sequence_id} dropped: no frame for {idle:.1f} s '
                           f'after frame {s.decoder.next_index - 1 if s.decoder else "?"} '
                           f'of {s.meta0.count}')]

    def add(self, meta, image, error=None):
        """Hand over one frame; returns a list of SequenceEvent (possibly empty).

        See `_add`; the idle time of `expire` restarts when this returns.
        """
        try:
            return self._add(meta, image, error)
        finally:
            self._last_frame_time = self._clock()

    def _add(self, meta, image, error=None):
        """Hand over one frame; returns a list of SequenceEvent (possibly empty).

        Parameters
        ----------
        meta : FrameMeta
        image : ndarray (H, W) uint8 / uint16, or None when it could not be read
        error : str, optional
            Why the image could not be read (the sequence is then dropped with it).
        """
        t0 = self._clock()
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
                events.append(self._drop('superseded',
                                         f'sequence {seq.sequence_id} dropped incomplete '
                                         f'({got} of {seq.meta0.count} frames): sequence '
                                         f'{sid} began'))
            elif meta.index != 0 and not newer(sid, seq.sequence_id):
                return [SequenceEvent('ignored', sid, f'late frame {meta.index} of older '
                                      f'sequence {sid} ignored')]
            seq = None
        if seq is not None and seq.state != 'active':
            return [SequenceEvent('ignored', sid, f'frame {meta.index} of sequence {sid} '
                                  f'ignored: the sequence is already {seq.state}')]
        starts = seq is None
        if starts:
            seq = self._seq = _Sequence(sid, meta)
        # bounds and stamp first: nothing is built for a frame that breaks them
        problem = self._screen(meta, image)
        if problem is None and starts:
            seq.stamp_ns = meta.stamp_ns
            problem = self._start(seq, meta, image)
        if problem is None and error:
            problem = 'image', f'frame {meta.index}: {error}'
        problem = problem or self._check(seq, meta, image)
        if problem:
            cause, what = problem
            events.append(self._drop(cause, f'sequence {sid} dropped: {what}'))
            return events
        try:
            seq.decoder.add(meta.index, image)
        except ValueError as e:
            events.append(self._drop('order', f'sequence {sid} dropped: {e}'))
            return events
        dt = self._clock() - t0
        if seq.decoder.complete:
            seq.state = 'done'
            result = seq.decoder.finish()
            events.append(SequenceEvent(
                'map', sid, result=result, stamp_ns=meta.stamp_ns,
                frame_id=seq.meta0.frame_id, finish_time=dt,
                frame_time=float(np.mean(seq.frame_times)) if seq.frame_times else dt,
                pattern_set=seq.pattern_set, exposure_time=float(seq.meta0.exposure_time),
                exposure_index=int(seq.meta0.exposure_index),
                exposure_count=int(seq.meta0.exposure_count)))
        else:
            seq.frame_times.append(dt)
        return events

    # -- internals ---------------------------------------------------------------------

    def _drop(self, cause, reason):
        s = self._seq
        s.state = 'dropped'
        if s.decoder is not None:
            s.decoder.reset()
        self._drops[cause] += 1
        return SequenceEvent('dropped', s.sequence_id, reason, cause=cause,
                             stamp_ns=s.stamp_ns, frame_id=s.meta0.frame_id)

    def _screen(self, meta, image):
        """(cause, problem) when a frame breaks a limit or has an invalid stamp, else None.

        Comparisons of integers only, before anything is built or allocated for the frame.
        """
        lim = self._limits
        i = meta.index
        if meta.count > lim.max_frames:
            return 'limits', (f'frame {i} claims a set of {meta.count} frames (at most '
                              f'{lim.max_frames})')
        n_groups = max(len(meta.group_steps), len(meta.group_periods_px))
        if n_groups > lim.max_groups:
            return 'limits', (f'frame {i} claims a set of {n_groups} groups (at most '
                              f'{lim.max_groups})')
        steps = max(meta.group_steps, default=0)
        if steps > lim.max_steps or meta.steps > lim.max_steps:
            return 'limits', (f'frame {i} claims a group of {max(steps, meta.steps)} phase '
                              f'steps (at most {lim.max_steps})')
        if meta.exposure_count > MAX_EXPOSURES:
            return 'limits', (f'frame {i} claims a capture of {meta.exposure_count} exposures '
                              f'(at most {MAX_EXPOSURES})')
        if max(meta.width_px, meta.height_px) > lim.max_projector_side:
            return 'limits', (f'frame {i} claims a projector of {meta.width_px} x '
                              f'{meta.height_px} px (at most {lim.max_projector_side} a side)')
        if image is not None and getattr(image, 'ndim', 0) == 2:
            h, w = image.shape
            if max(h, w) > lim.max_image_side or h * w > lim.max_image_pixels:
                return 'limits', (f'frame {i} is a {w} x {h} image (at most '
                                  f'{lim.max_image_side} px a side and '
                                  f'{lim.max_image_pixels} px)')
        why = stamp_problem(int(meta.stamp_sec), int(meta.stamp_nanosec),
                            self._stamp_clock(), lim.max_future_s)
        if why is not None:
            return 'stamp', f'frame {i}: {why}'
        return None

    def _start(self, seq, meta, image):
        try:
            ps = from_metadata(meta.group_periods_px, meta.group_steps, meta.width_px,
                               meta.height_px)
        except (TypeError, ValueError) as e:
            return 'metadata', f'its pattern metadata is invalid: {e}'
        if not (1 <= meta.exposure_count and 0 <= meta.exposure_index < meta.exposure_count):
            return 'metadata', (f'exposure index {meta.exposure_index} is outside its capture '
                                f'of {meta.exposure_count} exposures')
        if not (math.isfinite(meta.exposure_time) and meta.exposure_time >= 0):
            return 'metadata', (f'exposure time {meta.exposure_time!r} s is not a finite time '
                                f'>= 0')
        if meta.count != ps.count:
            return 'metadata', (f'count {meta.count} does not match the {ps.count} frames of '
                                f'its pattern set {list(meta.group_steps)}')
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
                return 'metadata', f'no decoder for it: {e}'
            self._decoders = {key: dec}
        dec.reset()
        seq.decoder = dec
        seq.pattern_set = ps
        seq.patterns = ps.patterns()
        seq.dtype = image.dtype
        return None

    def _check(self, seq, meta, image):
        """(cause, problem) when a frame does not belong to its sequence, else None."""
        m0 = seq.meta0
        i = meta.index
        if image is None:
            return 'image', f'frame {i} has no image'
        if seq.decoder is None:
            return 'image', f'frame {i}: the image is not a 2-D mono8 / mono16 array'
        if getattr(image, 'ndim', 0) != 2 or image.shape != (seq.decoder.height,
                                                             seq.decoder.width):
            return 'image', (f'frame {i} has shape {getattr(image, "shape", None)}, expected '
                             f'({seq.decoder.height}, {seq.decoder.width})')
        if image.dtype not in (np.uint8, np.uint16):
            return 'image', f'frame {i} must be a uint8 or uint16 image, got {image.dtype}'
        if image.dtype != seq.dtype:
            return 'image', f'frame {i} is {image.dtype} but the sequence started as {seq.dtype}'
        if meta.count != m0.count:
            return 'metadata', (f'frame {i} says the sequence has {meta.count} frames, '
                                f'frame 0 said {m0.count}')
        if (tuple(meta.group_periods_px) != tuple(m0.group_periods_px)
                or tuple(meta.group_steps) != tuple(m0.group_steps)
                or (meta.width_px, meta.height_px) != (m0.width_px, m0.height_px)):
            return 'metadata', f'frame {i} carries a different pattern set from frame 0'
        if (meta.exposure_index, meta.exposure_count) != (m0.exposure_index,
                                                          m0.exposure_count) \
                or meta.exposure_time != m0.exposure_time:
            return 'metadata', (f'frame {i} is exposure {meta.exposure_index} of '
                                f'{meta.exposure_count} ({meta.exposure_time} s), frame 0 was '
                                f'{m0.exposure_index} of {m0.exposure_count} '
                                f'({m0.exposure_time} s)')
        if meta.frame_id != m0.frame_id:
            return 'metadata', (f'frame {i} has frame_id {meta.frame_id!r}, frame 0 had '
                                f'{m0.frame_id!r}')
        if 0 <= i < len(seq.patterns):
            p = seq.patterns[i]
            if (meta.group, meta.steps, meta.step) != (p.group, p.steps, p.step) or \
                    not math.isclose(meta.period_px, p.period_px, rel_tol=1e-9):
                return 'metadata', (
                    f'frame {i} shows pattern group {meta.group} step {meta.step}/'
                    f'{meta.steps} (period {meta.period_px} px) where the set has group '
                    f'{p.group} step {p.step}/{p.steps} (period {p.period_px} px)')
        return None


class CaptureAssembler:
    """Group the decoded sequences of HDR captures and fuse each into one map.

    `feed(events)` takes `SequenceAssembler` events and returns the events to publish:
    a single-exposure map passes through unchanged; the maps of an HDR capture (exposure
    0 .. n-1 in consecutive sequences, one frame_id and image size) are held until the
    last and come out as one 'map' event whose result is their fusion
    (`slvs_phase.hdr.fused_result`; stamp, sequence id and timing of the last exposure;
    modulation in DN of the last exposure when the frames carry their exposure times).
    A dropped member, a member missing or out of place, or a capture left unfinished
    by the next one drops the capture with a 'dropped' event of cause 'hdr' (the dropped
    member's own event says why it broke); later members of a broken capture are
    'ignored'.

    Parameters
    ----------
    clock : callable, optional
        Monotonic time in s, for `expire` and the fusion time.
    """

    def __init__(self, clock=time.perf_counter):
        self._clock = clock
        self._members = []
        self._last_time = None
        self.dropped = 0

    @property
    def in_progress(self):
        """(first sequence id, exposures decoded, exposures) of the capture held, or None."""
        m = self._members
        return (m[0].sequence_id, len(m), m[0].exposure_count) if m else None

    def feed(self, events):
        """The events to publish for `events` (list of SequenceEvent)."""
        out = []
        for ev in events:
            self._last_time = self._clock()
            if ev.kind == 'map':
                out.extend(self._map(ev))
            elif ev.kind == 'dropped' and self._members:
                out.append(ev)
                out.append(self._drop(f'sequence {ev.sequence_id} of it was dropped'))
            else:
                out.append(ev)
        if events:
            self._last_time = self._clock()     # idle from when the fusion was done
        return out

    def expire(self, timeout_s):
        """Drop a capture held longer than `timeout_s` s without a new map (events list)."""
        if not self._members or self._last_time is None:
            return []
        idle = self._clock() - self._last_time
        if idle <= timeout_s:
            return []
        return [self._drop(f'no further exposure for {idle:.1f} s')]

    def _drop(self, why):
        m = self._members
        self._members = []
        self.dropped += 1
        first, last = m[0], m[-1]
        return SequenceEvent(
            'dropped', first.sequence_id,
            f'HDR capture of sequences {first.sequence_id}..{last.sequence_id} dropped '
            f'({len(m)} of {first.exposure_count} exposures decoded): {why}',
            cause='hdr', stamp_ns=first.stamp_ns, frame_id=first.frame_id)

    def _map(self, ev):
        out = []
        n, k = int(ev.exposure_count), int(ev.exposure_index)
        m = self._members
        if m:
            last = m[-1]
            if (n == last.exposure_count and k == len(m)
                    and ev.sequence_id == (last.sequence_id + 1) % (1 << 32)
                    and ev.frame_id == last.frame_id
                    and ev.result.up.shape == last.result.up.shape):
                m.append(ev)
            else:
                out.append(self._drop(f'sequence {ev.sequence_id} (exposure {k + 1} of {n}) '
                                      f'does not continue it'))
                m = None
        if not m:
            if n <= 1:
                return out + [ev]
            if k != 0:
                return out + [SequenceEvent(
                    'ignored', ev.sequence_id, f'sequence {ev.sequence_id} (exposure {k + 1} '
                    f'of {n}) ignored: the earlier exposures of its capture are missing')]
            self._members = m = [ev]
        if len(m) < n:
            return out
        t0 = self._clock()
        times = [e.exposure_time for e in m]
        # B' in DN of the last exposure when every exposure is known
        scales = [ev.exposure_time / t for t in times] if min(times) > 0 else None
        result, fused = fused_result([e.result for e in m], scales)
        self._members = []
        out.append(SequenceEvent(
            'map', ev.sequence_id, result=result, stamp_ns=ev.stamp_ns, frame_id=ev.frame_id,
            finish_time=ev.finish_time + (self._clock() - t0), frame_time=ev.frame_time,
            pattern_set=ev.pattern_set, exposure_time=ev.exposure_time, exposure_index=k,
            exposure_count=n, exposure_pixels=tuple(fused.counts)))
        return out
