"""The sim_egm_robot node: an ABB controller emulator speaking EGM over UDP on 127.0.0.1.

Sends EgmRobot at the EGM rate to the bridge's port, applies the EgmSensor answers with a
lag (slvs_sim.egm_controller, slvs_sim.egm_server), and publishes the flange pose on
`sim/flange_pose` (geometry_msgs/PoseStamped, flange in world, m) for sim_camera.
`sim/move_flange` (PoseStamped, flange in world) emulates RAPID's MoveL to a path point
before an EGM session: the running session ends, the flange moves there (at once or at
`move_linear_speed` / `move_angular_speed`) and a new session starts from there.
`sim/egm_stop` (std_msgs/Empty) emulates RAPID's EGMStop: the session ends and stays ended
until the next MoveL. See the package README, section "EGM controller emulator".
"""

import math
import time

from geometry_msgs.msg import PoseStamped
import numpy as np
from rcl_interfaces.msg import IntegerRange, SetParametersResult
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from slvs_phase.features import pose_from_features

from slvs_sim import ground_truth
from slvs_sim.egm_controller import EgmControllerConfig, EgmControllerCore
from slvs_sim.egm_server import EgmControllerServer
from slvs_sim.nodes.node_common import (float_range, ParameterHelpers, pose_from_vector,
                                        pose_to_msg)
