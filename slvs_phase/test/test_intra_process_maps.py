"""In-process phase maps: the registry, and decoder + extractor composed in one Context.

Composed, the phase_decoder hands its map to the feature_extractor without the middleware
(no Image is built when nobody else subscribes); with an outside subscriber on phase/map the
map is published too, and the extractor drops the middleware twin of a map it already had.
"""

import threading

import numpy as np
import pytest

from slvs_bringup.rosutil import spin_until_shutdown
from slvs_phase import patterns as P
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.cylinder import axis_from_pose, render_phase_map
from slvs_phase.features import pose_from_features
from slvs_phase.nodes import intra_process as ip

CTX = object()


# -- the registry (no ROS) -----------------------------------------------------------------

def test_deliver_reaches_only_the_same_context_and_topic():
    got = []
    a = ip.subscribe(CTX, '/slvs/phase/map', got.append)
    b = ip.subscribe(object(), '/slvs/phase/map', lambda item: got.append(('other', item)))
    c = ip.subscribe(CTX, '/slvs/other', lambda item: got.append(('topic', item)))
    try:
        n, errors = ip.deliver(CTX, '/slvs/phase/map', 'map 1')
        assert (n, errors, got) == (1, [], ['map 1'])
        assert ip.local_count(CTX, '/slvs/phase/map') == (1, 1)
    finally:
        for s in (a, b, c):
            s.close()
    assert ip.deliver(CTX, '/slvs/phase/map', 'map 2') == (0, [])
    assert ip.local_count(CTX, '/slvs/phase/map') == (0, 0)


def test_a_failing_subscriber_does_not_stop_the_others():
    got = []

    def bad(item):
        raise RuntimeError('subscriber bug')
    subs = [ip.subscribe(CTX, 't', bad), ip.subscribe(CTX, 't', got.append, False)]
    try:
        n, errors = ip.deliver(CTX, 't', 7)
        assert n == 2 and got == [7]
        assert len(errors) == 1 and 'subscriber bug' in str(errors[0])
        assert ip.local_count(CTX, 't') == (2, 1)
    finally:
        for s in subs:
            s.close()


def test_middleware_subscribers_subtract_the_local_ones():
    class Pub:
        topic_name = 't2'

        def __init__(self, n):
            self.n = n

        def get_subscription_count(self):
            return self.n
    s = ip.subscribe(CTX, 't2', lambda item: None, also_middleware=True)
    try:
        assert ip.middleware_subscribers(Pub(1), CTX) == 0
        assert ip.middleware_subscribers(Pub(3), CTX) == 2
        assert ip.middleware_subscribers(Pub(0), CTX) == 0     # not matched yet
    finally:
        s.close()
    assert ip.middleware_subscribers(Pub(1), CTX) == 1


def test_seen_stamps_match_once():
    seen = ip.SeenStamps(size=2)
    seen.add(5, 'cam')
    assert not seen.take(5, 'other') and seen.take(5, 'cam') and not seen.take(5, 'cam')
    for k in range(3):
        seen.add(k, 'cam')
    assert not seen.take(0, 'cam') and seen.take(2, 'cam')     # oldest forgotten


def test_subscribe_refuses_a_non_callable():
    with pytest.raises(TypeError, match='callable'):
        ip.subscribe(CTX, 't', None)


# -- composed nodes ------------------------------------------------------------------------

def _frames(rig, T, ps):
    up = render_phase_map(rig, T)
    lit = np.isfinite(up)
    return P.render_frames(ps, np.where(lit, up, 0.0), 60.0, np.where(lit, 90.0, 0.0), 0.0,
                           None, np.uint8)


def _frame_msgs(frames, ps, sid, frame_id):
    import array
    from slvs_msgs.msg import FringeFrame
    out = []
    for p in ps.patterns():
        m = FringeFrame(sequence_id=sid, index=p.index, count=ps.count)
        m.header.stamp.sec = sid
        m.header.frame_id = frame_id
        m.pattern.group, m.pattern.period_px = p.group, float(p.period_px)
        m.pattern.steps, m.pattern.step = p.steps, p.step
        m.pattern.phase_shift = float(p.phase_shift)
        m.pattern.width_px, m.pattern.height_px = ps.width, ps.height
        m.group_periods_px = [float(g.period_px) for g in ps.groups]
        m.group_steps = [int(g.steps) for g in ps.groups]
        img = frames[p.index]
        m.image.header = m.header
        m.image.height, m.image.width = img.shape
        m.image.encoding, m.image.step = 'mono8', img.shape[1]
        data = array.array('B')
        data.frombytes(img.tobytes())
        m.image.data = data
        out.append(m)
    return out


class Composed:
    """phase_decoder + feature_extractor in one private Context (as the Supervisor composes)."""

    def __init__(self, tmp_path):
        import rclpy
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.parameter import Parameter
        from slvs_phase.nodes.feature_extractor import FeatureExtractor
        from slvs_phase.nodes.phase_decoder import PhaseDecoder
        self.rig = default_rig(4)
        path = str(tmp_path / 'rig.yaml')
        save_rig(self.rig, path)
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.decoder = PhaseDecoder(context=self.context)
        self.extractor = FeatureExtractor(
            context=self.context,
            parameter_overrides=[Parameter('calibration_file', value=path)])
        self.executor = MultiThreadedExecutor(num_threads=3, context=self.context)
        for n in (self.decoder, self.extractor):
            self.executor.add_node(n)
        self.published = []
        pub = self.decoder._map_pub.publish
        self.decoder._map_pub.publish = lambda m: (self.published.append(m), pub(m))
        self.thread = threading.Thread(target=spin_until_shutdown,
                                       args=(self.executor, self.context), daemon=True)
        self.thread.start()

    def close(self):
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(10)
        for n in (self.decoder, self.extractor):
            n.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def composed(tmp_path):
    c = Composed(tmp_path)
    yield c
    c.close()


