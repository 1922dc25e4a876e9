"""phase_decoder node: good sequences give a map; every kind of broken one gives none.

In-process tests run the node in a private Context (with slvs_bringup.testing's RosPeer);
the process-level test starts the installed executable the way `ros2 run` does.
"""

import array
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe, wait_until, WaitTimeout
from slvs_msgs.msg import FringeFrame

from slvs_phase import patterns as P
from slvs_phase.ros.conversions import image_fields_to_array as image_to_array

H, W = 24, 32
PS = P.dual_frequency()    # the expectations below name its groups (10 + 10 steps)
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                      reliability=ReliabilityPolicy.RELIABLE)


def truth():
    yy, xx = np.mgrid[0:H, 0:W]
    return np.clip(30.0 + 850.0 * xx / (W - 1) + yy, 0, 911)


def frames_of(kind='good', dtype=np.uint8):
    if kind == 'black':
        return np.zeros((PS.count, H, W), dtype)
    if kind == 'saturated':
        return np.full((PS.count, H, W), np.iinfo(dtype).max, dtype)
    if kind == 'garbage':
        return np.random.default_rng(0).integers(0, 256, (PS.count, H, W)).astype(dtype)
    scale = 1 if dtype == np.uint8 else 250
    return P.render_frames(PS, truth(), 120.0 * scale, 90.0 * scale, 0.0, None, dtype)


def frame_msg(sid, index, image, ps=PS, frame_id='camera_optical_frame'):
    p = ps.patterns()[min(index, ps.count - 1)]
    m = FringeFrame()
    m.header.stamp.sec = int(sid)
    m.header.stamp.nanosec = 1000 * int(index)
    m.header.frame_id = frame_id
    m.sequence_id = int(sid)
    m.index = int(index)
    m.count = ps.count
    m.pattern.group, m.pattern.period_px = p.group, float(p.period_px)
    m.pattern.steps, m.pattern.step = p.steps, p.step
    m.pattern.phase_shift = p.phase_shift
    m.pattern.width_px, m.pattern.height_px = ps.width, ps.height
    m.group_periods_px = [float(g.period_px) for g in ps.groups]
    m.group_steps = [int(g.steps) for g in ps.groups]
    image = np.ascontiguousarray(image)
    m.image.header = m.header
    m.image.height, m.image.width = image.shape
    m.image.encoding = 'mono8' if image.dtype == np.uint8 else 'mono16'
    m.image.step = image.shape[1] * image.itemsize
    data = array.array('B')
    data.frombytes(image.tobytes())
    m.image.data = data
    return m


def sequence(sid, kind='good', dtype=np.uint8):
    f = frames_of(kind, dtype)
    return [frame_msg(sid, i, f[i]) for i in range(PS.count)]


def _set(msg, **fields):
    for k, v in fields.items():
        obj = msg
        *path, last = k.split('__')
        for p in path:
            obj = getattr(obj, p)
        setattr(obj, last, v)
    return msg


