"""The egm_bridge node: camera twists on cmd_vel -> ABB EGM pose references over UDP.

Subscribes `cmd_vel` (geometry_msgs/Twist, camera velocity in the camera optical frame);
publishes `robot/pose` (geometry_msgs/PoseStamped, flange in the base frame, m),
`robot/joint_states` (sensor_msgs/JointState, rad, when the controller sends joints) and
`robot/egm_status` (slvs_msgs/EgmStatus). The EGM exchange runs in its own thread
(slvs_servo.egm_link), answering each controller packet at once; this node only stores
twists, publishes state on timers and applies parameter changes. See the package README,
section "EGM bridge", and docs/egm/.
"""

from dataclasses import dataclass
import math
import time

from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from slvs_msgs.msg import EgmStatus
from slvs_phase.parameters import param
from slvs_phase.ros.conversions import matrix_to_pose, twist_to_array, vector_to_matrix
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters

from slvs_servo.egm_core import EgmBridgeCore, EgmLimits
from slvs_servo.egm_link import EgmBridgeLink, format_address

# The default rig's hand-eye (slvs_phase.calibration.default_rig): camera 5 cm along -x.
DEFAULT_E_T_C = (-0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
IDENTITY_POSE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
LIMIT_PARAMS = tuple(f.name for f in EgmLimits.__dataclass_fields__.values())


@dataclass(frozen=True)
class EgmBridgeNodeParams:
    """The egm_bridge's socket, frame and rate parameters (the limits: EgmLimits)."""

    bind_address: str = param('127.0.0.1', 'local address of the EGM UDP socket',
                              read_only=True)
    port: int = param(6511, 'local UDP port (the UdpUc remote port in the controller)',
                      lo=0, hi=65535, read_only=True)
    controller_address: str = param('127.0.0.1',
                                    'the only address accepted as the robot controller',
                                    read_only=True)
    controller_port: int = param(0, 'if non-zero, the only source port accepted from the '
                                 'controller; 0: the first valid sender is pinned until it is '
                                 'silent for session_timeout', lo=0, hi=65535, read_only=True)
    rig_calibration: str = param('', 'rig calibration YAML; if set, its e_T_c replaces the '
                                 'e_T_c parameter', read_only=True)
    e_T_c: tuple = param(DEFAULT_E_T_C, 'hand-eye: camera optical frame in the flange, [x, y, '
                         'z, qx, qy, qz, qw]', 'm', length=7, read_only=True)
    e_T_tool: tuple = param(IDENTITY_POSE, 'the EGM tool (\\Tool of EGMActPose) in the '
                            'flange, [x, y, z, qx, qy, qz, qw]; identity for tool0', 'm',
                            length=7, read_only=True)
    tool_from_rig: bool = param(
        False, "true: the EGM tool is the rig's torch TCP (rig_calibration's e_T_t, as "
        '\\Tool:=tSlvsTorch in docs/rapid/SLVS_PathOpt.mod); replaces e_T_tool',
        read_only=True)
    base_frame: str = param('world', 'frame_id of robot/pose (the EGM base frame)',
                            read_only=True)
    joint_names: tuple = param(('joint_1', 'joint_2', 'joint_3', 'joint_4', 'joint_5',
                                'joint_6'), 'names for robot/joint_states', read_only=True)
    session_timeout: float = param(0.5, 'controller silence after which the link is down and '
                                   'the next packet starts a new session', 's', lo=0.01,
                                   hi=10.0, read_only=True)
    reanchor_distance: float = param(
        0.01, 'a fed-back pose this far from the reference means the robot was moved '
        'between sessions unseen: re-anchor there', 'm', lo=1e-3, hi=1.0, read_only=True)
    reanchor_angle: float = param(math.radians(3.0), 'the same for the orientation', 'rad',
                                  lo=1e-3, hi=math.pi, read_only=True)
    state_rate: float = param(100.0, 'rate of robot/pose and robot/joint_states', 'Hz',
                              lo=1.0, hi=250.0, read_only=True)
    status_rate: float = param(10.0, 'rate of robot/egm_status', 'Hz', lo=0.1, hi=100.0,
                               read_only=True)

    def __post_init__(self):
        vector_to_matrix(self.e_T_c, 'e_T_c')
        vector_to_matrix(self.e_T_tool, 'e_T_tool')
        if self.tool_from_rig and not self.rig_calibration:
            raise ValueError('tool_from_rig needs rig_calibration (the file holding e_T_t)')


#: the parameter classes of this node, in declaration order (README table, YAML tests)
PARAMETER_CLASSES = (EgmBridgeNodeParams, EgmLimits)


class EgmBridge(Node):
    """egm_bridge: see the module docstring and the package README for topics and parameters."""

    def __init__(self, **kwargs):
        super().__init__('egm_bridge', namespace='slvs', **kwargs)
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES,
                                         on_change=self._on_parameters_changed)
        e_T_c = vector_to_matrix(self._p('e_T_c'), 'e_T_c')
        e_T_tool = vector_to_matrix(self._p('e_T_tool'), 'e_T_tool')
        rig_path = self._p('rig_calibration')
        if rig_path:
            from slvs_phase.calibration import load_rig
            rig = load_rig(rig_path)
            e_T_c = rig.e_T_c
            if self._p('tool_from_rig'):
                e_T_tool = rig.e_T_t
        self._core = EgmBridgeCore(e_T_c, e_T_tool, self.parameters.build(EgmLimits))
        self._link = EgmBridgeLink(
            self._core, self._p('bind_address'), self._p('port'),
            self._p('controller_address'), self._p('controller_port'),
            self._p('session_timeout'), reanchor_distance=self._p('reanchor_distance'),
            reanchor_angle=self._p('reanchor_angle'))
        self._tool_T_e = np.linalg.inv(e_T_tool)

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pose_pub = self.create_publisher(PoseStamped, 'robot/pose', qos)
        self._joint_pub = self.create_publisher(JointState, 'robot/joint_states', qos)
        # transient local: a late joiner (ros2 topic echo --once, a recorder) gets the
        # latest statuses at once
        latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._status_pub = self.create_publisher(EgmStatus, 'robot/egm_status', latched)
        self.create_subscription(Twist, 'cmd_vel', self._on_twist, qos)
        self._last_published_seqno = None
        self._warned_clip = 0.0
        self._logged_error = ''
        self._logged_events = 0
        self._logged_foreign = 0
        self._warned_foreign = -math.inf
        self.create_timer(1.0 / self._p('state_rate'), self._publish_state)
        self.create_timer(1.0 / self._p('status_rate'), self._publish_status)
        self._link.start()
        self.get_logger().info(
            f'EGM bridge listening on UDP {self._link.address[0]}:{self._link.port} for the '
            f'controller at {self._p("controller_address")}')

    # -- parameters ----------------------------------------------------------------------
    def _p(self, name):
        return self.parameters[name]

    def _on_parameters_changed(self, changed):
        if set(changed) & set(LIMIT_PARAMS):
            self._core.limits = self.parameters.build(EgmLimits)

    # -- ROS side ------------------------------------------------------------------------
    def _on_twist(self, msg):
        twist = twist_to_array(msg)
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
        matrix_to_pose(base_T_e, pose.pose)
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
        msg.controller = format_address(stats.controller)
        msg.last_foreign_sender = format_address(stats.last_foreign)
        msg.sessions = min(stats.sessions, cap)
        if not msg.connected:
            msg.message = 'no EGM packets from the controller'
        elif 'stopping' in stats.reasons:
            msg.message = 'stopping (cmd_vel ageing: running the speed down to zero)'
        elif stats.clipped:
            msg.message = 'command clipped: ' + ', '.join(stats.reasons)
        elif stats.stale:
            msg.message = 'holding (no fresh cmd_vel)'
        else:
            msg.message = 'servoing'
        now = time.monotonic()
        if set(stats.reasons) - {'acceleration', 'stopping'} and now - self._warned_clip > 1.0:
            self._warned_clip = now
            self.get_logger().warning(msg.message)
        if stats.packets_foreign != self._logged_foreign and now - self._warned_foreign > 1.0:
            self.get_logger().warning(
                f'{stats.packets_foreign - self._logged_foreign} EGM packet(s) dropped '
                f'unanswered from {msg.last_foreign_sender}: the session is pinned to '
                f'{msg.controller or "no controller"} (controller_address '
                f'{self._p("controller_address")}, controller_port '
                f'{self._p("controller_port")})')
            self._logged_foreign, self._warned_foreign = stats.packets_foreign, now
        count = self._link.event_count
        if count != self._logged_events:
            for level, text in list(self._link.events)[-min(count - self._logged_events, 50):]:
                (self.get_logger().info if level == 'info' else self.get_logger().warning)(text)
            self._logged_events = count
        if self._link.last_error != self._logged_error:
            self._logged_error = self._link.last_error
            self.get_logger().error(f'EGM cycle failed (packet dropped): {self._logged_error}')
        self._status_pub.publish(msg)

    def destroy_node(self):
        self._link.stop()
        return super().destroy_node()


def main(args=None):
    """Run the egm_bridge (exit status: 0, or 2 for a refused start-up parameter)."""
    return run_node(EgmBridge, args, name='egm_bridge')


if __name__ == '__main__':
    raise SystemExit(main())
