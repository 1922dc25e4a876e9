"""trigger_driver in-process: sim, files and genicam backends, faults, parameters, free run.

The sim backend runs against a fake sim_camera; each test has a private rclpy Context.
"""

import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
import pytest
import rclpy
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from slvs_bringup.rosutil import spin_until_shutdown
from slvs_msgs.msg import FringeFrame, PatternRequest
from slvs_msgs.srv import Capture

from slvs_phase.acquisition.base import Frame
from slvs_phase.acquisition.files_backend import write_recording
from slvs_phase.nodes.trigger_driver import build_pattern_set, TriggerDriver
from slvs_phase.patterns import (calibration_sequence, calibration_sequence_from_frames,
                                 dual_frequency, Pattern)
from slvs_phase.ros.conversions import (
    array_to_image_fields, image_fields_to_array as image_to_array)

QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
# frame_timeout 10 s: on a loaded CI machine a 64 x 8 image once missed 2 s twice in a row
# (stop 21); only the silent-camera test wants a short one and sets it
SMALL = {'pattern.width': 64, 'pattern.height': 8, 'pattern.frequencies': 2,
         'pattern.steps': [3],
         'pattern.fringes': [4.0], 'timing.frame_timeout': 10.0, 'timing.max_retries': 1}
PSET = dual_frequency(steps=3, fringes=4.0, width=64, height=8)


class FakeSimCamera:
    """Answers pattern requests with the pattern's row, 6 rows high, the request's stamp."""

    def __init__(self, node):
        self.behaviour = 'ok'
        self.requests = []
        self.pub = node.create_publisher(Image, 'camera/image_raw', QOS)
        node.create_subscription(PatternRequest, 'projector/pattern', self.on_request, QOS)

    def image(self, req):
        p = req.pattern
        if p.direction != 0:
            # a calibration frame (rows, flat) from another graph of the module's DDS domain
            # (a driver being torn down): answered, never a crash in the callback
            return calibration_image(req)
        pattern = Pattern(req.index, p.group, p.period_px, p.steps, p.step)
        row = PSET.image(pattern)[0]
        return np.broadcast_to(row, (6, row.size)).copy()

    def on_request(self, req):
        self.requests.append(req)
        if self.behaviour == 'silent':
            return
        a = self.image(req)
        if self.behaviour == 'wrong_size':
            a = a[:, :50]
        f = array_to_image_fields(a)
        msg = Image(height=f['height'], width=f['width'], encoding=f['encoding'],
                    step=f['step'], data=f['data'])
        msg.header.stamp = req.header.stamp
        if self.behaviour == 'rgb':
            msg.encoding = 'rgb8'
        self.pub.publish(msg)


class Graph:
    def __init__(self, params, fake_camera=True):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=['--ros-args', '--disable-rosout-logs'])
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        self.driver = TriggerDriver(context=self.context, parameter_overrides=overrides)
        self.peer = rclpy.create_node('peer', namespace='slvs', context=self.context)
        self.camera = FakeSimCamera(self.peer) if fake_camera else None
        self.frames = []
        self.cv = threading.Condition()
        self.peer.create_subscription(FringeFrame, 'fringe/frames', self.on_frame, QOS)
        self.client = self.peer.create_client(Capture, 'capture')
        self.diagnostics = []
        self.peer.create_subscription(DiagnosticArray, 'trigger_driver/diagnostics',
                                      self.on_diag, QOS)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.executor.add_node(self.driver)
        self.executor.add_node(self.peer)
        self.thread = threading.Thread(target=spin_until_shutdown,
                                       args=(self.executor, self.context), daemon=True)
        self.thread.start()
        assert self.client.wait_for_service(timeout_sec=10)

    def on_frame(self, msg):
        with self.cv:
            self.frames.append(msg)
            self.cv.notify_all()

    def on_diag(self, msg):
        with self.cv:
            self.diagnostics.append(msg)
            self.cv.notify_all()

    def wait_frames(self, n, timeout=10):
        with self.cv:
            assert self.cv.wait_for(lambda: len(self.frames) >= n, timeout), \
                f'{len(self.frames)} of {n} frames'
            return list(self.frames)

    def capture(self, timeout=0.0, wait=30, kind=Capture.Request.KIND_FRINGE):
        fut = self.client.call_async(Capture.Request(timeout=timeout, kind=kind))
        done = threading.Event()
        fut.add_done_callback(lambda _: done.set())
        assert done.wait(wait), 'no capture response'
        return fut.result()

    def close(self):
        # Context first: spin() then returns before any handle it waits on is destroyed
        # (the other order raced: InvalidHandle in the spin thread).
        rclpy.try_shutdown(context=self.context)
        self.thread.join(5)
        self.executor.shutdown(timeout_sec=2)
        self.driver.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def graph_factory():
    graphs = []

    def make(params=None, **kw):
        g = Graph(dict(SMALL, **(params or {})), **kw)
        graphs.append(g)
        return g

    yield make
    for g in graphs:
        g.close()


