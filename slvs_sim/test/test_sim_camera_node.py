"""sim_camera at process level: pattern requests, camera_info, twist motion and its timeout."""

import time

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe
from slvs_msgs.msg import PatternRequest, ServoFeatures
from slvs_phase.calibration import default_rig, rig_from_camera_info_fields, save_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_phase.ros.conversions import (
    image_fields_to_array as image_to_array, matrix_to_pose as pose_to_msg,
    pose_to_matrix as pose_from_msg)
from slvs_sim import ground_truth as gt
from slvs_sim.motion import integrate_twist
from slvs_sim.render import Renderer
from slvs_sim.scene import PipeScene

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
S0 = [0.03, 0.0, 0.5, 0.5, -0.2]


@pytest.fixture(scope='module')
def small_rig_file(tmp_path_factory):
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)            # 320 x 256: fast to render and send
    path = tmp_path_factory.mktemp('rig') / 'rig.yaml'
    save_rig(rig, path)
    return str(path), rig


def pose_of(msg):
    return pose_from_msg(msg.pose, 'test')


@pytest.mark.process
def test_pattern_requests_get_images_with_their_stamps(small_rig_file):
    path, rig = small_rig_file
    ps = default_pattern_set()
    params = {'rig_file': path, 'noise': False, 'initial_features': S0, 'initial_roll': 0.2}
    with NodeProcess('slvs_sim', 'sim_camera', params=params) as node, RosPeer() as peer:
        images = TopicProbe(Image, 'camera/image_raw', RELIABLE, peer=peer)
        cam_info = TopicProbe(CameraInfo, 'camera/camera_info', LATCHED, peer=peer)
        proj_info = TopicProbe(CameraInfo, 'projector/camera_info', LATCHED, peer=peer)
        pub = peer.node.create_publisher(PatternRequest, 'projector/pattern', RELIABLE)
        peer.wait_for_subscribers(pub, timeout=20.0)
        requests = []
        for p in ps.patterns()[8:13]:
            req = PatternRequest()
            req.header.stamp = Time(sec=100, nanosec=1000 * p.index)
            req.sequence_id, req.index, req.count = 7, p.index, ps.count
            fp = req.pattern
            fp.group, fp.period_px, fp.steps, fp.step = p.group, p.period_px, p.steps, p.step
            fp.phase_shift, fp.width_px, fp.height_px = p.phase_shift, ps.width, ps.height
            requests.append((req, p))
            pub.publish(req)
        got = images.wait_count(len(requests), timeout=20.0)
        assert [m.header.stamp for m in got] == [r.header.stamp for r, _ in requests]
        # noise-free images equal what the renderer makes of the same pose
        ref = Renderer(rig, PipeScene(), ps, noise=None)
        g = ref.geometry(pose_from_features(S0, 0.2))
        for m, (_, p) in zip(got, requests):
            assert m.encoding == 'mono8' and m.header.frame_id == rig.camera_frame
            img = image_to_array(m.height, m.width, m.encoding, m.is_bigendian, m.step, m.data)
            np.testing.assert_array_equal(img, ref.frame(g, p))
        ci, pi = cam_info.wait_for(timeout=10.0), proj_info.wait_for(timeout=10.0)
        back = rig_from_camera_info_fields(
            {'width': ci.width, 'height': ci.height, 'k': list(ci.k), 'd': list(ci.d),
             'frame_id': ci.header.frame_id},
            {'width': pi.width, 'height': pi.height, 'k': list(pi.k), 'd': list(pi.d),
             'p': list(pi.p)})
        np.testing.assert_allclose(back.p_T_c, rig.p_T_c, atol=1e-12)
        assert (ci.width, ci.height) == (320, 256)
        # a malformed request is refused without harm
        bad = PatternRequest()
        bad.pattern.period_px, bad.pattern.steps = -1.0, 2
        pub.publish(bad)
        pub.publish(requests[0][0])
        images.wait_count(len(requests) + 1, timeout=20.0)
        assert node.alive()
        assert node.stop() == 0


