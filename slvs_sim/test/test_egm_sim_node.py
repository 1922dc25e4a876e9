"""sim_egm_robot as a process: EGM packets out, sim/flange_pose, MoveL via sim/move_flange."""

import socket

from abb_robot_client._egm_protobuf import egm_pb2
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe, wait_until

pytestmark = pytest.mark.process


def _pose_msg(xyz, q_xyzw):
    m = PoseStamped()
    m.header.frame_id = 'world'
    m.pose.position.x, m.pose.position.y, m.pose.position.z = xyz
    o = m.pose.orientation
    o.x, o.y, o.z, o.w = q_xyzw
    return m


def test_emulator_node_streams_egm_and_moves_the_flange():
    pc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # plays egm_bridge
    pc.bind(('127.0.0.1', 0))
    pc.settimeout(0.5)
    params = {'bridge_port': pc.getsockname()[1],
              'initial_flange_pose': [0.5, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0],
              'move_linear_speed': 0.2, 'move_angular_speed': 1.0}
    latest = {}

    def poll():
        try:
            m = egm_pb2.EgmRobot()
            m.ParseFromString(pc.recvfrom(65536)[0])
            latest['msg'] = m
            return m
        except socket.timeout:
            return None

    try:
        with NodeProcess('slvs_sim', 'sim_egm_robot', params) as robot, RosPeer() as peer:
            first = wait_until(poll, 20.0, what='an EgmRobot packet')
            assert first.feedBack.cartesian.pos.x == pytest.approx(500.0)
            assert first.feedBack.cartesian.orient.u1 == pytest.approx(1.0)
            probe = TopicProbe(PoseStamped, 'sim/flange_pose', peer=peer)
            probe.wait_for(lambda m: m.pose.position.x == pytest.approx(0.5), timeout=10.0)
            pub = peer.node.create_publisher(PoseStamped, 'sim/move_flange', 10)
            peer.wait_for_subscribers(pub)
            pub.publish(_pose_msg((0.5, 0.05, 0.4), (1.0, 0.0, 0.0, 0.0)))   # 50 mm: 0.25 s
            # during the MoveL the controller streams with EGM stopped ...
            wait_until(lambda: (m := poll()) is not None and
                       m.mciState.state == egm_pb2.EgmMCIState.MCI_STOPPED
                       and 1.0 < m.feedBack.cartesian.pos.y < 49.0, 10.0,
                       what='a packet sent mid-MoveL')
            # ... and a new session starts where it ended
            wait_until(lambda: (m := poll()) is not None and
                       m.mciState.state == egm_pb2.EgmMCIState.MCI_RUNNING
                       and m.feedBack.cartesian.pos.y == pytest.approx(50.0), 10.0,
                       what='a running session at the MoveL target')
            probe.wait_for(lambda m: np.isclose(m.pose.position.y, 0.05), timeout=10.0)
            probe.close()
            assert robot.stop() == 0, robot.output()
            assert 'MoveL done' in robot.output()
    finally:
        pc.close()