def _setup_peer(composed):
    from slvs_bringup.testing import RosPeer, TopicProbe
    from slvs_msgs.msg import FringeFrame, ServoFeatures
    peer = RosPeer('intra_process_test_peer')
    feats = TopicProbe(ServoFeatures, 'features', peer=peer)
    pub = peer.node.create_publisher(FringeFrame, 'fringe/frames', 50)
    peer.wait_for_subscribers(pub, timeout=30)
    peer.wait_for_publishers('/slvs/features', timeout=30)
    return peer, feats, pub


def _check(f, T):
    axis, S = axis_from_pose(T)
    assert f.valid, f.reason
    assert abs(f.x_o - axis.x_o) < 0.05e-3 and abs(f.z_o - axis.z_o) < 0.05e-3
    assert abs(f.u - axis.u) < 1e-3 and abs(f.w - axis.w) < 1e-3
    assert abs(f.y_s - S[1]) < 0.1e-3


def test_composed_map_goes_in_process_without_an_image(composed):
    ps = P.default_pattern_set()
    T = pose_from_features((0.05, 0.0, 0.45, 0.01, 0.02))
    frames = _frames(composed.rig, T, ps)
    peer, feats, pub = _setup_peer(composed)
    try:
        for m in _frame_msgs(frames, ps, 3, composed.rig.camera_frame):
            pub.publish(m)
        f = feats.wait_for(lambda m: m.header.stamp.sec == 3, timeout=60,
                           what='features of sequence 3')
        _check(f, T)
        assert composed.published == [], 'no Image should be built without outside subscribers'
    finally:
        peer.close()


def test_outside_subscriber_gets_the_map_and_the_twin_is_dropped(composed):
    from sensor_msgs.msg import Image
    from slvs_bringup.testing import TopicProbe, wait_until
    ps = P.default_pattern_set()
    T = pose_from_features((0.05, 0.0, 0.45, -0.02, 0.01))
    frames = _frames(composed.rig, T, ps)
    peer, feats, pub = _setup_peer(composed)
    taken = []
    seen = composed.extractor._local_seen
    take = seen.take
    seen.take = lambda *a: (taken.append(take(*a)), taken[-1])[1]
    try:
        maps = TopicProbe(Image, 'phase/map', 10, peer=peer)
        wait_until(lambda: composed.decoder._map_pub.get_subscription_count() >= 2, 30,
                   what='the outside phase/map subscriber matched')
        for m in _frame_msgs(frames, ps, 4, composed.rig.camera_frame):
            pub.publish(m)
        f = feats.wait_for(lambda m: m.header.stamp.sec == 4, timeout=60,
                           what='features of sequence 4')
        _check(f, T)
        up = maps.wait_for(lambda m: m.header.stamp.sec == 4, timeout=30)
        assert (up.height, up.width) == (composed.rig.camera.height, composed.rig.camera.width)
        wait_until(lambda: len(taken) >= 1, 30, what="the map's middleware twin")
        assert taken == [True]
        assert len(composed.published) == 1
        assert sum(m.header.stamp.sec == 4 for m in feats.messages) == 1
    finally:
        peer.close()


def test_extractor_threads_parameter_is_validated(composed):
    from rclpy.parameter import Parameter
    ex = composed.extractor
    assert ex.get_parameter('threads').value == 1
    assert ex.set_parameters([Parameter('threads', value=0)])[0].successful
    assert ex._params.threads == 0
    bad = ex.set_parameters([Parameter('threads', value=-1)])[0]
    assert not bad.successful
    assert ex._params.threads == 0


@pytest.mark.process
def test_separate_extractor_keeps_the_sub_pixel_seam_when_a_user_takes_phase_map(tmp_path):
    """Decoder and extractor as `ros2 run` starts them, and a user (a recorder) on phase/map.

    The ROI-fed extractor also gets the full map and takes whichever comes first; the
    decoder must then publish the full map's modulation too, or the seam falls back to the
    row-quantised binary one (seen: a servo hunting +-0.2 mm around it until it aborted).
    """
    from sensor_msgs.msg import Image
    from slvs_bringup.testing import NodeProcess, TopicProbe
    rig = default_rig(4)
    path = str(tmp_path / 'rig.yaml')
    save_rig(rig, path)
    ps = P.default_pattern_set()
    with NodeProcess('slvs_phase', 'phase_decoder') as decoder, \
            NodeProcess('slvs_phase', 'feature_extractor',
                        params={'calibration_file': path}) as extractor:
        peer, feats, pub = _setup_peer(None)
        try:
            user = TopicProbe(Image, 'phase/map', 10, peer=peer)
            peer.wait_for_publishers('/slvs/phase/map', timeout=30)
            for k, sid in enumerate((5, 6, 7, 8)):
                T = pose_from_features((0.05 + 0.001 * k, 0.0, 0.45, 0.01, 0.02))
                for m in _frame_msgs(_frames(rig, T, ps), ps, sid, rig.camera_frame):
                    pub.publish(m)
                f = feats.wait_for(lambda m, s=sid: m.header.stamp.sec == s, timeout=60,
                                   what=f'features of sequence {sid}')
                _check(f, T)
                user.wait_for(lambda m, s=sid: m.header.stamp.sec == s, timeout=30,
                              what=f'the user map of sequence {sid}')
            out = extractor.output()
            assert 'binary seam' not in out, out[-3000:]
        finally:
            peer.close()
        assert decoder.stop() == 0 and extractor.stop() == 0