@pytest.mark.process
def test_twist_moves_the_camera_for_the_command_timeout(small_rig_file):
    path, rig = small_rig_file
    params = {'rig_file': path, 'initial_features': S0, 'cmd_timeout': 0.1,
              'integration_rate': 50.0}
    xi = np.array([0.02, -0.01, 0.03, 0.1, -0.2, 0.05])
    with NodeProcess('slvs_sim', 'sim_camera', params=params) as node, RosPeer() as peer:
        poses = TopicProbe(PoseStamped, 'sim/camera_pose', RELIABLE, peer=peer)
        truth = TopicProbe(ServoFeatures, 'sim/ground_truth', RELIABLE, peer=peer)
        T0 = pose_of(poses.wait_for(timeout=20.0))
        np.testing.assert_allclose(gt.features(gt.camera_pipe_pose(T0, np.eye(4))), S0,
                                   atol=1e-9)
        pub = peer.node.create_publisher(Twist, 'cmd_vel', 10)
        peer.wait_for_subscribers(pub)
        cmd = Twist()
        (cmd.linear.x, cmd.linear.y, cmd.linear.z,
         cmd.angular.x, cmd.angular.y, cmd.angular.z) = (float(v) for v in xi)
        start = len(poses.messages)
        nan_cmd = Twist()
        nan_cmd.linear.x = float('nan')
        # the node's subscription may match this publisher after the publisher matched it
        # (what is sent before is lost to it): NaN Twists (refused with a warning, never
        # moving) until the node says it ignored one, then the one real Twist
        peer.publish_until(pub, nan_cmd, lambda: 'cmd_vel ignored' in node.output(),
                           what='sim_camera refusing a NaN Twist')
        pub.publish(cmd)
        expect = integrate_twist(T0, xi, 0.1)

        def at_expected(m):
            return np.allclose(pose_of(m), expect, atol=1e-7)
        poses.wait_for(at_expected, timeout=10.0, start=start, what='the pose after 0.1 s')
        # the timeout stopped it: the next five poses stay there
        n = len(poses.messages)
        later = poses.wait_count(n + 5, timeout=10.0)[n:]
        assert all(at_expected(m) for m in later)
        assert 'cmd_vel ignored' in node.output()
        s = truth.wait_for(lambda m: m.header.stamp == later[-1].header.stamp, timeout=10.0)
        assert s.valid
        np.testing.assert_allclose([s.x_o, s.y_s, s.z_o, s.u, s.w],
                                   gt.features(gt.camera_pipe_pose(expect, np.eye(4))),
                                   atol=1e-9)
        # placing the camera
        target = gt.world_camera_pose(np.eye(4), pose_from_features(
            [0.05, 0.0, 0.45, 0.8, 1.0]))
        place = PoseStamped()
        pose_to_msg(target, place.pose)
        setp = peer.node.create_publisher(PoseStamped, 'sim/set_camera_pose', 10)
        peer.wait_for_subscribers(setp)
        peer.publish_until(setp, place, lambda: any(
            np.allclose(pose_of(m), target, atol=1e-9) for m in poses.messages[-5:]),
            what='the placed pose')
        assert node.stop() == 0


@pytest.mark.process
def test_flange_pose_drives_the_camera(small_rig_file):
    path, rig = small_rig_file
    params = {'rig_file': path, 'motion_source': 'flange_pose'}
    with NodeProcess('slvs_sim', 'sim_camera', params=params) as node, RosPeer() as peer:
        poses = TopicProbe(PoseStamped, 'sim/camera_pose', RELIABLE, peer=peer)
        pub = peer.node.create_publisher(PoseStamped, 'sim/flange_pose', 10)
        peer.wait_for_subscribers(pub, timeout=20.0)
        w_T_e = gt.world_camera_pose(np.eye(4), pose_from_features(S0, 0.5))
        msg = PoseStamped()
        pose_to_msg(w_T_e, msg.pose)
        peer.publish_until(pub, msg, lambda: any(
            np.allclose(pose_of(m), w_T_e @ rig.e_T_c, atol=1e-9) for m in poses.messages[-5:]),
            what='camera = flange e_T_c')
        assert node.stop() == 0


def _requests(ps, sequence_id, indices):
    out = []
    for p in (ps.patterns()[k] for k in indices):
        req = PatternRequest()
        req.header.stamp = Time(sec=200, nanosec=1000 * p.index)
        req.sequence_id, req.index, req.count = sequence_id, p.index, ps.count
        fp = req.pattern
        fp.group, fp.period_px, fp.steps, fp.step = p.group, p.period_px, p.steps, p.step
        fp.phase_shift, fp.width_px, fp.height_px = p.phase_shift, ps.width, ps.height
        out.append(req)
    return out


@pytest.mark.process
@pytest.mark.parametrize('frame_rate', [20.0, 10000.0])
def test_frames_are_paced_at_the_camera_frame_rate(small_rig_file, frame_rate):
    """Frame k of a sequence arrives no earlier than its first request + k / frame_rate.

    All ten requests are sent at once, so only the pacing spaces the images (a lower bound
    on the arrival times, which load cannot break); at 10 kHz the renderer cannot keep up
    and says so, once (at 20 Hz it may too, under load: not checked).
    """
    path, rig = small_rig_file
    ps = default_pattern_set()
    params = {'rig_file': path, 'noise': False, 'frame_rate': frame_rate}
    with NodeProcess('slvs_sim', 'sim_camera', params=params) as node, RosPeer() as peer:
        images = TopicProbe(Image, 'camera/image_raw', RELIABLE, peer=peer)
        pub = peer.node.create_publisher(PatternRequest, 'projector/pattern', RELIABLE)
        peer.wait_for_subscribers(pub, timeout=20.0)
        reqs = _requests(ps, 5, range(10))
        t0 = time.monotonic()
        for req in reqs:
            pub.publish(req)
        got = images.wait_count(len(reqs), timeout=30.0)
        assert [m.header.stamp for m in got] == [r.header.stamp for r in reqs]
        for k, t in enumerate(images.stamps[:len(reqs)]):
            assert t - t0 >= k / frame_rate - 1e-3, f'frame {k} {t - t0:.4f} s after start'
        if frame_rate > 1000.0:
            assert node.output().count('cannot keep') == 1
        assert node.stop() == 0
