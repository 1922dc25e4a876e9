"""The capture sequencer and worker without ROS: order, settling, timeouts, retries, aborts."""

import threading
import time

import numpy as np
import pytest

from slvs_phase.acquisition.base import (
    DeviceError, Frame, FrameSource, FrameTimeout, Projector)
from slvs_phase.acquisition.sequencer import (
    AbortReason, Sequencer, SequencerConfig, State)
from slvs_phase.acquisition.worker import CaptureWorker, Settings
from slvs_phase.patterns import dual_frequency


PSET = dual_frequency(steps=4, fringes=8, width=64, height=8)


class FakeRig(Projector, FrameSource):
    """Renders the shown pattern's row as the frame.

    `faults` maps (index, attempt) to an exception or a replacement image.
    """

    def __init__(self, faults=None, shape=(6, 64)):
        self.faults = dict(faults or {})
        self.shape = shape
        self.log = []
        self.shown = None
        self.attempt = {}
        self.closed = 0
        self.opened = 0

    def open(self, pattern_set=None):  # noqa: A003 (the backend interface)
        self.opened += 1

    def begin(self, sequence_id, count):
        self.log.append(('begin', sequence_id, count))

    def show(self, pattern):
        self.shown = pattern
        self.attempt[pattern.index] = self.attempt.get(pattern.index, 0) + 1
        self.log.append(('show', pattern.index, time.monotonic()))

    def trigger(self):
        self.log.append(('trigger', self.shown.index, time.monotonic()))

    def grab(self, timeout):
        key = (self.shown.index, self.attempt[self.shown.index])
        fault = self.faults.get(key)
        if isinstance(fault, Exception):
            raise fault
        if fault is not None:
            return Frame(fault, 7)
        row = PSET.image(self.shown)[0]
        return Frame(np.broadcast_to(row, self.shape).copy(), 1000 + self.shown.index)

    def close(self):
        self.closed += 1


def run(rig, **cfg):
    seq = Sequencer(rig, rig, PSET, SequencerConfig(**cfg))
    return seq, seq.run(5)


def test_complete_sequence_in_projection_order_with_the_patterns_images():
    rig = FakeRig()
    seq, res = run(rig, frame_timeout_s=0.1)
    assert res.success and res.reason is None and res.message == ''
    assert seq.state is State.DONE
    assert [f.pattern.index for f in res.frames] == list(range(PSET.count))
    assert rig.log[0] == ('begin', 5, PSET.count)
    for f in res.frames:
        np.testing.assert_array_equal(f.frame.image[0], PSET.image(f.pattern)[0])
        assert f.frame.stamp_ns == 1000 + f.pattern.index and f.attempts == 1
    kinds = [e[0] for e in rig.log[1:]]
    assert kinds == ['show', 'trigger'] * PSET.count


def test_settling_delay_separates_show_and_trigger():
    rig = FakeRig()
    _, res = run(rig, settle_s=0.02)
    assert res.success
    for f in res.frames:
        assert f.triggered_at - f.shown_at >= 0.02 - 1e-4


def test_timeout_is_retried_then_succeeds():
    rig = FakeRig({(2, 1): FrameTimeout('no frame'), (2, 2): FrameTimeout('no frame')})
    _, res = run(rig, max_retries=2)
    assert res.success and res.retries == 2
    assert res.frames[2].attempts == 3 and rig.attempt[2] == 3


def test_timeout_beyond_the_retries_aborts_naming_the_frame():
    rig = FakeRig({(3, a): FrameTimeout('no frame within 0.1 s') for a in (1, 2, 3)})
    seq, res = run(rig, max_retries=2)
    assert not res.success and res.reason is AbortReason.TIMEOUT
    assert seq.state is State.ABORTED
    assert 'frame 4 of 8 (group 0, step 3)' in res.message
    assert 'after 3 attempts' in res.message
    assert len(res.frames) == 3


def test_wrong_frame_size_aborts_with_the_sizes():
    bad = np.zeros((5, 60), np.uint8)
    rig = FakeRig({(0, a): bad for a in (1, 2)})
    _, res = run(rig, max_retries=1, frame_shape=(6, 64))
    assert res.reason is AbortReason.BAD_FRAME
    assert '60 x 5 px, expected 64 x 6 px' in res.message


def test_frame_size_must_stay_constant_without_a_configured_shape():
    rig = FakeRig({(4, 1): np.zeros((6, 32), np.uint8)})
    _, res = run(rig, max_retries=1)
    assert res.success and res.frames[4].attempts == 2
    rig = FakeRig({(1, 1): np.zeros((6, 64), np.uint16)})
    _, res = run(rig, max_retries=0)
    assert res.reason is AbortReason.BAD_FRAME and 'dtype uint16' in res.message


@pytest.mark.parametrize('image', [np.zeros((6, 64), np.float32), np.zeros((6, 64, 3), np.uint8)])
def test_non_mono_frames_are_bad(image):
    _, res = run(FakeRig({(0, 1): image}), max_retries=0)
    assert res.reason is AbortReason.BAD_FRAME and 'mono' in res.message


def test_device_error_aborts_at_once():
    rig = FakeRig({(1, 1): DeviceError('camera unplugged')})
    _, res = run(rig, max_retries=5)
    assert res.reason is AbortReason.DEVICE and 'camera unplugged' in res.message
    assert rig.attempt[1] == 1


def test_unexpected_backend_exception_becomes_a_device_abort():
    rig = FakeRig({(0, 1): KeyError('oops')})
    _, res = run(rig)
    assert res.reason is AbortReason.DEVICE and 'KeyError' in res.message