def wait_subscribed(g):
    """Wait until requests reach the fake camera and its images reach the driver."""
    pub = g.driver._pattern_pub
    with g.cv:
        assert g.cv.wait_for(lambda: pub.get_subscription_count() > 0 and (
            g.camera is None or g.camera.pub.get_subscription_count() > 0), 10)


def test_sim_capture_publishes_the_sequence_with_metadata(graph_factory):
    g = graph_factory()
    wait_subscribed(g)
    r1 = g.capture()
    assert r1.success, r1.message
    assert r1.frames == PSET.count and r1.message == ''
    frames = g.wait_frames(PSET.count)
    assert [f.index for f in frames] == list(range(PSET.count))
    # a frame that timed out under load is requested again (a retry): match by stamp
    reqs = {(r.header.stamp.sec, r.header.stamp.nanosec): r for r in g.camera.requests}
    for f, p in zip(frames, PSET.patterns()):
        req = reqs[(f.header.stamp.sec, f.header.stamp.nanosec)]
        assert f.sequence_id == r1.sequence_id and f.count == PSET.count
        assert (f.pattern.group, f.pattern.step, f.pattern.steps) == (p.group, p.step, p.steps)
        assert f.pattern.period_px == p.period_px and f.pattern.width_px == 64
        assert f.pattern.phase_shift == pytest.approx(p.phase_shift)
        assert list(f.group_periods_px) == [64.0, 16.0] and list(f.group_steps) == [3, 3]
        assert f.header.stamp == req.header.stamp == f.image.header.stamp
        assert f.header.frame_id == 'camera_optical_frame' and f.image.encoding == 'mono8'
        img = image_to_array(f.image.height, f.image.width, f.image.encoding,
                             f.image.is_bigendian, f.image.step, f.image.data)
        np.testing.assert_array_equal(img[0], PSET.image(p)[0])
        assert req.sequence_id == r1.sequence_id and req.count == PSET.count
    r2 = g.capture()
    assert r2.success and r2.sequence_id == r1.sequence_id + 1
    assert len(g.wait_frames(2 * PSET.count)) == 2 * PSET.count


CALIBRATION = {'calibration.steps': 3, 'calibration.fringes': 4.0}
CSEQ = calibration_sequence(3, 4.0, width=64, height=8)


def calibration_image(req):
    """The fake camera for calibration requests: the projector image asked for."""
    from slvs_phase.patterns import FlatPattern
    p = req.pattern
    if p.direction == 2:
        return FlatPattern('flat', p.level).image(64, 8)
    d = 'rows' if p.direction == 1 else 'columns'
    return CSEQ.set_of(d).image(Pattern(0, p.group, p.period_px, p.steps, p.step, d))


def test_calibration_capture_projects_both_directions_and_flat_frames(graph_factory):
    g = graph_factory(CALIBRATION)
    wait_subscribed(g)
    g.camera.image = calibration_image
    r = g.capture(kind=Capture.Request.KIND_CALIBRATION)
    assert r.success, r.message
    assert r.frames == CSEQ.count == 14
    frames = g.wait_frames(CSEQ.count)
    assert [f.index for f in frames] == list(range(CSEQ.count))
    desc = []
    for f, want in zip(frames, CSEQ.patterns()):
        assert f.kind == FringeFrame.KIND_CALIBRATION and f.count == CSEQ.count
        assert f.pattern.direction == {'columns': 0, 'rows': 1, 'flat': 2}[want.direction]
        assert (f.pattern.group, f.pattern.step) == (want.group, want.step)
        assert f.pattern.level == want.level
        img = image_to_array(f.image.height, f.image.width, f.image.encoding,
                             f.image.is_bigendian, f.image.step, f.image.data)
        np.testing.assert_array_equal(img, CSEQ.image(want))
        if want.direction == 'flat':
            assert list(f.group_periods_px) == [] and list(f.group_steps) == []
        desc.append({'direction': want.direction, 'level': f.pattern.level,
                     'group': f.pattern.group, 'step': f.pattern.step,
                     'group_periods_px': list(f.group_periods_px),
                     'group_steps': list(f.group_steps)})
    assert calibration_sequence_from_frames(desc, 64, 8) == CSEQ
    periods = [list(f.group_periods_px) for f in (frames[2], frames[8])]
    assert periods == [[64.0, 16.0], [8.0, 2.0]]      # the column set's, the row set's
    # the fringe capture is unchanged afterwards
    del g.camera.image
    r2 = g.capture()
    assert r2.success and r2.sequence_id == r.sequence_id + 1
    fr = g.wait_frames(CSEQ.count + PSET.count)[CSEQ.count:]
    assert {f.kind for f in fr} == {FringeFrame.KIND_FRINGE}
    assert {f.pattern.direction for f in fr} == {0}


