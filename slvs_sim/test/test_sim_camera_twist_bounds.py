"""sim_camera keeps its pose and runs on on finite but huge Twists (issue 17's fuzz finding).

A Twist with components of 1e300 or 1.7e308 made the pose integration overflow: the node
exited with status 1 and the pose was lost. Now such a Twist is dropped with a warning
(bounds MAX_TWIST_LINEAR_SPEED, MAX_TWIST_ANGULAR_SPEED) and the next valid one moves the
camera exactly as before.
"""

from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.ros.conversions import array_to_twist, pose_to_matrix
from slvs_sim.motion import integrate_twist
from slvs_sim.nodes.sim_camera import (MAX_TWIST_ANGULAR_SPEED, MAX_TWIST_LINEAR_SPEED,
                                       twist_from_msg)

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
HUGE = [[1e300, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1.7e308], [1.7e308] * 6,
        [MAX_TWIST_LINEAR_SPEED * 1.01, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, MAX_TWIST_ANGULAR_SPEED * 1.01, 0], [float('inf'), 0, 0, 0, 0, 0]]


@pytest.mark.parametrize('xi', HUGE)
def test_twists_beyond_the_bounds_are_refused(xi):
    with pytest.raises(ValueError, match='twist'):
        twist_from_msg(array_to_twist(xi))


def test_twists_within_the_bounds_pass_unchanged():
    xi = np.array([MAX_TWIST_LINEAR_SPEED, 0, 0, 0, 0, MAX_TWIST_ANGULAR_SPEED]) * 0.999
    np.testing.assert_array_equal(twist_from_msg(array_to_twist(xi)), xi)


@pytest.mark.process
def test_huge_twists_leave_the_node_running_and_its_pose_intact(tmp_path):
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)
    path = tmp_path / 'rig.yaml'
    save_rig(rig, path)
    params = {'rig_file': str(path), 'cmd_timeout': 0.1, 'integration_rate': 50.0}
    xi = np.array([0.02, -0.01, 0.03, 0.1, -0.2, 0.05])
    with NodeProcess('slvs_sim', 'sim_camera', params=params) as node, RosPeer() as peer:
        poses = TopicProbe(PoseStamped, 'sim/camera_pose', RELIABLE, peer=peer)
        T0 = pose_to_matrix(poses.wait_for(timeout=30.0).pose)
        pub = peer.node.create_publisher(Twist, 'cmd_vel', 10)
        peer.wait_for_subscribers(pub)
        for bad in HUGE:
            pub.publish(array_to_twist(bad))
        start = len(poses.messages)
        later = poses.wait_count(start + 5, timeout=10.0)[start:]
        for m in later:                           # the huge twists did not move it
            np.testing.assert_allclose(pose_to_matrix(m.pose), T0, atol=1e-12)
        assert node.alive()
        pub.publish(array_to_twist(xi))
        expect = integrate_twist(T0, xi, 0.1)
        poses.wait_for(lambda m: np.allclose(pose_to_matrix(m.pose), expect, atol=1e-7),
                       timeout=10.0, start=start, what='the pose after a valid twist')
        assert node.output().count('cmd_vel ignored') == len(HUGE)
        assert node.stop() == 0, node.output()
