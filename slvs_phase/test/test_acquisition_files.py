"""Files backend: recordings written and replayed bit-exact; malformed recordings refused."""

import os

import numpy as np
import pytest
from slvs_phase.acquisition.base import DeviceError, Frame
from slvs_phase.acquisition.files_backend import (
    FilesSource, pattern_set_from_dict, pattern_set_to_dict, read_manifest, write_recording)
from slvs_phase.acquisition.sequencer import AbortReason, Sequencer, SequencerConfig
from slvs_phase.acquisition.sim_backend import SimRig
from slvs_phase.patterns import dual_frequency, triple_frequency
import yaml


def load_yaml(path):
    with open(path) as f:
        return yaml.safe_load(f)


def save_yaml(path, data):
    with open(path, 'w') as f:
        yaml.safe_dump(data, f)


def recorded(pset, rng, dtype, n_seq=2, shape=(12, 20)):
    hi = np.iinfo(dtype).max
    return [[(p, Frame(rng.integers(0, hi, shape, endpoint=True, dtype=dtype),
                       10**18 + 10**6 * (100 * s + p.index)))
             for p in pset.patterns()] for s in range(n_seq)]


@pytest.mark.parametrize('dtype, fmt', [(np.uint8, 'png'), (np.uint16, 'png'),
                                        (np.uint16, 'npy')])
def test_replay_is_bit_exact_with_recorded_stamps(tmp_path, dtype, fmt):
    pset = triple_frequency(steps=(3, 3, 4), fringes=(2, 6), width=48, height=10)
    seqs = recorded(pset, np.random.default_rng(1), dtype)
    write_recording(str(tmp_path), pset, seqs, fmt)
    src = FilesSource(str(tmp_path), loop=True)
    src.open()
    assert src.pattern_set == pset
    seq = Sequencer(src, src, src.pattern_set, SequencerConfig())
    for rep in range(3):  # two recorded sequences, looped
        res = seq.run(rep + 1)
        assert res.success
        want = seqs[rep % 2]
        for got, (pattern, frame) in zip(res.frames, want):
            assert got.pattern == pattern
            assert got.frame.image.dtype == dtype
            np.testing.assert_array_equal(got.frame.image, frame.image)
            assert got.frame.stamp_ns == frame.stamp_ns and got.frame.clock == 'recorded'


def test_frames_may_be_listed_in_any_order_and_stamps_can_be_now(tmp_path):
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    seqs = recorded(pset, np.random.default_rng(2), np.uint8, n_seq=1)
    path = write_recording(str(tmp_path), pset, seqs)
    m = load_yaml(path)
    m['sequences'][0]['frames'].reverse()
    save_yaml(path, m)
    src = FilesSource(str(tmp_path), loop=False, stamps='now', now_ns=lambda: 42)
    src.open()
    res = Sequencer(src, src, pset).run(1)
    assert res.success and all(f.frame.stamp_ns == 42 for f in res.frames)
    for got, (_, frame) in zip(res.frames, seqs[0]):
        np.testing.assert_array_equal(got.frame.image, frame.image)
    res = Sequencer(src, src, pset).run(2)
    assert res.reason is AbortReason.DEVICE and 'exhausted' in res.message


def test_pattern_set_dict_round_trip():
    pset = triple_frequency()
    assert pattern_set_from_dict(pattern_set_to_dict(pset)) == pset
    with pytest.raises(ValueError, match='groups'):
        pattern_set_from_dict({'groups': 3})
    with pytest.raises(ValueError, match='period_px and steps'):
        pattern_set_from_dict({'groups': [{'steps': 3}]})


def _break(tmp_path, edit):
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    path = write_recording(str(tmp_path), pset,
                           recorded(pset, np.random.default_rng(3), np.uint8, n_seq=1))
    m = load_yaml(path)
    edit(m, tmp_path)
    save_yaml(path, m)


@pytest.mark.parametrize('edit, match', [
    (lambda m, d: m.update(format='other'), 'not an SLVS fringe recording'),
    (lambda m, d: m.update(version=9), 'version 9'),
    (lambda m, d: m['sequences'][0]['frames'].pop(),
     r'lacks the frames of group/step \[\(1, 2\)\]'),
    (lambda m, d: m['sequences'][0]['frames'].append(dict(m['sequences'][0]['frames'][0])),
     'twice'),
    (lambda m, d: m['sequences'][0]['frames'][0].update(group=5), 'does not have'),
    (lambda m, d: os.unlink(os.path.join(d, m['sequences'][0]['frames'][1]['file'])),
     'is missing'),
    (lambda m, d: m.update(sequences=[]), 'non-empty list of sequences'),
])
def test_malformed_recordings_are_refused_with_the_reason(tmp_path, edit, match):
    _break(tmp_path, edit)
    with pytest.raises(ValueError, match=match):
        read_manifest(str(tmp_path))
    src = FilesSource(str(tmp_path))
    with pytest.raises(DeviceError, match=match):
        src.open()


