"""feature_extractor and the modulation map: the sub-pixel seam over the middleware and in-process.

One FeatureExtractor and a peer node in a private rclpy Context (run it inside a network
namespace: COMMON.md). The peer publishes phase/map and phase/modulation decoded from a
slvs_sim render (pixel-area integration on) at u = w = 0, where the edge seam and the
binary centroid differ by a few hundredths of a mm: the node's y_s must be the core's edge
seam when the modulation of the same stamp comes, and the core's binary seam, with the
reason, when it does not come, has another stamp, size or encoding.
"""

import functools
import threading

import numpy as np
import pytest

from slvs_bringup.rosutil import spin_until_shutdown
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.decode import decode
from slvs_phase.extraction import extract
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_phase.ros.conversions import array_to_image

rclpy = pytest.importorskip('rclpy')
testing = pytest.importorskip('slvs_bringup.testing')
sim = pytest.importorskip('slvs_sim.render')
from slvs_sim.scene import PipeScene  # noqa: E402

RIG = default_rig(4)
FRAME = 'camera_optical_frame'


@functools.lru_cache(maxsize=None)
def decoded():
    ps = default_pattern_set()
    ren = sim.Renderer(RIG, PipeScene(), ps, noise=sim.Noise(),
                       optics=sim.Optics(supersampling=8, subsample_rooks=True))
    T = pose_from_features((0.05, 0.2e-3, 0.45, 0.0, 0.0), 0.0)
    d = decode(ren.frames(ren.geometry(T), np.random.default_rng(3)), ps)
    return d.up, d.modulation


