"""sim_egm_robot as a process: EGM packets out, sim/flange_pose, MoveL via sim/move_flange."""

import socket
import time

from abb_robot_client._egm_protobuf import egm_pb2
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe

pytestmark = pytest.mark.process


def _pose_msg(xyz, q_xyzw):
    m = PoseStamped()
    m.header.frame_id = 'world'
    m.pose.position.x, m.pose.position.y, m.pose.position.z = xyz
    o = m.pose.orientation
    o.x, o.y, o.z, o.w = q_xyzw
    return m


class PacketReader:
    """The PC's end of the EGM link in the test: every EgmRobot packet, in arrival order."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(('127.0.0.1', 0))
        self.port = self.sock.getsockname()[1]

    def wait_for(self, predicate, timeout, what):
        """Block until a packet satisfies `predicate` (return it) or `timeout` s pass."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f'no {what} within {timeout} s')
            self.sock.settimeout(remaining)
            try:
                data = self.sock.recvfrom(65536)[0]
            except socket.timeout:
                continue
            m = egm_pb2.EgmRobot()
            m.ParseFromString(data)
            if predicate(m):
                return m

    def drain(self):
        """Drop every packet queued so far."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(65536)
        except BlockingIOError:
            pass
        finally:
            self.sock.setblocking(True)

    def close(self):
        self.sock.close()


def test_emulator_node_streams_egm_and_moves_the_flange():
    pc = PacketReader()                                        # plays egm_bridge
    params = {'bridge_port': pc.port,
              'initial_pose_from': 'flange_pose',
              'initial_flange_pose': [0.5, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0],
              'move_linear_speed': 0.2, 'move_angular_speed': 1.0}
    stopped = egm_pb2.EgmMCIState.MCI_STOPPED
    running = egm_pb2.EgmMCIState.MCI_RUNNING
    try:
        with NodeProcess('slvs_sim', 'sim_egm_robot', params) as robot, RosPeer() as peer:
            pc.wait_for(lambda m: m.feedBack.cartesian.pos.x == pytest.approx(500.0)
                        and m.feedBack.cartesian.orient.u1 == pytest.approx(1.0), 20.0,
                        'EgmRobot packet at the start pose')
            probe = TopicProbe(PoseStamped, 'sim/flange_pose', peer=peer)
            probe.wait_for(lambda m: m.pose.position.x == pytest.approx(0.5), timeout=10.0)
            pub = peer.node.create_publisher(PoseStamped, 'sim/move_flange', 10)
            peer.wait_for_subscribers(pub)
            pc.drain()
            pub.publish(_pose_msg((0.5, 0.05, 0.4), (1.0, 0.0, 0.0, 0.0)))   # 50 mm: 0.25 s
            # every packet is read in order: during the MoveL the controller streams with
            # EGM stopped (about 60 packets at 250 Hz) ...
            pc.wait_for(lambda m: m.mciState.state == stopped
                        and 1.0 < m.feedBack.cartesian.pos.y < 49.0, 10.0,
                        'packet sent mid-MoveL')
            # ... then stopped at the target, and a new session starts there
            pc.wait_for(lambda m: m.mciState.state == stopped
                        and m.feedBack.cartesian.pos.y == pytest.approx(50.0), 10.0,
                        'stopped packet at the MoveL target')
            m = pc.wait_for(lambda m: m.mciState.state == running, 10.0,
                            'running session after the MoveL')
            assert m.feedBack.cartesian.pos.y == pytest.approx(50.0)
            probe.wait_for(lambda m: np.isclose(m.pose.position.y, 0.05), timeout=10.0)
            probe.close()
            assert robot.stop() == 0, robot.output()
            assert 'MoveL done' in robot.output()
    finally:
        pc.close()


def test_default_start_puts_the_camera_at_the_paper_initial_features():
    from scipy.spatial.transform import Rotation
    from slvs_phase.calibration import default_rig
    from slvs_sim import ground_truth
    with NodeProcess('slvs_sim', 'sim_egm_robot', {'bridge_port': 9}) as robot, \
            TopicProbe(PoseStamped, 'sim/flange_pose') as probe:
        m = probe.wait_for(timeout=20.0).pose
        w_T_e = np.eye(4)
        w_T_e[:3, :3] = Rotation.from_quat([m.orientation.x, m.orientation.y,
                                            m.orientation.z, m.orientation.w]).as_matrix()
        w_T_e[:3, 3] = [m.position.x, m.position.y, m.position.z]
        c_T_pipe = np.linalg.inv(w_T_e @ default_rig().e_T_c)
        np.testing.assert_allclose(ground_truth.features(c_T_pipe), [0.03, 0.0, 0.5, 0.5, -0.2],
                                   atol=1e-9)
        assert robot.stop() == 0, robot.output()
