"""SequenceAssembler: sequence ids, ordering, metadata, limits and stamps, without ROS."""

import time

import numpy as np
import pytest

from slvs_phase import decode as D
from slvs_phase import patterns as P
from slvs_phase.decode_sequence import (
    CAUSES, FrameMeta, newer, SequenceAssembler, SequenceLimits)

PS = P.dual_frequency(steps=3)
H, W = 6, 8


def frames():
    up = np.broadcast_to(np.linspace(10.0, 900.0, W), (H, W))
    return P.render_frames(PS, up, 120.0, 90.0, dtype=np.uint8)


def meta(sid, index, **over):
    p = PS.patterns()[min(index, PS.count - 1)]
    m = {'sequence_id': sid, 'index': index, 'count': PS.count, 'group': p.group,
         'period_px': p.period_px, 'steps': p.steps, 'step': p.step, 'width_px': PS.width,
         'height_px': PS.height,
         'group_periods_px': tuple(g.period_px for g in PS.groups),
         'group_steps': tuple(g.steps for g in PS.groups), 'stamp_nanosec': 1000 * index,
         'frame_id': 'cam'}
    m.update(over)
    return FrameMeta(**m)


def feed(asm, sid, indices, f=None):
    f = frames() if f is None else f
    events = []
    for i in indices:
        events += asm.add(meta(sid, i), f[min(i, PS.count - 1)])
    return events


def test_serial_number_order():
    assert newer(5, 4) and not newer(4, 5) and not newer(4, 4)
    assert newer(0, 2**32 - 1) and newer(3, 2**32 - 2)
    assert not newer(2**32 - 1, 0)


@pytest.mark.parametrize('backend', ['numpy'] + (['numba'] if D.kernels_available() else []))
def test_one_good_sequence_one_map(backend):
    asm = SequenceAssembler(D.DecoderParams(backend=backend))
    ev = feed(asm, 7, range(PS.count))
    assert [e.kind for e in ev] == ['map']
    assert ev[0].stamp_ns == 1000 * (PS.count - 1) and ev[0].frame_id == 'cam'
    ref = D.decode(frames(), PS, D.DecoderParams(backend=backend))
    np.testing.assert_allclose(ev[0].result.up, ref.up, atol=2e-4)
    assert asm.in_progress is None
    # a repeated frame after completion is ignored, not decoded again
    assert [e.kind for e in feed(asm, 7, [5])] == ['ignored']


def test_wraparound_and_driver_restart():
    asm = SequenceAssembler()
    assert [e.kind for e in feed(asm, 2**32 - 1, range(PS.count))] == ['map']
    assert [e.kind for e in feed(asm, 0, range(PS.count))] == ['map']       # newer after wrap
    assert [e.kind for e in feed(asm, 100, range(PS.count))] == ['map']
    # the driver restarts at a smaller id: with nothing in progress, index 0 starts it
    assert [e.kind for e in feed(asm, 1, range(PS.count))] == ['map']
    # ... but a late frame (index > 0) of an older sequence is ignored
    assert [e.kind for e in feed(asm, 0, [4])] == ['ignored']
    assert feed(asm, 2, range(3)) == []
    ev = feed(asm, 12345, [0])
    assert [e.kind for e in ev] == ['dropped'] and 'sequence 12345 began' in ev[0].reason
    assert [e.kind for e in feed(asm, 12345, range(1, PS.count))] == ['map']


def test_older_frames_never_enter_a_newer_sequence():
    asm = SequenceAssembler()
    garbage = np.random.default_rng(0).integers(0, 256, (PS.count, H, W)).astype(np.uint8)
    ev = feed(asm, 10, range(3))
    ev += feed(asm, 9, range(PS.count), garbage)
    ev += feed(asm, 10, range(3, PS.count))
    kinds = [e.kind for e in ev]
    assert kinds.count('ignored') == PS.count and kinds[-1] == 'map'
    ref = D.decode(frames(), PS)
    np.testing.assert_allclose(ev[-1].result.up, ref.up, atol=2e-4)


@pytest.mark.parametrize('over,words', [
    ({'count': 5}, 'count 5'),
    ({'group_steps': (3, 2)}, 'pattern metadata is invalid'),
    ({'group_periods_px': (100.0, 57.0)}, 'pattern metadata is invalid'),
])
def test_bad_metadata_on_the_first_frame(over, words):
    asm = SequenceAssembler()
    ev = asm.add(meta(1, 0, **over), frames()[0])
    assert ev[0].kind == 'dropped' and words in ev[0].reason
    assert [e.kind for e in feed(asm, 1, range(1, PS.count))] == ['ignored'] * (PS.count - 1)
    assert [e.kind for e in feed(asm, 2, range(PS.count))] == ['map']


