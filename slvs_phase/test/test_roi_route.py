"""The region-of-interest route: decoder crop -> extractor, fallbacks, full map for users.

Pure part: crop prediction, the crop's rig and sampling, the edge check, CameraInfo round
trip, and extraction on a crop equal to the full map's on noise-free maps (1 um, 0.001 deg).
Node part (run inside a network namespace, COMMON.md): phase_decoder + feature_extractor
composed in one Context (the in-process crop), and a feature_extractor fed over the
middleware by a peer (phase/roi/* messages, the full-map request).
"""

import array
import math
import threading

import numpy as np
import pytest

from slvs_bringup.rosutil import spin_until_shutdown
from slvs_phase import patterns as P
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.cylinder import render_phase_map
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.roi import (
    Crop, crop_rig, footprint_of_runs, full_frame_sampling, pipe_at_crop_edge, predict_crop)

FRAME = 'camera_optical_frame'
POS_TOL, ANG_TOL = 1e-6, math.radians(0.001)


def _lit_box(up):
    fin = np.isfinite(up)
    rows, cols = np.where(fin.any(1))[0], np.where(fin.any(0))[0]
    H, W = up.shape
    return Crop(int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1),
                int(rows[-1] - rows[0] + 1), W, H)


def _close(a, b):
    d = np.abs(np.asarray(a.s) - np.asarray(b.s))
    assert d[:3].max() < POS_TOL and d[3:].max() < ANG_TOL, (a.s, b.s)


# -- pure --------------------------------------------------------------------------------

def test_predict_crop_grows_aligns_clips_and_falls_back():
    fp = Crop(101, 3, 50, 1000, 640, 1024)
    c = predict_crop(fp, 20, 640, 1024)
    assert (c.x_offset, c.y_offset, c.width, c.height) == (80, 0, 96, 1024)
    assert c.inner_edges() == ('left', 'right')
    assert predict_crop(None, 20, 640, 1024).is_full
    assert predict_crop(fp, 0, 640, 1024).is_full
    assert predict_crop(fp, 20, 1280, 1024).is_full     # a footprint of another size
    with pytest.raises(ValueError, match='not inside'):
        Crop(600, 0, 50, 10, 640, 1024)


def test_camera_info_round_trip_rep104():
    from slvs_phase.ros.conversions import camera_info_to_crop, crop_to_camera_info
    c = Crop(80, 8, 96, 1000, 640, 1024)
    m = crop_to_camera_info(c, 7 * 10**9, FRAME)
    assert (m.width, m.height, m.roi.x_offset, m.roi.width) == (640, 1024, 80, 96)
    assert camera_info_to_crop(m) == c and m.header.stamp.sec == 7
    f = crop_to_camera_info(Crop.full(640, 512))
    assert (f.roi.x_offset, f.roi.y_offset, f.roi.width, f.roi.height) == (0, 0, 0, 0)
    assert camera_info_to_crop(f) == Crop.full(640, 512)
    m.roi.x_offset = 600
    with pytest.raises(ValueError):
        camera_info_to_crop(m)


def test_crop_rig_shifts_the_principal_point():
    rig = default_rig(2)
    c = Crop(320, 16, 400, 1000, 1280, 1024)
    cr = crop_rig(rig, c).camera
    assert (cr.width, cr.height) == (400, 1000)
    assert cr.cx == rig.camera.cx - 320 and cr.cy == rig.camera.cy - 16
    assert rig.camera.width == 1280                       # the rig is not changed
    with pytest.raises(ValueError, match='does not fit'):
        crop_rig(rig, Crop.full(640, 512))


@pytest.mark.parametrize('binning', [4, 2, 1])
@pytest.mark.parametrize('s', [(0.05, 0.0, 0.45, 0.0, 0.0), (0.05, 0.0, 0.45, 0.8, 1.0),
                               (0.03, 0.0, 0.40, -0.5, 0.3)])
