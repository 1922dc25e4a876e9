"""The egm_bridge node: camera twists on cmd_vel -> ABB EGM pose references over UDP.

Subscribes `cmd_vel` (geometry_msgs/Twist, camera velocity in the camera optical frame);
publishes `robot/pose` (geometry_msgs/PoseStamped, flange in the base frame, m),
`robot/joint_states` (sensor_msgs/JointState, rad, when the controller sends joints) and
`robot/egm_status` (slvs_msgs/EgmStatus). The EGM exchange runs in its own thread
(slvs_servo.egm_link), answering each controller packet at once; this node only stores
twists, publishes state on timers and applies parameter changes. See the package README,
section "EGM bridge", and docs/egm/.
"""

import math
import time

from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from slvs_msgs.msg import EgmStatus
from slvs_phase.geometry import matrix_to_quaternion, pose_from_vector

from slvs_servo.egm_core import EgmBridgeCore, EgmLimits
from slvs_servo.egm_link import EgmBridgeLink

# The default rig's hand-eye (slvs_phase.calibration.default_rig): camera 5 cm along -x.
DEFAULT_E_T_C = [-0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
IDENTITY_POSE = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
LIMIT_PARAMS = ('command_timeout', 'max_linear_speed', 'max_angular_speed',
                'max_linear_acceleration', 'max_angular_acceleration',
                'workspace_half_extent', 'max_rotation')


def _float_range(lo, hi):
    return [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]


class EgmBridge(Node):
    """egm_bridge: see the module docstring and the package README for topics and parameters."""

    def __init__(self, **kwargs):
        super().__init__('egm_bridge', namespace='slvs', **kwargs)
        ro = {'read_only': True}
        self._declare('bind_address', '127.0.0.1', 'local address of the EGM UDP socket', **ro)
        self._declare('port', 6511, 'local UDP port (the UdpUc remote port in the controller)',
                      integer_range=[IntegerRange(from_value=0, to_value=65535, step=1)], **ro)
        self._declare('controller_address', '127.0.0.1',
                      'the only address accepted as the robot controller', **ro)
        self._declare('controller_port', 0,
                      'if non-zero, the only source port accepted from the controller',
                      integer_range=[IntegerRange(from_value=0, to_value=65535, step=1)], **ro)
        self._declare('rig_calibration', '',
                      'rig calibration YAML; if set, its e_T_c replaces the e_T_c parameter',
                      **ro)
        self._declare('e_T_c', DEFAULT_E_T_C,
                      'hand-eye: camera optical frame in the flange, [x, y, z, qx, qy, qz, qw] '
                      '(m)', **ro)
        self._declare('e_T_tool', IDENTITY_POSE,
                      'the EGM tool (\\Tool of EGMActPose) in the flange, [x, y, z, qx, qy, qz, '
                      'qw] (m); identity for tool0', **ro)
        self._declare('tool_from_rig', False,
                      "true: the EGM tool is the rig's torch TCP (rig_calibration's e_T_t, "
                      'as \\Tool:=tSlvsTorch in docs/rapid/SLVS_PathOpt.mod); replaces e_T_tool',
                      **ro)
        self._declare('base_frame', 'world', 'frame_id of robot/pose (the EGM base frame)', **ro)
        self._declare('joint_names', ['joint_1', 'joint_2', 'joint_3', 'joint_4', 'joint_5',
                                      'joint_6'], 'names for robot/joint_states', **ro)
        self._declare('session_timeout', 0.5,
                      'controller silence (s) after which the link is down and the next '
                      'packet starts a new session', floating_point_range=_float_range(0.01, 10),
                      **ro)
        self._declare('reanchor_distance', 0.01,
                      'a fed-back pose this far (m) from the reference means the robot was '
                      'moved between sessions unseen: re-anchor there', **ro,
                      floating_point_range=_float_range(1e-3, 1.0))
        self._declare('reanchor_angle', math.radians(3.0),
                      'the same for the orientation, rad', **ro,
                      floating_point_range=_float_range(1e-3, math.pi))
        self._declare('state_rate', 100.0, 'rate of robot/pose and robot/joint_states, Hz',
                      floating_point_range=_float_range(1, 250), **ro)
        self._declare('status_rate', 10.0, 'rate of robot/egm_status, Hz',
                      floating_point_range=_float_range(0.1, 100), **ro)
        d = EgmLimits()
        self._declare('command_timeout', d.command_timeout,
                      'a twist older than this (s) is stale: zero speed and hold',
                      floating_point_range=_float_range(0.004, 2.0))
        self._declare('max_linear_speed', d.max_linear_speed, 'tool linear speed limit, m/s',
                      floating_point_range=_float_range(1e-4, 0.5))
        self._declare('max_angular_speed', d.max_angular_speed,
                      'tool angular speed limit, rad/s',
                      floating_point_range=_float_range(1e-4, 2))
        self._declare('max_linear_acceleration', d.max_linear_acceleration,
                      'limit on the change of the commanded linear velocity, m/s^2',
                      floating_point_range=_float_range(1e-3, 20))
        self._declare('max_angular_acceleration', d.max_angular_acceleration,
                      'limit on the change of the commanded angular velocity, rad/s^2',
                      floating_point_range=_float_range(1e-3, 50))
        self._declare('workspace_half_extent', list(d.workspace_half_extent),
                      'half sizes of the workspace box (base axes) around the pose where '
                      'servoing started, m')
        self._declare('max_rotation', d.max_rotation,
                      'largest rotation from the orientation where servoing started, rad',
                      floating_point_range=_float_range(0.0, math.pi))

        e_T_c = pose_from_vector(self._p('e_T_c'), 'e_T_c')
        e_T_tool = pose_from_vector(self._p('e_T_tool'), 'e_T_tool')
        rig_path = self._p('rig_calibration')
        if rig_path:
            from slvs_phase.calibration import load_rig
            rig = load_rig(rig_path)
            e_T_c = rig.e_T_c
            if self._p('tool_from_rig'):
                e_T_tool = rig.e_T_t
        elif self._p('tool_from_rig'):
            raise ValueError('tool_from_rig needs rig_calibration (the file holding e_T_t)')
        self._core = EgmBridgeCore(e_T_c, e_T_tool, self._limits_from({}))
        self._link = EgmBridgeLink(
            self._core, self._p('bind_address'), self._p('port'),
            self._p('controller_address'), self._p('controller_port'),
            self._p('session_timeout'), reanchor_distance=self._p('reanchor_distance'),
            reanchor_angle=self._p('reanchor_angle'))
        self._tool_T_e = np.linalg.inv(e_T_tool)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pose_pub = self.create_publisher(PoseStamped, 'robot/pose', qos)
        self._joint_pub = self.create_publisher(JointState, 'robot/joint_states', qos)
        self._status_pub = self.create_publisher(EgmStatus, 'robot/egm_status', qos)
        self.create_subscription(Twist, 'cmd_vel', self._on_twist, qos)
        self._last_published_seqno = None
        self._warned_clip = 0.0
        self._logged_error = ''
        self._logged_event = ''
        self.create_timer(1.0 / self._p('state_rate'), self._publish_state)
        self.create_timer(1.0 / self._p('status_rate'), self._publish_status)
        self._link.start()
        self.get_logger().info(
            f'EGM bridge listening on UDP {self._link.address[0]}:{self._link.port} for the '
            f'controller at {self._p("controller_address")}')

    # -- parameters ----------------------------------------------------------------------
    def _declare(self, name, default, description, read_only=False, **ranges):
        self.declare_parameter(name, default, ParameterDescriptor(
            description=description, read_only=read_only, **ranges))

    def _p(self, name):
        return self.get_parameter(name).value

    def _limits_from(self, overrides):
        values = {n: overrides.get(n, self._p(n)) for n in LIMIT_PARAMS}
        values['workspace_half_extent'] = tuple(values['workspace_half_extent'])
        return EgmLimits(**values)

    def _on_set_parameters(self, params):
        overrides = {p.name: p.value for p in params if p.name in LIMIT_PARAMS}
        if not overrides:
            return SetParametersResult(successful=True)
        try:
            limits = self._limits_from(overrides)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._core.limits = limits
        return SetParametersResult(successful=True)

    # -- ROS side ------------------------------------------------------------------------
    def _on_twist(self, msg):
        twist = (msg.linear.x, msg.linear.y, msg.linear.z,
                 msg.angular.x, msg.angular.y, msg.angular.z)
        try:
            self._core.set_twist(twist, time.monotonic())
        except ValueError as exc:
            self.get_logger().warning(f'cmd_vel ignored: {exc}', throttle_duration_sec=1.0)

    def _publish_state(self):
        sample = self._link.last_sample
        if sample is None or sample.seqno == self._last_published_seqno:
            return
        self._last_published_seqno = sample.seqno
        stamp = self.get_clock().now().to_msg()
        frame = self._p('base_frame')
        base_T_e = sample.base_T_tool @ self._tool_T_e
        pose = PoseStamped()
        pose.header.stamp, pose.header.frame_id = stamp, frame
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (
            float(v) for v in base_T_e[:3, 3])
        q = matrix_to_quaternion(base_T_e[:3, :3])
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        self._pose_pub.publish(pose)
        if sample.joints is not None:
            js = JointState()
            js.header.stamp = stamp
            names = list(self._p('joint_names'))
            n = len(sample.joints)
            js.name = names[:n] + [f'joint_{i + 1}' for i in range(len(names), n)]
            js.position = [float(v) for v in sample.joints]
            self._joint_pub.publish(js)

    def _publish_status(self):
        stats = self._link.stats()
        sample = self._link.last_sample
        msg = EgmStatus()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self._p('base_frame')
        msg.connected = self._link.connected()
        if sample is not None:
            msg.rapid_running = bool(sample.rapid_running)
            msg.motors_on = bool(sample.motors_on)
            msg.convergence_met = bool(sample.convergence_met)
            msg.mci_state = int(sample.mci_state)
        cap = 0xFFFFFFFF
        msg.packets_received = min(stats.packets_received, cap)
        msg.packets_sent = min(stats.packets_sent, cap)
        msg.packets_lost = min(stats.packets_lost, cap)
        msg.packets_foreign = min(stats.packets_foreign, cap)
        msg.packets_malformed = min(stats.packets_malformed, cap)
        msg.latency = float(stats.latency)
        msg.cycle_time = float(stats.cycle_time)
        msg.clipped = bool(stats.clipped)
        if not msg.connected:
            msg.message = 'no EGM packets from the controller'
        elif stats.clipped:
            msg.message = 'command clipped: ' + ', '.join(stats.reasons)
        elif stats.stale:
            msg.message = 'holding (no fresh cmd_vel)'
        else:
            msg.message = 'servoing'
        if set(stats.reasons) - {'acceleration'} and \
                time.monotonic() - self._warned_clip > 1.0:
            self._warned_clip = time.monotonic()
            self.get_logger().warning(msg.message)
        if self._link.last_event != self._logged_event:
            self._logged_event = self._link.last_event
            self.get_logger().warning(self._logged_event)
        if self._link.last_error != self._logged_error:
            self._logged_error = self._link.last_error
            self.get_logger().error(f'EGM cycle failed (packet dropped): {self._logged_error}')
        self._status_pub.publish(msg)

    def destroy_node(self):
        self._link.stop()
        return super().destroy_node()


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = EgmBridge()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