def broken(kind, sid):
    """A broken sequence of one kind: (messages, expected words of the diagnostic)."""
    s = sequence(sid)
    good = frames_of()
    if kind == 'missing':
        return s[:5] + s[6:], 'frame 5 missing'
    if kind == 'duplicate':
        return s[:4] + [s[3]] + s[4:], 'again or out of order'
    if kind == 'out_of_order':
        return s[:7] + [s[8], s[7]] + s[9:], 'frame 7 missing'
    if kind == 'size':
        s[4] = frame_msg(sid, 4, good[4][:-1])
        return s, 'shape'
    if kind == 'encoding':
        rgb = np.repeat(good[2][..., None], 3, axis=2)
        m = s[2]
        m.image.encoding, m.image.step = 'rgb8', 3 * W
        data = array.array('B')
        data.frombytes(rgb.tobytes())
        m.image.data = data
        return s, "'rgb8' is not accepted"
    if kind == 'truncated':
        m = s[6]
        m.image.data = array.array('B', bytes(m.image.data)[:H * W // 2])
        return s, 'truncated'
    if kind == 'step':
        _set(s[3], image__step=W - 1)
        return s, 'step'
    if kind == 'pattern_step':
        _set(s[9], pattern__step=2)
        return s, 'where the set has group 0 step 9/10'
    if kind == 'count':
        _set(s[0], count=19)
        return s, 'count 19'
    if kind == 'metadata':
        for m in s:
            m.group_steps = [10, 2]
        return s, 'pattern metadata is invalid'
    if kind == 'frame_id':
        _set(s[11], header__frame_id='other')
        return s, 'frame_id'
    raise KeyError(kind)


BROKEN_KINDS = ['missing', 'duplicate', 'out_of_order', 'size', 'encoding', 'truncated',
                'step', 'pattern_step', 'count', 'metadata', 'frame_id']


def check_map(msg, sid):
    assert msg.header.stamp.sec == sid and msg.header.stamp.nanosec == 19000
    assert msg.header.frame_id == 'camera_optical_frame'
    assert msg.encoding == '32FC1' and (msg.height, msg.width) == (H, W)
    up = image_to_array(msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step,
                        msg.data)
    np.testing.assert_allclose(up, truth(), atol=0.05)


class Rig:
    """The node under test in a private Context, plus a publisher and output probes."""

    def __init__(self, **params):
        from slvs_phase.nodes.phase_decoder import PhaseDecoder
        self.peer = RosPeer('phase_decoder_test_peer')
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        self.node = PhaseDecoder(context=self.peer.context, parameter_overrides=overrides)
        self.peer.executor.add_node(self.node)
        self.pub = self.peer.node.create_publisher(FringeFrame, 'fringe/frames', RELIABLE)
        self.maps = TopicProbe(Image, 'phase/map', 10, peer=self.peer)
        self.mods = TopicProbe(Image, 'phase/modulation', qos_profile_sensor_data,
                               peer=self.peer)
        self.diags = TopicProbe(DiagnosticArray, 'phase/diagnostics', 10, peer=self.peer)
        self.peer.wait_for_subscribers(self.pub)
        self.peer.wait_for_publishers('/slvs/phase/map')

    def send(self, msgs):
        for m in msgs:
            self.pub.publish(m)

    def wait_map(self, sid, timeout=20.0):
        return self.maps.wait_for(lambda m: m.header.stamp.sec == sid, timeout,
                                  what=f'the map of sequence {sid}')

    def wait_diag(self, sid, level, timeout=20.0):
        def match(arr):
            st = arr.status[0]
            vals = {kv.key: kv.value for kv in st.values}
            return st.level == level and vals.get('sequence_id') == str(sid)
        return self.diags.wait_for(match, timeout, what=f'diagnostics of sequence {sid}')

    def close(self):
        self.peer.executor.remove_node(self.node)
        self.node.destroy_node()
        self.peer.close()


@pytest.fixture
def rig(request):
    # a sequence times out after 10 s of silence: a loaded CI machine delivered the frames
    # of one in-process burst 1.7 s apart; the timeout test asks for a short one
    r = Rig(sequence_timeout=getattr(request, 'param', 10.0))
    yield r
    r.close()


def test_good_sequences_give_maps_with_diagnostics(rig):
    rig.send(sequence(1))
    check_map(rig.wait_map(1), 1)
    diag = rig.wait_diag(1, DiagnosticStatus.OK)
    vals = {kv.key: kv.value for kv in diag.status[0].values}
    assert float(vals['valid_fraction']) == 1.0
    assert float(vals['decode_time_ms']) > 0 and float(vals['frame_time_ms']) > 0
    mod = rig.mods.wait_for(lambda m: m.header.stamp.sec == 1)
    m = image_to_array(mod.height, mod.width, mod.encoding, mod.is_bigendian, mod.step,
                       mod.data)
    np.testing.assert_allclose(m, 90.0, rtol=0.02)
    rig.send(sequence(2, dtype=np.uint16))            # mono16 too
    check_map(rig.wait_map(2), 2)


def hdr_member(sid, k, n, scale):
    """Sequence `sid` as exposure k of n: light x scale x a 0.3 .. 1 column ramp, clipped."""
    r = np.linspace(0.3, 1.0, W)
    f = np.clip(np.round(frames_of().astype(np.float64) * scale * r), 0, 255).astype(np.uint8)
    msgs = [frame_msg(sid, i, f[i]) for i in range(PS.count)]
    for m in msgs:
        m.exposure_time, m.exposure_index, m.exposure_count = 0.004 * scale, k, n
    return msgs


def test_hdr_capture_gives_one_fused_map_and_a_broken_member_drops_it(rig):
    # exposure 1 of 2 is dim, exposure 2 saturates the bright columns
    rig.send(hdr_member(40, 0, 2, 0.25) + hdr_member(41, 1, 2, 1.8))
    msg = rig.wait_map(41)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (41, 19000)   # the last one
    up = image_to_array(msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step,
                        msg.data)
    np.testing.assert_allclose(up, truth(), atol=0.5)    # frames re-quantised by the scale
    diag = rig.wait_diag(41, DiagnosticStatus.OK)
    vals = {kv.key: kv.value for kv in diag.status[0].values}
    assert vals['exposure_count'] == '2'
    counts = [int(c) for c in vals['exposure_pixels'].split()]
    assert sum(counts) == H * W and min(counts) > 0      # both exposures contributed
    assert float(vals['valid_fraction']) == 1.0
    # the second member loses a frame: no map for the capture, an 'hdr' diagnostic
    second = hdr_member(43, 1, 2, 1.8)
    rig.send(hdr_member(42, 0, 2, 0.25) + second[:5] + second[6:])
    rig.send(sequence(44))
    check_map(rig.wait_map(44), 44)
    diag = rig.wait_diag(42, DiagnosticStatus.ERROR)
    assert 'HDR capture of sequences 42..42' in diag.status[0].message
    assert [m.header.stamp.sec for m in rig.maps.messages] == [41, 44]


@pytest.mark.parametrize('kind', BROKEN_KINDS)
def test_broken_sequence_publishes_nothing_and_the_next_one_works(rig, kind):
    msgs, words = broken(kind, 10)
    rig.send(msgs)
    rig.send(sequence(11))
    check_map(rig.wait_map(11), 11)
    diag = rig.wait_diag(10, DiagnosticStatus.ERROR)
    assert words in diag.status[0].message, diag.status[0].message
    assert [m.header.stamp.sec for m in rig.maps.messages] == [11]


def test_interleaved_and_older_sequences_never_mix(rig):
    a, b = sequence(20), sequence(21)
    # sequence 20 is interrupted by 21; then the rest of 20 arrives late, and an older
    # sequence's frames arrive in the middle of 22
    rig.send(a[:8] + b + a[8:])
    check_map(rig.wait_map(21), 21)
    diag = rig.wait_diag(20, DiagnosticStatus.ERROR)
    assert 'sequence 21 began' in diag.status[0].message
    c, old = sequence(22), sequence(19, kind='garbage')
    rig.send(c[:10] + old[3:9] + c[10:])
    check_map(rig.wait_map(22), 22)
    assert sorted(m.header.stamp.sec for m in rig.maps.messages) == [21, 22]
    assert rig.node._counts['frames_ignored'] >= 12 + 6


def test_calibration_views_and_row_sets_are_ignored_and_the_next_map_comes(rig):
    """The guard: a calibration view (kind) or a row set (direction) is not decoded."""
    calib = sequence(30)
    for m in calib:
        m.kind = FringeFrame.KIND_CALIBRATION
    calib[0].pattern.direction = calib[1].pattern.direction = 2     # flat frames
    rows = sequence(31)
    for m in rows:
        m.pattern.direction = 1                                      # rows
    flat = sequence(32)
    flat[0].pattern.direction = 2
    unknown = sequence(33)
    for m in unknown:
        m.kind = 9
    before = rig.node._counts['frames_ignored']
    sent = 0
    # in bursts of one sequence: the subscription's history is bounded (KEEP_LAST)
    for burst in (calib, rows, flat[:1] + unknown):
        rig.send(burst)
        sent += len(burst)
        wait_until(lambda: rig.node._counts['frames_ignored'] - before >= sent, 10,
                   what=f'{sent} frames ignored')
    rig.send(sequence(34))
    check_map(rig.wait_map(34), 34)
    assert [m.header.stamp.sec for m in rig.maps.messages] == [34]
    assert rig.node._counts['frames_ignored'] - before == 3 * PS.count + 1
    assert rig.node._counts['dropped'] == 0


@pytest.mark.parametrize('rig', [1.0], indirect=True, ids=['timeout_1s'])
def test_incomplete_sequence_times_out(rig):
    rig.send(sequence(30)[:12])
    diag = rig.wait_diag(30, DiagnosticStatus.ERROR, timeout=10.0)
    assert 'no frame for' in diag.status[0].message
    rig.send(sequence(31))
    check_map(rig.wait_map(31), 31)
    assert [m.header.stamp.sec for m in rig.maps.messages] == [31]


@pytest.mark.parametrize('kind', ['black', 'saturated', 'garbage'])
def test_degenerate_frames_give_honest_maps(rig, kind):
    rig.send(sequence(40, kind=kind))
    msg = rig.wait_map(40)
    up = image_to_array(msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step,
                        msg.data)
    if kind != 'garbage':
        assert np.isnan(up).all()
    diag = rig.wait_diag(40, DiagnosticStatus.OK)
    vals = {kv.key: kv.value for kv in diag.status[0].values}
    key = {'black': 'low_modulation_pixels', 'saturated': 'saturated_pixels',
           'garbage': 'order_inconsistent_pixels'}[kind]
    assert int(vals[key]) > (H * W if kind != 'garbage' else H * W // 4) - 1
    rig.send(sequence(41))
    check_map(rig.wait_map(41), 41)


def test_oversized_claims_and_bad_stamps_are_dropped_and_the_next_map_comes(rig):
    # the fuzzer's findings: frames 0 claiming a 65535-step set (each cost 0.27-0.46 s and
    # 60 of them delayed the next map by 10 s), and a sequence stamped sec = 2^31 - 1,
    # nanosec = 2^32 - 1 (it came out as a map stamped sec = -2147483645)
    good = frames_of()
    flood = []
    for sid in range(100, 140):
        m = frame_msg(sid, 0, good[0])
        m.count, m.group_steps = 65535, [65532, 3]
        flood.append(m)
    stamped = sequence(140)
    for m in stamped:
        m.header.stamp.sec, m.header.stamp.nanosec = 2**31 - 1, 2**32 - 1
    rig.send(flood)                         # fewer than queue_depth: none is lost
    diag = rig.wait_diag(139, DiagnosticStatus.ERROR)
    assert 'claims a set of 65535 frames' in diag.status[0].message
    vals = {kv.key: kv.value for kv in diag.status[0].values}
    assert vals['dropped_limits'] == '40'
    rig.send(stamped + sequence(141))
    check_map(rig.wait_map(141), 141)
    diag = rig.wait_diag(140, DiagnosticStatus.ERROR)
    assert 'stamp nanosec 4294967295 is outside' in diag.status[0].message
    assert rig.node._assembler.drop_counts['stamp'] == 1
    assert [m.header.stamp.sec for m in rig.maps.messages] == [141]
    assert rig.node._counts['queue_overflows'] == 0


def test_parameters_are_validated():
    rig = Rig()
    try:
        node = rig.node
        ok = node.set_parameters([Parameter('min_modulation_dn', value=12.0)])[0]
        assert ok.successful
        bad = node.set_parameters([Parameter('order_tolerance', value=0.7)])[0]
        assert not bad.successful
        bad = node.set_parameters([Parameter('min_modulation_rel', value=1.5)])[0]
        assert not bad.successful
        bad = node.set_parameters([Parameter('backend', value='numpy')])[0]
        assert not bad.successful                                      # read-only
        assert node.get_parameter('min_modulation_dn').value == 12.0
        # the new threshold applies from the next sequence on
        rig.send(sequence(50))
        msg = rig.wait_map(50)
        assert msg.height == H
        diag = rig.wait_diag(50, DiagnosticStatus.OK)
        vals = {kv.key: kv.value for kv in diag.status[0].values}
        assert math.isclose(float(vals['thresholds_dn'].split()[-1]), 12.0)
    finally:
        rig.close()


@pytest.mark.process
def test_node_process_decodes_and_survives_bad_input():
    params = {'min_modulation_dn': 4.0, 'sequence_timeout': 2.0}
    with NodeProcess('slvs_phase', 'phase_decoder', params=params) as proc, \
            RosPeer('phase_decoder_process_test') as peer:
        pub = peer.node.create_publisher(FringeFrame, 'fringe/frames', RELIABLE)
        maps = TopicProbe(Image, 'phase/map', 10, peer=peer)
        diags = TopicProbe(DiagnosticArray, 'phase/diagnostics', 10, peer=peer)
        try:
            peer.wait_for_subscribers(pub, timeout=30.0)
            peer.wait_for_publishers('/slvs/phase/map', timeout=30.0)
            msgs, _ = broken('encoding', 60)
            for m in msgs + sequence(61) + broken('missing', 62)[0] + sequence(63):
                pub.publish(m)
            for sid in (61, 63):
                check_map(maps.wait_for(lambda m, s=sid: m.header.stamp.sec == s, 60.0), sid)
            for sid in (60, 62):
                diags.wait_for(lambda a, s=sid: a.status[0].level == DiagnosticStatus.ERROR
                               and f'sequence {s} dropped' in a.status[0].message, 30.0)
            assert sorted(m.header.stamp.sec for m in maps.messages) == [61, 63]
        except WaitTimeout:
            print(proc.output())
            raise
        finally:
            maps.close()
            diags.close()
        assert proc.stop() == 0, proc.output()