def test_extraction_on_the_crop_equals_the_full_map(binning, s):
    """Noise-free map: the ROI route's features are the full map's (1 um, 0.001 deg)."""
    rig = default_rig(binning)
    up = render_phase_map(rig, pose_from_features(s)).astype(np.float32)
    full = extract(up, rig)
    assert full.valid, full.reason
    crop = predict_crop(_lit_box(up), 32 // binning + 4, up.shape[1], up.shape[0])
    assert not crop.is_full and not pipe_at_crop_edge(up[crop.slices], crop)
    params = full_frame_sampling(ExtractionParams(), crop.full_width)
    roi = extract(np.ascontiguousarray(up[crop.slices]), crop_rig(rig, crop), params)
    assert roi.valid, roi.reason
    _close(roi, full)


def test_crops_of_a_grown_footprint_keep_the_principal_point_in_bounds():
    from slvs_phase.roi import around_principal_point
    from slvs_phase.triangulation import check_intrinsics
    rig = default_rig(2)
    rng = np.random.default_rng(5)
    for _ in range(300):
        x0, y0 = int(rng.integers(0, 1270)), int(rng.integers(0, 1014))
        w, h = int(rng.integers(1, 1280 - x0)), int(rng.integers(1, 1024 - y0))
        fp = around_principal_point(Crop(x0, y0, w, h, 1280, 1024), rig.camera.cx,
                                    rig.camera.cy)
        assert fp.x_offset <= x0 and fp.x_offset + fp.width >= x0 + w
        for margin in (0, 8, 32):
            crop = predict_crop(fp, margin, 1280, 1024) if margin else fp
            check_intrinsics(crop_rig(rig, crop).camera, 'crop')


def test_pipe_at_a_crop_edge_is_found_and_the_image_border_is_not_an_edge():
    rig = default_rig(4)
    up = render_phase_map(rig, pose_from_features((0.05, 0.0, 0.45, 0.0, 0.0)))
    box = _lit_box(up)
    inside = Crop(box.x_offset + 8, 0, box.width - 16, up.shape[0], up.shape[1], up.shape[0])
    assert 'left edge' in pipe_at_crop_edge(up[inside.slices], inside)
    good = predict_crop(box, 12, up.shape[1], up.shape[0])
    assert pipe_at_crop_edge(up[good.slices], good) == ''
    # a crop at the image border does not count that border as an edge
    left = Crop(0, 0, box.x_offset + box.width + 12, up.shape[0], up.shape[1], up.shape[0])
    assert left.inner_edges() == ('right',)
    from slvs_phase.generatrix import pipe_runs
    runs = pipe_runs(np.ascontiguousarray(up[good.slices]), 4)
    fp = footprint_of_runs(runs, good, 4)
    assert abs(fp.x_offset - box.x_offset) <= 1 and abs(fp.width - box.width) <= 2
    assert fp.y_offset <= box.y_offset + 4


# -- nodes -------------------------------------------------------------------------------

rclpy = pytest.importorskip('rclpy')
testing = pytest.importorskip('slvs_bringup.testing')


def _frames(rig, T, ps, lit_scale=1.0):
    up = render_phase_map(rig, T)
    lit = np.isfinite(up) & (lit_scale > 0)
    return P.render_frames(ps, np.where(lit, up, 0.0), 60.0 * lit_scale,
                           np.where(lit, 90.0, 0.0), 0.0, None, np.uint8)


def _frame_msgs(frames, ps, sid):
    from slvs_msgs.msg import FringeFrame
    out = []
    for p in ps.patterns():
        m = FringeFrame(sequence_id=sid, index=p.index, count=ps.count)
        m.header.stamp.sec = sid
        m.header.frame_id = FRAME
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
    """phase_decoder + feature_extractor in one private Context, and a peer node."""

    def __init__(self, tmp_path):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.parameter import Parameter
        from sensor_msgs.msg import Image
        from slvs_msgs.msg import FringeFrame, ServoFeatures
        from slvs_phase.nodes.feature_extractor import FeatureExtractor
        from slvs_phase.nodes.phase_decoder import PhaseDecoder
        self.rig = default_rig(4)
        path = str(tmp_path / 'rig.yaml')
        save_rig(self.rig, path)
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        test = self

        class CountingDecoder(PhaseDecoder):
            def _on_footprint(self, msg):
                super()._on_footprint(msg)
                with test.cond:
                    test.footprints += 1
                    test.cond.notify_all()
        self.cond = threading.Condition()
        self.footprints = 0
        self.decoder = CountingDecoder(context=self.context)
        # the fallback's full map is sent off the critical path: under load it can take
        # longer than the default 0.5 s wait (seen in a suite), which the test does not time
        self.extractor = FeatureExtractor(
            context=self.context,
            parameter_overrides=[Parameter('calibration_file', value=path),
                                 Parameter('roi_fallback_wait', value=5.0)])
        self.peer = rclpy.create_node('roi_test_peer', namespace='slvs', context=self.context)
        self.features, self.maps, self.rois = [], [], []

        def keep(lst):
            def cb(m):
                with self.cond:
                    lst.append(m)
                    self.cond.notify_all()
            return cb
        self.peer.create_subscription(ServoFeatures, 'features', keep(self.features), 10)
        self.peer.create_subscription(Image, 'phase/map', keep(self.maps), 2)
        self.peer.create_subscription(
            DiagnosticArray, 'phase/diagnostics',
            keep(self.rois), 10)
        self.pub = self.peer.create_publisher(FringeFrame, 'fringe/frames', 50)
        self.executor = MultiThreadedExecutor(num_threads=3, context=self.context)
        for n in (self.decoder, self.extractor, self.peer):
            self.executor.add_node(n)
        self.thread = threading.Thread(target=spin_until_shutdown,
                                       args=(self.executor, self.context), daemon=True)
        self.thread.start()

    def until(self, pred, timeout, what):
        with self.cond:
            if not self.cond.wait_for(pred, timeout):
                raise AssertionError(f'timed out waiting for {what}')

    def send(self, frames, ps, sid):
        for m in _frame_msgs(frames, ps, sid):
            self.pub.publish(m)
        self.until(lambda: any(f.header.stamp.sec == sid for f in self.features), 90,
                   f'features of sequence {sid}')
        return next(f for f in self.features if f.header.stamp.sec == sid)

    def roi_of(self, sid):
        self.until(lambda: any(self._roi(d, sid) for d in self.rois), 30, f'roi of {sid}')
        return next(self._roi(d, sid) for d in self.rois if self._roi(d, sid))

    @staticmethod
    def _roi(diag, sid):
        for st in diag.status:
            kv = {k.key: k.value for k in st.values}
            if kv.get('sequence_id') == str(sid) and 'roi' in kv:
                return tuple(int(v) for v in kv['roi'].split())
        return None

    def close(self):
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(10)
        for n in (self.decoder, self.extractor, self.peer):
            n.destroy_node()
        self.context.try_shutdown()


def _s(f):
    return np.array([f.x_o, f.y_s, f.z_o, f.u, f.w])


def test_composed_roi_route_equals_full_and_falls_back(tmp_path):
    g = Composed(tmp_path)
    try:
        ps = P.default_pattern_set()
        T = pose_from_features((0.05, 0.0, 0.45, 0.3, -0.2))
        frames = _frames(g.rig, T, ps)
        W, H = g.rig.camera.width, g.rig.camera.height
        # no footprint yet: the route carries the full map
        f3 = g.send(frames, ps, 3)
        assert f3.valid, f3.reason
        assert g.roi_of(3) == (0, 0, W, H)
        g.until(lambda: g.footprints >= 1, 30, 'the footprint of map 3')
        # the same frames again: a crop around the pipe, the same features
        f4 = g.send(frames, ps, 4)
        roi = g.roi_of(4)
        assert roi[2] < 0.7 * W, f'the crop {roi} is not around the pipe'
        assert f4.valid, f4.reason
        d = np.abs(_s(f4) - _s(f3))
        assert d[:3].max() < POS_TOL and d[3:].max() < ANG_TOL, (_s(f4), _s(f3))
        assert g.extractor.roi_stats['crop'] == 1
        # the full map is still published for users, after the crop
        g.until(lambda: any(m.header.stamp.sec == 4 for m in g.maps), 30, 'phase/map of 4')
        m4 = next(m for m in g.maps if m.header.stamp.sec == 4)
        assert (m4.width, m4.height) == (W, H)
        # a predicted crop that cuts the pipe: the extractor asks for the full map
        g.until(lambda: g.footprints >= 2, 30, 'the footprint of map 4')
        with g.decoder._cond:
            g.decoder._footprint = Crop(roi[0] + roi[2] // 2, 0, 8, H, W, H)
        f5 = g.send(frames, ps, 5)
        assert f5.valid, f5.reason
        assert g.extractor.roi_stats['fallback'] == 1
        assert sum(f.header.stamp.sec == 5 for f in g.features) == 1
        d = np.abs(_s(f5) - _s(f3))
        assert d[:3].max() < POS_TOL and d[3:].max() < ANG_TOL
        # invalid features (no pipe lit) invalidate the prediction: the next map is full
        g.until(lambda: g.footprints >= 3, 30, 'the footprint of map 5')
        dark = [np.zeros_like(f) for f in frames]
        f6 = g.send(dark, ps, 6)
        assert not f6.valid
        # (map 6 was cropped to map 5's footprint: invalid on the crop, it went full too)
        assert g.extractor.roi_stats['fallback'] == 2
        assert sum(f.header.stamp.sec == 6 for f in g.features) == 1
        g.until(lambda: g.footprints >= 4, 30, 'the footprint of map 6')
        assert g.decoder._footprint is None
        f7 = g.send(frames, ps, 7)
        assert f7.valid and g.roi_of(7) == (0, 0, W, H)
        # a crop that lost the pipe altogether (invalid features on it): the full map too
        g.until(lambda: g.footprints >= 5, 30, 'the footprint of map 7')
        with g.decoder._cond:
            g.decoder._footprint = Crop(0, 0, 8, 8, W, H)
        f8 = g.send(frames, ps, 8)
        assert g.roi_of(8)[2] < W
        assert f8.valid, f8.reason
        assert g.extractor.roi_stats['fallback'] == 3
        d = np.abs(_s(f8) - _s(f3))
        assert d[:3].max() < POS_TOL and d[3:].max() < ANG_TOL
    finally:
        g.close()


def test_extractor_over_the_middleware_takes_the_crop_and_asks_for_the_full_map(tmp_path):
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from slvs_msgs.msg import ServoFeatures
    from slvs_phase.nodes.feature_extractor import FeatureExtractor
    from slvs_phase.ros.conversions import array_to_image, crop_to_camera_info
    from std_msgs.msg import Header
    rig = default_rig(4)
    path = str(tmp_path / 'rig.yaml')
    save_rig(rig, path)
    up = render_phase_map(rig, pose_from_features((0.05, 0.0, 0.45, 0.0, 0.0)))
    up = up.astype(np.float32)
    mod = np.where(np.isfinite(up), 40.0, 0.0).astype(np.float32)
    H, W = up.shape
    ref = extract(up, rig)
    context = rclpy.Context()
    rclpy.init(context=context)
    # the answered request must not race the fallback wait on a loaded machine: the
    # longest wait while the full map is sent, the default once none is coming
    node = FeatureExtractor(context=context,
                            parameter_overrides=[Parameter('calibration_file', value=path),
                                                 Parameter('roi_fallback_wait', value=5.0)])
    peer = rclpy.create_node('roi_mw_peer', namespace='slvs', context=context)
    cond = threading.Condition()
    feats, requests, footprints = [], [], []

    def keep(lst):
        def cb(m):
            with cond:
                lst.append(m)
                cond.notify_all()
        return cb
    rel = QoSProfile(depth=4, reliability=ReliabilityPolicy.RELIABLE)
    peer.create_subscription(ServoFeatures, 'features', keep(feats), 10)
    peer.create_subscription(Header, 'phase/roi/request', keep(requests), rel)
    peer.create_subscription(CameraInfo, 'features/footprint', keep(footprints), rel)
    info_pub = peer.create_publisher(CameraInfo, 'phase/roi/camera_info', rel)
    map_pub = peer.create_publisher(Image, 'phase/roi/map', rel)
    mod_pub = peer.create_publisher(Image, 'phase/roi/modulation', rel)
    ex = MultiThreadedExecutor(num_threads=2, context=context)
    ex.add_node(node)
    ex.add_node(peer)
    th = threading.Thread(target=spin_until_shutdown, args=(ex, context), daemon=True)
    th.start()

    def until(pred, what, timeout=60):
        with cond:
            assert cond.wait_for(pred, timeout), f'timed out waiting for {what}'

    def send(crop, sec):
        ns = sec * 10**9
        info_pub.publish(crop_to_camera_info(crop, ns, FRAME))
        map_pub.publish(array_to_image(up[crop.slices], ns, FRAME, encoding='32FC1'))
        mod_pub.publish(array_to_image(mod[crop.slices], ns, FRAME, encoding='32FC1'))

    try:
        until(lambda: map_pub.get_subscription_count() > 0
              and info_pub.get_subscription_count() > 0
              and mod_pub.get_subscription_count() > 0, 'the extractor subscribing')
        crop = predict_crop(_lit_box(up), 12, W, H)
        send(crop, 11)
        until(lambda: any(f.header.stamp.sec == 11 for f in feats), 'features of 11')
        f = next(f for f in feats if f.header.stamp.sec == 11)
        assert f.valid, f.reason
        d = np.abs(_s(f)[[0, 2, 3, 4]] - ref.s[[0, 2, 3, 4]])
        assert d[:2].max() < POS_TOL and d[2:].max() < ANG_TOL
        until(lambda: footprints, 'a footprint')
        fp = footprints[-1].roi
        assert 0 < fp.width < W and fp.x_offset >= crop.x_offset
        # a crop inside the pipe: no features for it until the full map comes
        box = _lit_box(up)
        bad = Crop(box.x_offset + 8, 0, box.width - 16, H, W, H)
        send(bad, 12)
        until(lambda: any(r.stamp.sec == 12 for r in requests), 'the full-map request')
        assert not any(f.header.stamp.sec == 12 for f in feats)
        send(Crop.full(W, H), 12)
        until(lambda: any(f.header.stamp.sec == 12 for f in feats), 'features of 12')
        f = next(f for f in feats if f.header.stamp.sec == 12)
        assert f.valid, f.reason
        assert node.roi_stats['fallback'] == 1
        # a request that is never answered: invalid features after roi_fallback_wait
        assert node.set_parameters([Parameter('roi_fallback_wait', value=0.5)])[0].successful
        send(bad, 13)
        until(lambda: any(f.header.stamp.sec == 13 for f in feats), 'features of 13', 10)
        f = next(f for f in feats if f.header.stamp.sec == 13)
        assert not f.valid and 'no full map came' in f.reason
    finally:
        ex.shutdown(timeout_sec=2.0)
        th.join(10)
        node.destroy_node()
        peer.destroy_node()
        context.try_shutdown()