def test_deadline_and_cancel():
    rig = FakeRig()
    seq = Sequencer(rig, rig, PSET, SequencerConfig(settle_s=0.05))
    res = seq.run(1, deadline_s=0.12)
    assert res.reason is AbortReason.DEADLINE and 'deadline' in res.message
    cancel = threading.Event()
    cancel.set()
    res = seq.run(2, cancel=cancel)
    assert res.reason is AbortReason.CANCELLED
    with pytest.raises(ValueError, match='deadline'):
        seq.run(3, deadline_s=0.0)


@pytest.mark.parametrize('kwargs, match', [
    ({'settle_s': -1.0}, 'settle_s'), ({'frame_timeout_s': 0.0}, 'frame_timeout_s'),
    ({'max_retries': -1}, 'max_retries'), ({'max_retries': 1.5}, 'max_retries'),
    ({'frame_shape': (0, 3)}, 'frame_shape'), ({'settle_s': float('nan')}, 'settle_s')])
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SequencerConfig(**kwargs)


# -- worker ----------------------------------------------------------------------------

def make_worker(rig_factory, **kw):
    published = []
    settings = Settings(PSET, SequencerConfig(frame_timeout_s=0.1, max_retries=0))
    w = CaptureWorker(rig_factory, lambda: settings,
                      lambda res, ps: published.append((res.sequence_id, ps)), **kw)
    w.start()
    return w, published


def test_worker_serves_requests_with_increasing_ids_and_publishes_only_complete():
    rigs = []

    def factory(ps):
        rig = FakeRig({(2, 1): FrameTimeout('camera silent')} if not rigs else {})
        rig.open(ps)
        rigs.append(rig)
        return rig, rig

    w, published = make_worker(factory)
    try:
        r1 = w.capture(wait_s=5)
        r2 = w.capture(wait_s=5)
        r3 = w.capture(wait_s=5)
    finally:
        assert w.stop()
    assert not r1.success and 'camera silent' in r1.message
    assert r2.success and r3.success
    assert (r1.sequence_id, r2.sequence_id, r3.sequence_id) == (1, 2, 3)
    assert [p[0] for p in published] == [2, 3]
    assert len(rigs) == 1 and rigs[0].closed == 1


def test_worker_reports_open_failure_and_recovers():
    calls = []

    def factory(ps):
        calls.append(1)
        if len(calls) == 1:
            raise DeviceError('projector window failed to open: no display')
        rig = FakeRig()
        return rig, rig

    w, published = make_worker(factory)
    try:
        r1 = w.capture(wait_s=5)
        r2 = w.capture(wait_s=5)
    finally:
        w.stop()
    assert not r1.success and 'projector window failed to open' in r1.message
    assert r2.success and len(published) == 1


def test_worker_reopens_after_device_error_and_survives_publish_failure():
    rigs = []

    def factory(ps):
        rig = FakeRig({(0, 1): DeviceError('usb gone')} if not rigs else {})
        rigs.append(rig)
        return rig, rig

    def bad_publish(res, ps):
        raise RuntimeError('publisher gone')

    settings = Settings(PSET, SequencerConfig(frame_timeout_s=0.1))
    w = CaptureWorker(factory, lambda: settings, bad_publish)
    w.start()
    try:
        r1 = w.capture(wait_s=5)
        r2 = w.capture(wait_s=5)
    finally:
        w.stop()
    assert r1.reason is AbortReason.DEVICE and rigs[0].closed == 1
    assert not r2.success and 'publishing it failed' in r2.message and len(rigs) == 2


def test_free_running_publishes_until_stopped_and_stop_fails_waiters():
    def factory(ps):
        rig = FakeRig()
        return rig, rig

    w, published = make_worker(factory, free_running=True, period_s=0.0)
    deadline = time.monotonic() + 10
    while len(published) < 3 and time.monotonic() < deadline:
        r = w.capture(wait_s=5)  # requests interleave with free-running sequences
        assert r.success
    assert w.stop()
    ids = [p[0] for p in published]
    assert len(ids) >= 3 and ids == sorted(set(ids))
    r = w.capture(wait_s=1)
    assert r.reason is AbortReason.CANCELLED


def test_stop_fails_the_request_in_flight_when_the_thread_does_not_end():
    """A grab that outlasts stop's join: the waiting caller is failed at once.

    (In the node, the capture service thread waited out the sequence bound, and the
    interpreter joined it at exit: trigger_driver did not exit on SIGINT.)
    """
    release = threading.Event()
    grabbing = threading.Event()

    class StuckRig(FakeRig):
        def grab(self, timeout):
            grabbing.set()
            release.wait(30.0)
            raise FrameTimeout('released')

    def factory(ps):
        rig = StuckRig()
        return rig, rig

    settings = Settings(PSET, SequencerConfig(frame_timeout_s=30.0, max_retries=0))
    w = CaptureWorker(factory, lambda: settings, lambda res, ps: None)
    w.start()
    out = []
    caller = threading.Thread(target=lambda: out.append(w.capture(wait_s=60.0)))
    caller.start()
    try:
        assert grabbing.wait(10.0)
        assert not w.stop(timeout_s=0.2)        # the thread is still in grab
        caller.join(5.0)
        assert not caller.is_alive(), 'the caller still waits for the request in flight'
        assert out[0].reason is AbortReason.CANCELLED and 'shutting down' in out[0].message
    finally:
        release.set()
        caller.join(5.0)