def test_calibration_capture_is_one_sequence_under_hdr(graph_factory):
    g = graph_factory(dict(CALIBRATION, **{'exposure.hdr_exposures': 2}))
    wait_subscribed(g)
    g.camera.image = calibration_image
    r = g.capture(kind=Capture.Request.KIND_CALIBRATION)
    assert r.success and r.frames == CSEQ.count, r.message
    frames = g.wait_frames(CSEQ.count)
    assert {(f.sequence_id, f.exposure_count) for f in frames} == {(r.sequence_id, 1)}
    del g.camera.image
    r2 = g.capture()                       # the fringe capture still brackets
    assert r2.success and r2.frames == 2 * PSET.count


def test_unknown_capture_kind_and_files_backend_refuse_calibration(graph_factory, tmp_path):
    g = graph_factory()
    fut = g.client.call_async(Capture.Request(kind=7))
    done = threading.Event()
    fut.add_done_callback(lambda _: done.set())
    assert done.wait(30)
    assert not fut.result().success and 'capture kind must be 0' in fut.result().message
    frames = [[(p, Frame(PSET.image(p)[:6], 1)) for p in PSET.patterns()]]
    write_recording(str(tmp_path / 'rec'), PSET, frames)
    g2 = graph_factory({'backend': 'files', 'files.path': str(tmp_path / 'rec')},
                       fake_camera=False)
    fut = g2.client.call_async(Capture.Request(kind=Capture.Request.KIND_CALIBRATION))
    done = threading.Event()
    fut.add_done_callback(lambda _: done.set())
    assert done.wait(30)
    assert not fut.result().success
    assert 'calibration captures need a projector the driver draws on' in \
        fut.result().message and 'a recording replays its own frames' in fut.result().message


# the silent camera fails after the (short) frame timeout; the bad images fail on arrival,
# and a 1 s timeout once expired before a loaded process delivered the rgb8 image
@pytest.mark.parametrize('behaviour, params, match', [
    ('silent', {'timing.frame_timeout': 1.0},
     'no image from the simulated camera on camera/image_raw'),
    ('wrong_size', {'camera.width': 64, 'camera.height': 6, 'timing.frame_timeout': 10.0},
     '50 x 6 px, expected 64 x 6 px'),
    ('rgb', {'timing.frame_timeout': 10.0}, "encoding 'rgb8' is not accepted"),
])
def test_faults_fail_the_capture_clearly_and_the_node_keeps_serving(
        graph_factory, behaviour, params, match):
    g = graph_factory(dict(params))
    wait_subscribed(g)
    g.camera.behaviour = behaviour
    r = g.capture()
    assert not r.success and r.frames == 0
    assert match in r.message and 'frame 1 of 6' in r.message and '2 attempts' in r.message
    assert g.frames == []  # an aborted sequence is never published
    with g.cv:
        assert g.cv.wait_for(lambda: g.diagnostics, 10)
    st = g.diagnostics[0].status[0]
    assert st.level == DiagnosticStatus.ERROR and match in st.message
    assert {kv.key: kv.value for kv in st.values}['aborted_total'] == '1'
    g.camera.behaviour = 'ok'
    # the short timeout served to fail fast; the recovery must not trip over a slow frame
    assert g.driver.set_parameters([Parameter('timing.frame_timeout', value=10.0)])[0].successful
    r = g.capture()
    assert r.success, r.message
    frames = g.wait_frames(PSET.count)
    assert {f.sequence_id for f in frames} == {r.sequence_id}