@pytest.mark.parametrize('over,words', [
    ({'step': 0}, 'where the set has group 0 step 2/3'),
    ({'period_px': 57.0}, 'period'),
    ({'frame_id': 'other'}, 'frame_id'),
    ({'group_steps': (3, 4)}, 'different pattern set'),
])
def test_bad_metadata_mid_sequence(over, words):
    asm = SequenceAssembler()
    f = frames()
    ev = feed(asm, 1, range(2)) + asm.add(meta(1, 2, **over), f[2])
    assert [e.kind for e in ev] == ['dropped'] and words in ev[0].reason


def test_unreadable_image_and_timeout():
    clock = [0.0]
    asm = SequenceAssembler(clock=lambda: clock[0])
    ev = feed(asm, 1, range(2)) + asm.add(meta(1, 2), None, "encoding 'rgb8' is not accepted")
    assert ev[0].kind == 'dropped' and 'frame 2: encoding' in ev[0].reason
    feed(asm, 2, range(3))
    clock[0] = 0.5
    assert asm.expire(1.0) == []
    clock[0] = 2.0
    ev = asm.expire(1.0)
    assert ev[0].kind == 'dropped' and 'no frame for 2.0 s after frame 2' in ev[0].reason
    assert asm.expire(1.0) == []


def test_a_slow_frame_is_not_a_gap():
    """The idle time of expire() starts when add() returns, not when it was called."""
    clock = [0.0]
    asm = SequenceAssembler(clock=lambda: clock[0])
    f = frames()
    real_add = asm._add

    def slow_add(*a):
        clock[0] += 1.5              # e.g. the first decode of a size loading its kernels
        return real_add(*a)
    asm._add = slow_add
    assert asm.add(meta(1, 0), f[0]) == []
    assert asm.expire(1.0) == []     # 1.5 s inside add, 0 s since
    clock[0] += 1.2
    ev = asm.expire(1.0)
    assert ev[0].kind == 'dropped' and 'no frame for 1.2 s after frame 0' in ev[0].reason


