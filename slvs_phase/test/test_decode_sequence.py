"""SequenceAssembler: sequence ids, ordering and metadata checks without ROS."""

import numpy as np
import pytest

from slvs_phase import decode as D
from slvs_phase import patterns as P
from slvs_phase.decode_sequence import FrameMeta, newer, SequenceAssembler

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
         'group_steps': tuple(g.steps for g in PS.groups), 'stamp_ns': 1000 * index,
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
