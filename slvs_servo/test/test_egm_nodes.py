"""egm_bridge and sim_egm_robot as processes: cmd_vel in, robot state out, clean shutdown."""

import math
import socket
import time

from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe
from slvs_msgs.msg import EgmStatus

pytestmark = pytest.mark.process

E_T_C = [0.05, -0.02, 0.12, *Rotation.from_rotvec([0.4, -0.6, 0.9]).as_quat().tolist()]
START = [0.6, -0.1, 0.35, *Rotation.from_rotvec([2.5, 0.3, -0.4]).as_quat().tolist()]


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _matrix(pose):
    T = np.eye(4)
    o, p = pose.orientation, pose.position
    T[:3, :3] = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def test_bridge_and_emulator_nodes_servo_and_report():
    port = _free_port()
    bridge = NodeProcess('slvs_servo', 'egm_bridge', {
        'port': port, 'e_T_c': E_T_C, 'state_rate': 50.0, 'status_rate': 10.0})
    robot = NodeProcess('slvs_sim', 'sim_egm_robot', {
        'bridge_port': port, 'initial_pose_from': 'flange_pose', 'initial_flange_pose': START})
    with bridge, robot, RosPeer() as peer:
        flange = TopicProbe(PoseStamped, 'sim/flange_pose', peer=peer)
        pose = TopicProbe(PoseStamped, 'robot/pose', peer=peer)
        joints = TopicProbe(JointState, 'robot/joint_states', peer=peer)
        status = TopicProbe(EgmStatus, 'robot/egm_status', peer=peer)
        status.wait_for(lambda m: m.connected and m.mci_state == 3, timeout=20.0,
                        what='a connected EGM session')
        start = _matrix(flange.wait_for(timeout=10.0).pose)
        np.testing.assert_allclose(start[:3, 3], START[:3], atol=1e-9)
        pub = peer.node.create_publisher(Twist, 'cmd_vel', 10)
        peer.wait_for_subscribers(pub)
        twist = Twist()
        twist.linear.x = 0.01                       # 10 mm/s along the camera x axis
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            pub.publish(twist)
            time.sleep(0.02)
        e_T_c = np.eye(4)
        e_T_c[:3, :3] = Rotation.from_quat(E_T_C[3:]).as_matrix()
        e_T_c[:3, 3] = E_T_C[:3]
        cam_x = (start @ e_T_c)[:3, 0]

        def moved(m):
            d = _matrix(m.pose)[:3, 3] - start[:3, 3]
            return np.linalg.norm(d) > 0.004 and float(d @ cam_x) > 0.99 * np.linalg.norm(d)
        flange.wait_for(moved, timeout=5.0, start=0, what='the flange moving along camera x')
        # robot/pose follows the emulator's flange, in SI
        last = flange.wait_for(lambda m: True, start=len(flange.messages) - 1)
        pose.wait_for(lambda m: np.allclose(_matrix(m.pose), _matrix(last.pose), atol=1e-4)
                      and m.header.frame_id == 'world', timeout=5.0,
                      what='robot/pose equal to sim/flange_pose')
        js = joints.wait_for(timeout=5.0)
        np.testing.assert_allclose(js.position, np.radians([0, 0, 0, 0, 30, 0]))
        st = status.wait_for(lambda m: m.packets_sent > 100, timeout=5.0)
        assert st.rapid_running and st.motors_on and st.packets_malformed == 0
        assert 0.0 <= st.latency < 0.05 and 0.003 < st.cycle_time < 0.008
        assert math.isfinite(st.latency)
        for probe in (flange, pose, joints, status):
            probe.close()
    assert bridge.stop() == 0, bridge.output()
    assert robot.stop() == 0, robot.output()


def test_bridge_rejects_bad_limits_at_runtime_and_ignores_bad_twists():
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    port = _free_port()
    with NodeProcess('slvs_servo', 'egm_bridge', {'port': port}) as bridge, RosPeer() as peer:
        client = peer.node.create_client(SetParameters, 'egm_bridge/set_parameters')

        def set_param(name, value):
            p = Parameter(name=name, value=ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=value))
            return peer.call(client, SetParameters.Request(parameters=[p]),
                             timeout=20.0).results[0]
        bad = set_param('workspace_half_extent', [0.1, 0.1])
        assert not bad.successful and 'workspace_half_extent' in bad.reason
        assert set_param('workspace_half_extent', [0.02, 0.02, 0.03]).successful
        pub = peer.node.create_publisher(Twist, 'cmd_vel', 10)
        peer.wait_for_subscribers(pub)
        twist = Twist()
        twist.linear.x = math.nan
        pub.publish(twist)
        probe = TopicProbe(EgmStatus, 'robot/egm_status', peer=peer)
        probe.wait_count(2, timeout=10.0)
        assert bridge.alive()
        probe.close()
        assert bridge.stop() == 0, bridge.output()
        assert 'cmd_vel ignored' in bridge.output()
