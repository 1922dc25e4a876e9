"""egm_bridge and sim_egm_robot as processes: cmd_vel in, robot state out, clean shutdown."""

import math
import socket
import time

from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe, wait_until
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


def _vector_matrix(v):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(v[3:]).as_matrix()
    T[:3, 3] = v[:3]
    return T


def _se3_log(T):
    from scipy.linalg import logm
    M = np.real(logm(T))
    return np.array([M[0, 3], M[1, 3], M[2, 3], M[2, 1], M[0, 2], M[1, 0]])


@pytest.mark.parametrize('tool', ['flange', 'torch'])
def test_bridge_and_emulator_nodes_servo_and_report(tool, tmp_path):
    r"""cmd_vel moves the emulated camera by exp(tau [xi]); state and status come out.

    'torch': the controller's EGM tool is the torch TCP 0.45 m out (\Tool:=tSlvsTorch)
    and the bridge takes it from the rig file (tool_from_rig): a rotation must still turn
    the camera about its own origin.
    """
    from scipy.linalg import expm
    port = _free_port()
    bridge_params = {'port': port, 'e_T_c': E_T_C, 'state_rate': 50.0, 'status_rate': 10.0}
    robot_params = {'bridge_port': port, 'initial_pose_from': 'flange_pose',
                    'initial_flange_pose': START}
    e_T_c = _vector_matrix(E_T_C)
    if tool == 'torch':
        from slvs_phase.calibration import default_rig, save_rig
        rig = default_rig()
        rig.e_T_c = e_T_c
        rig.e_T_t = _vector_matrix([0.01, 0.02, 0.45, *Rotation.from_rotvec(
            [0.0, 0.3, 0.1]).as_quat().tolist()])
        save_rig(rig, tmp_path / 'rig.yaml')
        bridge_params.update(rig_calibration=str(tmp_path / 'rig.yaml'), tool_from_rig=True)
        q = Rotation.from_matrix(rig.e_T_t[:3, :3]).as_quat().tolist()
        robot_params['e_T_tool'] = [*rig.e_T_t[:3, 3].tolist(), *q]
    bridge = NodeProcess('slvs_servo', 'egm_bridge', bridge_params)
    robot = NodeProcess('slvs_sim', 'sim_egm_robot', robot_params)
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
        xi = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.05])   # 10 mm/s along x, 3 deg/s about z
        twist = Twist()
        twist.linear.x, twist.angular.z = xi[0], xi[5]
        # the bridge's subscription may match the peer's publisher after the publisher
        # matched it (Twists sent before are lost, RosPeer.publish_until): stream until the
        # flange moves, then 0.4 s more; tau = the 0.4 s + the time to see the first move
        # (0.02-0.1 s) + the stale-command stop (0.1 s)
        peer.publish_until(pub, twist, lambda: flange.messages and not np.allclose(
            _matrix(flange.messages[-1].pose), start, atol=1e-6), interval=0.02,
            what='the flange moving under the Twists')
        t_end = time.monotonic() + 0.4
        while time.monotonic() < t_end:
            pub.publish(twist)
            time.sleep(0.02)
        # at rest: flange poses 0.1 s apart agree to 1 um
        status.wait_for(lambda m: m.message.startswith('holding'), timeout=5.0,
                        start=len(status.messages))

        def at_rest():
            msgs, stamps = list(flange.messages), list(flange.stamps)
            if len(msgs) < 20 or stamps[-1] - stamps[0] < 0.1:
                return None
            back = next(i for i in range(len(stamps) - 1, -1, -1)
                        if stamps[-1] - stamps[i] >= 0.1)
            close = np.allclose(_matrix(msgs[-1].pose), _matrix(msgs[back].pose), atol=1e-6)
            return msgs[-1] if close else None
        last = wait_until(at_rest, 10.0, what='the flange at rest')
        c0_T_c1 = np.linalg.inv(start @ e_T_c) @ _matrix(last.pose) @ e_T_c
        log = _se3_log(c0_T_c1)
        tau = float(log @ xi / (xi @ xi))
        # 0.4 s + the first move seen + the stop, but the stream's length is wall-clock
        # timing of a possibly starved test process: less when it sends the Twists with
        # gaps longer than the bridge's 0.1 s stale-command stop (0.23 s once), more when
        # it sees the first move late (0.89 s once, no-rerun suites). The bounds only
        # say it moved and stopped; the check of the physics is the shape exp(tau [xi])
        assert 0.1 < tau < 2.0, tau
        expected = expm(np.array([[0, -xi[5], 0, xi[0]], [xi[5], 0, 0, 0], [0, 0, 0, 0],
                                  [0, 0, 0, 0]]) * tau)
        np.testing.assert_allclose(c0_T_c1[:3, 3], expected[:3, 3], atol=1e-4)   # 0.1 mm
        np.testing.assert_allclose(c0_T_c1[:3, :3], expected[:3, :3], atol=3e-4)
        # robot/pose follows the emulator's flange, in SI
        pose.wait_for(lambda m: np.allclose(_matrix(m.pose), _matrix(last.pose), atol=1e-6)
                      and m.header.frame_id == 'world', timeout=5.0,
                      what='robot/pose equal to sim/flange_pose')
        js = joints.wait_for(timeout=5.0)
        np.testing.assert_allclose(js.position, np.radians([0, 0, 0, 0, 30, 0]))
        st = status.wait_for(lambda m: m.packets_sent > 100, timeout=5.0)
        assert st.rapid_running and st.motors_on and st.packets_malformed == 0
        # the session is pinned to the emulator's socket; nobody else sent
        assert st.controller.startswith('127.0.0.1:') and st.sessions == 1
        assert st.packets_foreign == 0 and st.last_foreign_sender == ''
        assert 0.0 <= st.latency < 0.05 and 0.0035 < st.cycle_time < 0.01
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
        peer.publish_until(pub, twist, lambda: 'cmd_vel ignored' in bridge.output(),
                           what='the bridge refusing a NaN Twist')
        probe = TopicProbe(EgmStatus, 'robot/egm_status', peer=peer)
        probe.wait_count(2, timeout=10.0)
        assert bridge.alive()
        probe.close()
        assert bridge.stop() == 0, bridge.output()
        assert 'cmd_vel ignored' in bridge.output()
