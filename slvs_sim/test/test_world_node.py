"""sim_camera with a world: the realistic images and the robot's reached flange pose."""

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe
from slvs_msgs.msg import PatternRequest
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_phase.ros.conversions import (
    image_fields_to_array as image_to_array, matrix_to_pose as pose_to_msg,
    pose_to_matrix as pose_from_msg)
from slvs_sim import ground_truth as gt
from slvs_sim.render import Renderer
from slvs_sim.robot_model import RobotModel
from slvs_sim.scene import PipeScene
from slvs_sim.world import load_world

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
S0 = [0.03, 0.0, 0.5, 0.5, -0.2]


@pytest.mark.process
def test_sim_camera_renders_the_world_from_the_reached_flange(tmp_path):
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)                # 320 x 256
    path = tmp_path / 'rig.yaml'
    save_rig(rig, path)
    world = load_world('realistic')
    robot = RobotModel(world.robot)
    w_T_e = gt.world_camera_pose(np.eye(4), pose_from_features(S0)) \
        @ np.linalg.inv(rig.e_T_c)
    params = {'rig_file': str(path), 'noise': False, 'world': 'realistic',
              'motion_source': 'flange_pose'}
    with NodeProcess('slvs_sim', 'sim_camera', params=params), RosPeer() as peer:
        poses = TopicProbe(PoseStamped, 'sim/camera_pose', RELIABLE, peer=peer)
        images = TopicProbe(Image, 'camera/image_raw', RELIABLE, peer=peer)
        flange = peer.node.create_publisher(PoseStamped, 'sim/flange_pose', RELIABLE)
        pub = peer.node.create_publisher(PatternRequest, 'projector/pattern', RELIABLE)
        peer.wait_for_subscribers(flange, timeout=20.0)
        msg = PoseStamped()
        msg.header.frame_id = 'world'
        pose_to_msg(w_T_e, msg.pose)
        expect = robot.reached(w_T_e) @ rig.e_T_c          # the mean reached camera pose

        def close(m):
            T = pose_from_msg(m.pose, 'test')
            return np.linalg.norm(T[:3, 3] - expect[:3, 3]) < 2e-5

        # the same flange pose again until the camera is there (RosPeer.publish_until)
        got = peer.publish_until(flange, msg, lambda: next(
            (m for m in poses.messages[-5:] if close(m)), None), timeout=20.0)
        w_T_c = pose_from_msg(got.pose, 'test')
        # the camera is off the commanded pose by the absolute error (~0.4 mm), not by more
        # than the repeatability around the reached one
        off = np.linalg.norm(w_T_c[:3, 3] - (w_T_e @ rig.e_T_c)[:3, 3])
        assert 5e-5 < off < 2e-3
        # and the images are the realistic world's at that pose (flicker at the stamp time)
        ps = default_pattern_set()
        p = ps.patterns()[4]
        req = PatternRequest()
        req.header.stamp = Time(sec=200, nanosec=5000)
        req.sequence_id, req.index, req.count = 1, p.index, ps.count
        fp = req.pattern
        fp.group, fp.period_px, fp.steps, fp.step = p.group, p.period_px, p.steps, p.step
        fp.phase_shift, fp.width_px, fp.height_px = p.phase_shift, ps.width, ps.height
        peer.wait_for_subscribers(pub, timeout=20.0)
        m = peer.publish_until(pub, req, lambda: images.messages[0] if images.messages
                               else None, timeout=60.0, interval=1.0)
        img = image_to_array(m.height, m.width, m.encoding, m.is_bigendian, m.step, m.data)
        ref = Renderer(rig, world.apply_to_scene(PipeScene()), ps, noise=None,
                       radiometry=world.radiometry, optics=world.optics)
        g = ref.geometry(gt.camera_pipe_pose(w_T_c, np.eye(4)))
        want = ref.frame(g, p, time_s=200.000005)
        # the node renders the pose it integrated (published to ~1e-9 m): allow 1 DN
        assert np.mean(np.abs(img.astype(int) - want.astype(int)) <= 1) > 0.995