def test_no_sim_camera_and_capture_deadline(graph_factory):
    g = graph_factory({'timing.match_timeout': 0.5}, fake_camera=False)
    r = g.capture()
    assert not r.success and 'is sim_camera running' in r.message
    assert 'timing.match_timeout = 0.5 s' in r.message
    g.camera = FakeSimCamera(g.peer)
    wait_subscribed(g)
    g.camera.behaviour = 'silent'
    r = g.capture(timeout=0.3)
    assert not r.success and 'deadline' in r.message


def test_a_capture_waits_for_a_sim_camera_that_starts_late(graph_factory):
    g = graph_factory({'timing.match_timeout': 60.0}, fake_camera=False)
    fut = g.client.call_async(Capture.Request())
    done = threading.Event()
    fut.add_done_callback(lambda _: done.set())
    # the request is being served (waiting for a subscriber) before the camera exists
    worker, deadline = g.driver._worker, time.monotonic() + 10
    while worker._current is None and time.monotonic() < deadline:
        done.wait(0.01)     # a bounded poll: the worker has no event for 'request taken'
    assert worker._current is not None and not done.is_set()
    g.camera = FakeSimCamera(g.peer)
    assert done.wait(60), 'no capture response'
    r = fut.result()
    assert r.success, r.message
    assert len(g.wait_frames(PSET.count)) == PSET.count


def test_files_backend_replays_bit_exact_through_the_node(graph_factory, tmp_path):
    pset = build_pattern_set(3, [3, 3, 4], [2.0, 6.0], 48, 10)
    rng = np.random.default_rng(7)
    seq = [(p, Frame(rng.integers(0, 65535, (12, 20), dtype=np.uint16, endpoint=True),
                     1_700_000_000_123_456_789 + p.index)) for p in pset.patterns()]
    write_recording(str(tmp_path), pset, [seq])
    g = graph_factory({'backend': 'files', 'files.path': str(tmp_path)}, fake_camera=False)
    r = g.capture()
    assert r.success, r.message
    frames = g.wait_frames(pset.count)
    for msg, (p, fr) in zip(frames, seq):
        img = image_to_array(msg.image.height, msg.image.width, msg.image.encoding,
                             msg.image.is_bigendian, msg.image.step, msg.image.data)
        assert msg.image.encoding == 'mono16'
        np.testing.assert_array_equal(img, fr.image)
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == fr.stamp_ns
        assert (msg.pattern.group, msg.pattern.step) == (p.group, p.step)
    assert list(frames[0].group_steps) == [3, 3, 4]
    assert list(frames[0].group_periods_px) == [48.0, 24.0, 8.0]


def test_files_backend_bad_folder_fails_and_keeps_serving(graph_factory, tmp_path):
    g = graph_factory({'backend': 'files', 'files.path': str(tmp_path)}, fake_camera=False)
    r = g.capture()
    assert not r.success and 'has no manifest.yaml' in r.message
    seq = [(p, Frame(np.zeros((4, 4), np.uint8), 1)) for p in PSET.patterns()]
    write_recording(str(tmp_path), PSET, [seq])
    assert g.capture().success  # the recording appeared: the next request opens it


def test_genicam_backend_with_the_simulator_producer(graph_factory):
    from slvs_phase.acquisition.genicam_backend import simulator_cti_path
    if simulator_cti_path() is None:
        pytest.skip('no viky.cti')
    g = graph_factory({'backend': 'genicam', 'genicam.cti': simulator_cti_path(),
                       'genicam.device': '2', 'camera.width': 400, 'camera.height': 400,
                       'timing.frame_timeout': 2.0}, fake_camera=False)
    r = g.capture()
    assert r.success, r.message
    frames = g.wait_frames(PSET.count)
    assert all(f.image.width == 400 and f.image.height == 400 for f in frames)


def test_window_projector_that_fails_to_open(graph_factory):
    from slvs_phase.acquisition.genicam_backend import simulator_cti_path
    pytest.importorskip('pygame')
    if simulator_cti_path() is None:
        pytest.skip('no viky.cti')
    g = graph_factory({'backend': 'genicam', 'genicam.cti': simulator_cti_path(),
                       'projector': 'window', 'window.display': 4,
                       'window.video_driver': 'dummy'}, fake_camera=False)
    r = g.capture()
    assert not r.success and 'projector display 4 does not exist' in r.message
    r = g.capture()  # still serving, and still saying why
    assert not r.success and 'display 4' in r.message