def test_missing_folder_and_unreadable_frame(tmp_path):
    with pytest.raises(DeviceError, match='has no manifest.yaml'):
        FilesSource(str(tmp_path / 'nowhere')).open()
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    seqs = recorded(pset, np.random.default_rng(4), np.uint8, n_seq=1)
    write_recording(str(tmp_path), pset, seqs)
    (tmp_path / 'seq0000' / 'frame_002.png').write_bytes(b'not a png')
    src = FilesSource(str(tmp_path))
    src.open()
    res = Sequencer(src, src, pset).run(1)
    assert res.reason is AbortReason.DEVICE and 'frame_002.png' in res.message
    with pytest.raises(ValueError, match='stamps'):
        FilesSource(str(tmp_path), stamps='later')


# -- sim backend, with the node's publisher replaced by a responder --------------------

def test_sim_rig_matches_answers_by_stamp_and_drops_stale_ones():
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    sent = []

    def responder(stamp, sequence_id, index, count, pattern, ps):
        sent.append((stamp, sequence_id, index, count))
        rig.on_image(stamp - 1, np.zeros((4, 16), np.uint8))  # stale answer: dropped
        if index != 2 or sum(s[2] == 2 for s in sent) > 1:  # frame 2 lost once
            rig.on_image(stamp, np.full((4, 16), index, np.uint8))

    rig = SimRig(responder, lambda: 5)  # a clock that stands still still gives unique stamps
    rig.open(pset)
    res = Sequencer(rig, rig, pset, SequencerConfig(frame_timeout_s=0.05, max_retries=1)).run(9)
    assert res.success and res.frames[2].attempts == 2
    assert [f.frame.image[0, 0] for f in res.frames] == list(range(pset.count))
    stamps = [s[0] for s in sent]
    assert stamps == sorted(set(stamps)) and len(stamps) == pset.count + 1
    assert all(s[1] == 9 and s[3] == pset.count for s in sent)
    answered = [s[0] for i, s in enumerate(sent) if i != 2]  # request 2 went unanswered
    assert [f.frame.stamp_ns for f in res.frames] == answered
    assert rig.dropped == len(sent)


def test_sim_rig_in_sequence_mode_requests_the_sequence_at_once():
    """sequence=True: every pattern requested at the first show, answers taken as they come.

    The answers arrive late and out of order (all after the whole sequence was requested),
    one frame is lost once (its retry is requested on its own), a stale answer is dropped;
    every frame is its own pattern's image with its request's stamp.
    """
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    sent, shown = [], []

    def responder(stamp, sequence_id, index, count, pattern, ps):
        sent.append((stamp, sequence_id, index, count, len(shown)))

    rig = SimRig(responder, lambda: 5, sequence=True)
    rig.open(pset)
    real_show = rig.show

    def show(pattern):
        shown.append(pattern.index)
        real_show(pattern)
        if len(shown) == 1:          # the camera answers once everything was requested
            for st, _, index, _, _ in reversed(sent):
                rig.on_image(st - 10**6, np.zeros((4, 16), np.uint8))   # stale: dropped
                if index != 2:
                    rig.on_image(st, np.full((4, 16), index, np.uint8))
        elif shown.count(2) == 2 and pattern.index == 2:     # the lost frame's retry
            st = sent[-1][0]
            rig.on_image(st, np.full((4, 16), 2, np.uint8))
    rig.show = show
    res = Sequencer(rig, rig, pset, SequencerConfig(frame_timeout_s=0.05, max_retries=1)).run(9)
    assert res.success, res.message
    assert [f.frame.image[0, 0] for f in res.frames] == list(range(pset.count))
    assert res.frames[2].attempts == 2
    # the first show requested all count patterns, the retry one more
    assert [s[4] for s in sent] == [1] * pset.count + [sent[-1][4]]
    assert [s[2] for s in sent[:pset.count]] == list(range(pset.count))
    assert sent[-1][2] == 2 and len(sent) == pset.count + 1
    by_index = {s[2]: s[0] for s in sent}          # the last request of each pattern
    assert [f.frame.stamp_ns for f in res.frames] == [by_index[i] for i in range(pset.count)]
    assert rig.dropped == pset.count
    # a new sequence requests everything again; a changed exposure forgets what was ahead
    n = len(sent)
    rig.begin(10, pset.count)
    rig.show(pset.patterns()[0])
    assert len(sent) == n + pset.count
    rig.set_exposure(0.002)
    rig.show(pset.patterns()[1])
    assert len(sent) == n + 2 * pset.count - 1


def test_sim_rig_reports_decode_errors_and_silence():
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    rig = SimRig(lambda stamp, *a: rig.on_image(stamp, error='encoding rgb8 is not accepted'),
                 lambda: 1)
    rig.open(pset)
    res = Sequencer(rig, rig, pset, SequencerConfig(frame_timeout_s=0.05, max_retries=1)).run(1)
    assert res.reason is AbortReason.BAD_FRAME and 'rgb8' in res.message
    rig = SimRig(lambda *a: None, lambda: 1)
    rig.open(pset)
    res = Sequencer(rig, rig, pset, SequencerConfig(frame_timeout_s=0.02, max_retries=2)).run(1)
    assert res.reason is AbortReason.TIMEOUT and 'camera/image_raw' in res.message