class Graph:
    """The extractor under test and a peer node, spun by one executor thread."""

    def __init__(self, tmp_path, **params):
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image
        from slvs_msgs.msg import ServoFeatures
        from slvs_phase.nodes.feature_extractor import FeatureExtractor
        path = str(tmp_path / 'rig.yaml')
        save_rig(RIG, path)
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        overrides = [Parameter('calibration_file', value=path)] + [
            Parameter(k, value=v) for k, v in params.items()]
        self.node = FeatureExtractor(context=self.context, parameter_overrides=overrides)
        self.peer = rclpy.create_node('modulation_test_peer', namespace='slvs',
                                      context=self.context)
        self.map_pub = self.peer.create_publisher(
            Image, 'phase/map', QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        self.mod_pub = self.peer.create_publisher(
            Image, 'phase/modulation',
            QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        self.cond = threading.Condition()
        self.features = []

        def on_features(m):
            with self.cond:
                self.features.append(m)
                self.cond.notify_all()
        self.peer.create_subscription(ServoFeatures, 'features', on_features,
                                      QoSProfile(depth=20,
                                                 reliability=ReliabilityPolicy.RELIABLE))
        self.executor = MultiThreadedExecutor(num_threads=3, context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        self.thread = threading.Thread(target=spin_until_shutdown,
                                       args=(self.executor, self.context), daemon=True)
        self.thread.start()

    def wait(self, pred, timeout, what):
        with self.cond:
            if not self.cond.wait_for(pred, timeout):
                raise AssertionError(f'timed out waiting for {what}')

    def features_of(self, sec, timeout=60.0):
        def found():
            return any(m.header.stamp.sec == sec for m in self.features)
        self.wait(found, timeout, f'features of stamp {sec}')
        with self.cond:
            return next(m for m in self.features if m.header.stamp.sec == sec)

    def send(self, sec, up, mod=None, mod_sec=None, encoding='32FC1'):
        if mod is not None:
            self.mod_pub.publish(array_to_image(np.asarray(mod), (mod_sec or sec) * 10**9,
                                                FRAME, encoding=encoding))
        self.map_pub.publish(array_to_image(up.astype(np.float32), sec * 10**9, FRAME))
        return self.features_of(sec)

    def close(self):
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(10)
        self.node.destroy_node()
        self.peer.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def graph(tmp_path):
    g = Graph(tmp_path, seam_modulation_wait=1.0)
    yield g
    g.close()


def until(pred, timeout, what):
    testing.wait_until(pred, timeout, what=what)


def test_modulation_paired_by_stamp_gives_the_edge_seam(graph):
    up, mod = decoded()
    edges = extract(up, RIG, modulation=mod)
    binary = extract(up, RIG)
    assert edges.seam_method == 'edges' and binary.seam_method == 'binary'
    assert abs(edges.s[1] - binary.s[1]) > 0.02e-3      # the test can tell them apart
    until(lambda: graph.map_pub.get_subscription_count() > 0, 30, 'phase/map matched')
    until(lambda: graph.mod_pub.get_subscription_count() > 0, 30, 'phase/modulation matched')
    ok = []
    for sec in range(2, 12):             # best effort: a lost 1 MB message gets a resend
        f = graph.send(sec, up, mod)
        if graph.node.seam_fallback == '':
            ok.append(f)
            break
    assert ok, graph.node.seam_fallback
    assert ok[0].valid and abs(ok[0].y_s - edges.s[1]) < 1e-9
    # a modulation of another stamp: binary, after the bounded wait
    f = graph.send(20, up, mod, mod_sec=19)
    assert abs(f.y_s - binary.s[1]) < 1e-9
    assert "map's stamp" in graph.node.seam_fallback, graph.node.seam_fallback
    # another size and another encoding: binary with the reason, the node carries on
    f = graph.send(21, up, mod[:-4])
    assert f.valid and abs(f.y_s - binary.s[1]) < 1e-9
    assert 'shape' in graph.node.seam_fallback or "map's stamp" in graph.node.seam_fallback
    f = graph.send(22, up, np.clip(mod, 0, 255).astype(np.uint8), encoding='mono8')
    assert f.valid and abs(f.y_s - binary.s[1]) < 1e-9
    assert 'refused' in graph.node.seam_fallback or "map's stamp" in graph.node.seam_fallback


def test_in_process_map_brings_its_modulation(graph):
    from slvs_phase.nodes import intra_process as ip
    up, mod = decoded()
    edges = extract(up, RIG, modulation=mod)
    topic = graph.node._map_sub.topic_name
    n, errors = ip.deliver(graph.context, topic, ip.LocalImage(5 * 10**9, FRAME, up, mod))
    assert n == 1 and not errors
    f = graph.features_of(5)
    assert f.valid and abs(f.y_s - edges.s[1]) < 1e-9
    assert graph.node.seam_fallback == ''
    # a composed decoder would build no modulation Image for this node's subscription
    assert ip.middleware_subscribers(graph.mod_pub, graph.context) == 0
    ip.deliver(graph.context, topic, ip.LocalImage(6 * 10**9, FRAME, up))
    f = graph.features_of(6)
    assert abs(f.y_s - extract(up, RIG).s[1]) < 1e-9
    assert 'without its modulation' in graph.node.seam_fallback


@pytest.mark.process
def test_node_process_pairs_the_modulation_across_processes(tmp_path):
    """feature_extractor started as `ros2 run` would: map and modulation from another process."""
    from sensor_msgs.msg import Image
    from slvs_msgs.msg import ServoFeatures
    up, mod = decoded()
    edges, binary = extract(up, RIG, modulation=mod), extract(up, RIG)
    path = str(tmp_path / 'rig.yaml')
    save_rig(RIG, path)
    with testing.NodeProcess('slvs_phase', 'feature_extractor',
                             params={'calibration_file': path,
                                     'seam_modulation_wait': 1.0}) as proc, \
            testing.RosPeer() as peer:
        feats = testing.TopicProbe(ServoFeatures, 'features', peer=peer)
        pub = peer.node.create_publisher(Image, 'phase/map', 2)
        mod_pub = peer.node.create_publisher(Image, 'phase/modulation', 2)
        peer.wait_for_subscribers(pub, timeout=60.0)
        peer.wait_for_subscribers(mod_pub, timeout=60.0)
        got = None
        for sec in range(1, 11):          # best effort: a lost 1 MB message gets a resend
            mod_pub.publish(array_to_image(mod, sec * 10**9, FRAME))
            pub.publish(array_to_image(up.astype(np.float32), sec * 10**9, FRAME))
            f = feats.wait_for(lambda m, sec=sec: m.header.stamp.sec == sec, timeout=60.0)
            assert f.valid, f.reason
            if abs(f.y_s - edges.s[1]) < 1e-9:
                got = sec
                break
            assert abs(f.y_s - binary.s[1]) < 1e-9
        assert got is not None, proc.output()[-2000:]
        # no modulation for a map: the binary seam, and the reason in the log once
        pub.publish(array_to_image(up.astype(np.float32), 50 * 10**9, FRAME))
        f = feats.wait_for(lambda m: m.header.stamp.sec == 50, timeout=60.0)
        assert f.valid and abs(f.y_s - binary.s[1]) < 1e-9
        logged = 'binary seam (not sub-pixel): no phase/modulation with the map'
        testing.wait_until(lambda: logged in proc.output(), 30.0, what='the fallback logged')
        assert 'sub-pixel seam: gap edges in the modulation map (phase/modulation)' \
            in proc.output()


def test_seam_modulation_off_keeps_the_binary_seam(tmp_path):
    g = Graph(tmp_path, seam_modulation=False)
    try:
        up, mod = decoded()
        until(lambda: g.map_pub.get_subscription_count() > 0, 30, 'phase/map matched')
        f = g.send(3, up, mod)
        assert abs(f.y_s - extract(up, RIG).s[1]) < 1e-9
        assert g.node._mod_sub is None and g.mod_pub.get_subscription_count() == 0
    finally:
        g.close()


def test_pairing_takes_by_stamp_and_stops_waiting_after_misses():
    from slvs_phase.nodes.feature_extractor import ModulationPairing
    up, mod = decoded()
    pairing = ModulationPairing()
    pairing.add(7 * 10**9, FRAME, array_to_image(mod, 7 * 10**9, FRAME))
    got, why = pairing.take(7 * 10**9, FRAME, 0.0)
    assert why == '' and np.array_equal(got, mod)
    got, why = pairing.take(7 * 10**9, FRAME, 0.0)          # taken once only
    assert got is None and "map's stamp" in why
    for _ in range(ModulationPairing.MAX_MISSES - 1):
        assert pairing.take(8 * 10**9, FRAME, 0.0)[0] is None
    got, why = pairing.take(8 * 10**9, FRAME, 1.0)
    assert got is None and 'not waiting' in why
    # a late modulation message resumes the waiting
    pairing.add(9 * 10**9, 'other_frame', array_to_image(mod, 9 * 10**9, 'other_frame'))
    assert "map's stamp and frame" in pairing.take(9 * 10**9, FRAME, 0.0)[1]
    pairing.add(10 * 10**9, FRAME, array_to_image(mod[:, :, None].view(np.uint8)[..., 0],
                                                  10 * 10**9, FRAME))
    got, why = pairing.take(10 * 10**9, FRAME, 0.0)
    assert got is None and 'refused' in why