from std_msgs.msg import Empty
IDENTITY_POSE = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
PAPER_INITIAL_FEATURES = [0.03, 0.0, 0.5, 0.5, -0.2]
# The default rig's hand-eye (slvs_phase.calibration.default_rig), as sim_camera uses it.
DEFAULT_E_T_C = [-0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


class SimEgmRobot(ParameterHelpers, Node):
    """sim_egm_robot: see the module docstring and the package README."""

    def __init__(self, **kwargs):
        super().__init__('sim_egm_robot', namespace='slvs', **kwargs)
        d = EgmControllerConfig()
        ro = {'read_only': True}
        port_range = [IntegerRange(from_value=0, to_value=65535, step=1)]
        self._declare('bridge_address', '127.0.0.1', 'where egm_bridge listens (UdpUc remote '
                      'address)', **ro)
        self._declare('bridge_port', 6511, 'egm_bridge UDP port (UdpUc remote port)',
                      integer_range=port_range, **ro)
        self._declare('local_address', '127.0.0.1', "the controller's own address", **ro)
        self._declare('local_port', 0, "the controller's own UDP port (0: any free one)",
                      integer_range=port_range, **ro)
        self._declare('initial_pose_from', 'auto',
                      "'features' (the flange that puts the camera at initial_features + "
                      'initial_roll of the pipe at pipe_pose, through e_T_c, as sim_camera '
                      "does), 'flange_pose' (initial_flange_pose) or 'auto' (flange_pose "
                      'if initial_flange_pose is set, i.e. not the identity, else features)',
                      **ro)
        self._declare('initial_flange_pose', IDENTITY_POSE,
                      'flange in world at start, [x, y, z, qx, qy, qz, qw] (m)', **ro)
        self._declare('initial_features', PAPER_INITIAL_FEATURES,
                      'initial camera features [x_o, y_s, z_o, u, w] (m, m, m, 1, 1)', **ro)
        self._declare('initial_roll', 0.0, 'initial roll about the pipe axis, rad', **ro)
        self._declare('pipe_pose', IDENTITY_POSE, 'pipe frame in world [x, y, z, qx, qy, qz, '
                      'qw] (m)', **ro)
        self._declare('e_T_c', DEFAULT_E_T_C, 'hand-eye (camera in flange) [x, y, z, qx, qy, '
                      'qz, qw] (m), for initial_pose_from features', **ro)
        self._declare('e_T_tool', IDENTITY_POSE, 'the EGM tool in the flange, [x, y, z, qx, '
                      'qy, qz, qw] (m); identity for tool0', **ro)
        self._declare('frame_id', 'world', 'frame_id of sim/flange_pose', **ro)
        self._declare('cycle', d.cycle, 'EGM sample time, s', **ro,
                      floating_point_range=float_range(0.004, 0.1))
        self._declare('lag', d.lag, 'delay before a received reference acts, s', **ro,
                      floating_point_range=float_range(0.0, 1.0))
        self._declare('position_gain', d.position_gain, 'position correction gain, 1/s', **ro,
                      floating_point_range=float_range(0.1, 200.0))
        self._declare('pos_corr_gain', d.pos_corr_gain, '\\PosCorrGain (0: speed only)', **ro,
                      floating_point_range=float_range(0.0, 1.0))
        self._declare('comm_timeout', d.comm_timeout, '\\CommTimeout, s', **ro,
                      floating_point_range=float_range(0.01, 60.0))
        self._declare('cond_time', d.cond_time, '\\CondTime, s (0: sessions never end on '
                      'convergence)', **ro, floating_point_range=float_range(0.0, 1e6))
        self._declare('convergence_linear', d.convergence_linear, 'convergence bound per '
                      'axis, m', **ro, floating_point_range=float_range(1e-7, 1.0))
        self._declare('convergence_angular', d.convergence_angular, 'convergence bound per '
                      'rotation-vector component, rad', **ro,
                      floating_point_range=float_range(1e-7, 1.0))
        self._declare('restart_delay', d.restart_delay, 'pause before an ended session '
                      'restarts, s', **ro, floating_point_range=float_range(0.0, 60.0))
        self._declare('auto_restart', d.auto_restart, 'restart ended sessions', **ro)
        self._declare('stream', True, 'send EgmRobot between sessions too (EGMStreamStart)',
                      **ro)
        self._declare('joints_deg', list(d.joints_deg), 'placeholder joint positions sent in '
                      'feedBack.joints, deg', **ro)
        self._declare('loss', 0.0, 'test impairment: probability of losing a packet', **ro,
                      floating_point_range=float_range(0.0, 0.9))
        self._declare('jitter', 0.0, 'test impairment: max extra delay of sent packets, s',
                      **ro, floating_point_range=float_range(0.0, 1.0))
        self._declare('seed', -1, 'impairment random seed (-1: from the clock)', **ro)
        self._declare('publish_rate', 100.0, 'rate of sim/flange_pose, Hz', **ro,
                      floating_point_range=float_range(1.0, 250.0))
        self._declare('move_linear_speed', 0.0, 'MoveL speed for sim/move_flange, m/s (0: '
                      'jump there)', floating_point_range=float_range(0.0, 2.0))
        self._declare('move_angular_speed', 0.0, 'MoveL angular speed, rad/s (0: jump)',
                      floating_point_range=float_range(0.0, 10.0))

        config = EgmControllerConfig(
            cycle=self._p('cycle'), lag=self._p('lag'), position_gain=self._p('position_gain'),
            pos_corr_gain=self._p('pos_corr_gain'), comm_timeout=self._p('comm_timeout'),
            cond_time=self._p('cond_time'), convergence_linear=self._p('convergence_linear'),
            convergence_angular=self._p('convergence_angular'),
            restart_delay=self._p('restart_delay'), auto_restart=self._p('auto_restart'),
            joints_deg=tuple(self._p('joints_deg')),
            e_T_tool=pose_from_vector(self._p('e_T_tool'), 'e_T_tool'))
        start = self._initial_flange_pose()
        self._core = EgmControllerCore(start, config, now=time.monotonic())
        seed = self._p('seed')
        self._server = EgmControllerServer(
            self._core, self._p('bridge_address'), self._p('bridge_port'),
            self._p('local_address'), self._p('local_port'), stream=self._p('stream'),
            loss=self._p('loss'), jitter=self._p('jitter'), seed=None if seed < 0 else seed)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pose_pub = self.create_publisher(PoseStamped, 'sim/flange_pose', qos)
        self.create_subscription(PoseStamped, 'sim/move_flange', self._on_move, qos)
        self.create_subscription(Empty, 'sim/egm_stop', self._on_egm_stop, qos)
        self._n_events = 0
        self.create_timer(1.0 / self._p('publish_rate'), self._publish)
        self._server.start()
        self.get_logger().info(
            f'EGM controller emulator on UDP {self._server.address[0]}:{self._server.port} '
            f'-> {self._p("bridge_address")}:{self._p("bridge_port")}')

    def _initial_flange_pose(self):
        mode = self._p('initial_pose_from')
        if mode == 'auto':
            given = list(self._p('initial_flange_pose')) != IDENTITY_POSE
            mode = 'flange_pose' if given else 'features'
        if mode == 'flange_pose':
            return pose_from_vector(self._p('initial_flange_pose'), 'initial_flange_pose')
        if mode == 'features':
            c_T_pipe = pose_from_features(self._p('initial_features'),
                                          self._p('initial_roll'))
            w_T_c = ground_truth.world_camera_pose(
                pose_from_vector(self._p('pipe_pose'), 'pipe_pose'), c_T_pipe)
            return w_T_c @ np.linalg.inv(pose_from_vector(self._p('e_T_c'), 'e_T_c'))
        raise ValueError("initial_pose_from must be 'auto', 'features' or 'flange_pose', "
                         f'got {mode!r}')

    def _on_set_parameters(self, params):
        for p in params:
            if p.name in ('move_linear_speed', 'move_angular_speed') and \
                    not (isinstance(p.value, float) and math.isfinite(p.value) and p.value >= 0):
                return SetParametersResult(successful=False,
                                           reason=f'{p.name} must be a number >= 0')
        return SetParametersResult(successful=True)

    def _on_move(self, msg):
        p, o = msg.pose.position, msg.pose.orientation
        try:
            target = pose_from_vector([p.x, p.y, p.z, o.x, o.y, o.z, o.w], 'sim/move_flange')
            self._core.move_to(target, time.monotonic(), self._p('move_linear_speed'),
                               self._p('move_angular_speed'))
        except ValueError as exc:
            self.get_logger().warning(f'sim/move_flange ignored: {exc}')

    def _on_egm_stop(self, msg):
        # RAPID's EGMStop: the session ends, the robot holds, the next MoveL starts another
        self._core.stop_session(time.monotonic(), 'EGMStop', restart=False)

    def _publish(self):
        count = self._core.event_count
        if count != self._n_events:
            new = list(self._core.events)[-min(count - self._n_events, 50):]
            self._n_events = count
            for _, text in new:
                if '41822' in text:
                    self.get_logger().warning(f'controller: {text}')
                else:
                    self.get_logger().info(f'controller: {text}')
        T = self._core.base_T_flange
        msg = PoseStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self._p('frame_id')
        pose_to_msg(T, msg.pose)
        self._pose_pub.publish(msg)

    def destroy_node(self):
        self._server.stop()
        return super().destroy_node()


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = SimEgmRobot()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