class Counting:
    """Wraps a callable and counts its calls (to show that no work was done)."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.fn(*args, **kwargs)


OVERSIZED = {
    'steps': {'count': 65538, 'group_steps': (3, 65535)},
    'frames': {'count': 65535},
    'groups': {'group_steps': (3,) * 1000, 'group_periods_px': (912.0,) * 1000},
    'projector': {'width_px': 2**31},
    'frame steps': {'steps': 65535},
}


@pytest.mark.parametrize('kind', list(OVERSIZED))
def test_oversized_claims_are_refused_before_any_work(kind, monkeypatch):
    from slvs_phase import decode_sequence as DS
    built = Counting(DS.from_metadata)
    decoders = Counting(DS.StreamingDecoder)
    monkeypatch.setattr(DS, 'from_metadata', built)
    monkeypatch.setattr(DS, 'StreamingDecoder', decoders)
    asm = SequenceAssembler()
    f0 = frames()[0]
    # 60 frames 0 of new sequences, each claiming too much (the fuzzer's flood)
    events = []
    for sid in range(100, 160):
        events += asm.add(meta(sid, 0, **OVERSIZED[kind]), f0)
    assert [e.kind for e in events] == ['dropped'] * 60
    assert all(e.cause == 'limits' and 'at most' in e.reason for e in events), events[0]
    assert built.calls == 0 and decoders.calls == 0
    assert asm.drop_counts['limits'] == 60
    # the next valid sequence is decoded as usual
    assert [e.kind for e in feed(asm, 160, range(PS.count))] == ['map']


def test_a_flood_of_oversized_claims_costs_little_time():
    asm = SequenceAssembler()
    f0 = frames()[0]
    bad = [meta(sid, 0, count=65538, group_steps=(3, 65535)) for sid in range(1, 61)]
    t0 = time.perf_counter()
    for m in bad:
        asm.add(m, f0)
    spent = time.perf_counter() - t0
    # before the bounds, each such frame built a 65538-frame layout (0.27-0.46 s)
    assert spent < 0.5, f'{spent:.3f} s for 60 oversized frames'
    assert [e.kind for e in feed(asm, 61, range(PS.count))] == ['map']


def test_oversized_images_are_refused_before_a_decoder_is_made():
    asm = SequenceAssembler(limits=SequenceLimits(max_image_pixels=H * W - 1))
    ev = asm.add(meta(1, 0), frames()[0])
    assert ev[0].cause == 'limits' and f'{W} x {H} image' in ev[0].reason
    wide = np.broadcast_to(np.zeros(1, np.uint8), (1, 20000))     # no memory behind it
    ev = SequenceAssembler().add(meta(2, 0), wide)
    assert ev[0].kind == 'dropped' and ev[0].cause == 'limits'


NOW_NS = 1_700_000_000 * 10**9

BAD_STAMPS = {
    'negative sec': ((-1, 0), 'stamp sec -1 is outside'),
    'nanosec 1e9': ((5, 10**9), 'stamp nanosec 1000000000 is outside'),
    'nanosec overflow': ((2**31 - 1, 2**32 - 1), 'stamp nanosec 4294967295 is outside'),
    'sec beyond int32': ((2**31, 0), 'outside 0 .. 2147483647'),
    'far future': ((NOW_NS // 10**9 + 3600, 0), '3.6e+03 s ahead of the clock'),
}


@pytest.mark.parametrize('where', ['first frame', 'mid-sequence', 'last frame'])
@pytest.mark.parametrize('kind', list(BAD_STAMPS))
def test_invalid_stamps_drop_the_sequence(kind, where):
    (sec, nanosec), words = BAD_STAMPS[kind]
    asm = SequenceAssembler(stamp_clock=lambda: NOW_NS)
    i_bad = {'first frame': 0, 'mid-sequence': 2, 'last frame': PS.count - 1}[where]
    f = frames()
    events = []
    for i in range(PS.count):
        m = meta(5, i, stamp_sec=sec, stamp_nanosec=nanosec) if i == i_bad else meta(5, i)
        events += asm.add(m, f[i])
    assert events[0].kind == 'dropped' and events[0].cause == 'stamp'
    assert words in events[0].reason and f'frame {i_bad}' in events[0].reason
    assert 'map' not in [e.kind for e in events]
    assert all(0 <= e.stamp_ns < 2**31 * 10**9 for e in events)
    assert asm.drop_counts['stamp'] == 1
    ev = feed(asm, 6, range(PS.count))
    assert [e.kind for e in ev] == ['map'] and ev[0].stamp_ns == 1000 * (PS.count - 1)


def test_the_largest_valid_stamp_comes_out_unwrapped():
    last = (2**31 - 1) * 10**9 + 999_999_999
    asm = SequenceAssembler(stamp_clock=lambda: last)
    f = frames()
    events = []
    for i in range(PS.count):
        events += asm.add(meta(8, i, stamp_sec=2**31 - 1, stamp_nanosec=999_999_999), f[i])
    assert [e.kind for e in events] == ['map'] and events[0].stamp_ns == last
    assert divmod(events[0].stamp_ns, 10**9) == (2**31 - 1, 999_999_999)


def test_a_stopped_stamp_clock_skips_the_future_check():
    # a ROS clock on simulated time reads 0 until /clock is received
    asm = SequenceAssembler(stamp_clock=lambda: 0)
    ev = feed(asm, 1, range(PS.count))
    assert [e.kind for e in ev] == ['map']


def test_drops_are_counted_per_cause():
    clock = [0.0]
    asm = SequenceAssembler(clock=lambda: clock[0])
    f = frames()
    feed(asm, 1, range(2))
    feed(asm, 2, [0])                                              # superseded
    asm.add(meta(2, 1), None, 'truncated')                         # image
    asm.add(meta(3, 0, count=PS.count + 1), f[0])                  # metadata
    feed(asm, 4, [0, 2])                                           # order
    asm.add(meta(5, 0, count=10**6), f[0])                         # limits
    asm.add(meta(6, 0, stamp_sec=-5), f[0])                        # stamp
    feed(asm, 7, [0])
    clock[0] = 10.0
    asm.expire(1.0)                                                # timeout
    assert asm.drop_counts == dict.fromkeys(CAUSES, 1)


def test_limits_are_validated():
    with pytest.raises(ValueError, match='max_steps'):
        SequenceLimits(max_steps=0)
    with pytest.raises(ValueError, match='max_future_s'):
        SequenceLimits(max_future_s=float('nan'))
    with pytest.raises(TypeError, match='SequenceLimits'):
        SequenceAssembler(limits={'max_steps': 3})