def test_parameter_changes_are_checked(graph_factory):
    g = graph_factory()
    d = g.driver
    res = d.set_parameters([Parameter('pattern.fringes', value=[4.0, 8.0])])
    assert not res[0].successful and 'pattern.fringes needs 1 value' in res[0].reason
    res = d.set_parameters_atomically([Parameter('pattern.frequencies', value=3),
                                       Parameter('pattern.fringes', value=[2.0, 4.0])])
    assert res.successful
    res = d.set_parameters([Parameter('camera.width', value=10)])
    assert not res[0].successful and 'both' in res[0].reason
    res = d.set_parameters([Parameter('pattern.steps', value=[40])])
    assert not res[0].successful and 'queue depth 50' in res[0].reason
    res = d.set_parameters([Parameter('timing.settle', value=-1.0)])
    assert not res[0].successful
    res = d.set_parameters([Parameter('backend', value='files')])
    assert not res[0].successful  # read-only
    wait_subscribed(g)
    r = g.capture()
    assert r.success and r.frames == 9  # the new triple-frequency set: 3 + 3 + 3


def test_exposure_parameters_change_the_next_capture(graph_factory):
    g = graph_factory()
    d = g.driver
    assert d._worker.exposure.plan() == (None,)          # off: the camera keeps its own
    res = d.set_parameters([Parameter('exposure.min', value=0.5)])   # above exposure.max
    assert not res[0].successful and 'min_exposure <= max_exposure' in res[0].reason
    res = d.set_parameters_atomically([Parameter('exposure.hdr_exposures', value=2),
                                       Parameter('exposure.initial', value=0.01)])
    assert res.successful
    assert d._worker.exposure.plan() == pytest.approx((0.005, 0.02))
    wait_subscribed(g)
    r = g.capture()
    assert r.success and r.frames == 2 * PSET.count
    frames = g.wait_frames(2 * PSET.count)
    assert [(f.sequence_id, f.exposure_index, f.exposure_count) for f in frames[::PSET.count]] \
        == [(r.sequence_id - 1, 0, 2), (r.sequence_id, 1, 2)]
    assert [f.exposure_time for f in frames[::PSET.count]] == pytest.approx([0.005, 0.02])
    # control on keeps what it learnt when a bound changes
    assert d.set_parameters([Parameter('exposure.control', value=True)])[0].successful
    d._worker.exposure.controller.exposure = 0.03
    assert d.set_parameters([Parameter('exposure.max', value=0.025)])[0].successful
    assert d._worker.exposure.controller.exposure == 0.025


@pytest.mark.parametrize('params, match', [
    ({'backend': 'camera'}, 'backend must be one of sim, files, genicam'),
    ({'projector': 'window'}, 'works with the genicam backend only'),
    ({'backend': 'files'}, 'needs files.path'),
    ({'pattern.steps': [2]}, 'at least 3 phase steps'),
    ({'genicam.features': ['Gain']}, 'Name=value'),
])
def test_bad_start_up_parameters_are_refused(params, match):
    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '--disable-rosout-logs'])
    try:
        with pytest.raises(ValueError, match=match):
            TriggerDriver(context=context, parameter_overrides=[
                Parameter(k, value=v) for k, v in params.items()])
    finally:
        rclpy.try_shutdown(context=context)


def test_free_running_publishes_without_requests(graph_factory):
    g = graph_factory({'mode': 'free_running'})
    frames = g.wait_frames(3 * PSET.count, timeout=20)
    ids = [f.sequence_id for f in frames]
    assert ids == sorted(ids)
    for sid in set(ids[:2 * PSET.count]):
        assert [f.index for f in frames if f.sequence_id == sid][:PSET.count] == \
            list(range(PSET.count))
    assert g.capture().success


def test_installed_config_file_declares_valid_parameters():
    import os

    import yaml
    path = os.path.join(os.path.dirname(__file__), '..', 'config', 'trigger_driver.yaml')
    with open(path) as f:
        params = yaml.safe_load(f)['/**']['ros__parameters']

    def flat(d, prefix=''):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f'{prefix}{k}.')
            else:
                yield f'{prefix}{k}', v

    values = dict(flat(params))
    from slvs_phase.nodes.trigger_driver import PARAMETER_CLASSES
    from slvs_phase.parameters import defaults
    assert set(values) == set(defaults(*PARAMETER_CLASSES))
    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '--disable-rosout-logs'])
    try:
        node = TriggerDriver(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in values.items()])
        assert node.get_parameter('pattern.steps').value == [6, 6, 8]
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
