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

from dataclasses import dataclass
import math
import time

from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from slvs_phase.features import pose_from_features
from slvs_phase.parameters import param
from slvs_phase.ros.conversions import matrix_to_pose, pose_to_matrix, vector_to_matrix
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters

from slvs_sim import ground_truth
from slvs_sim.egm_controller import EgmControllerConfig, EgmControllerCore
from slvs_sim.egm_server import EgmControllerServer
from std_msgs.msg import Empty

IDENTITY_POSE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
PAPER_INITIAL_FEATURES = (0.03, 0.0, 0.5, 0.5, -0.2)
# The default rig's hand-eye (slvs_phase.calibration.default_rig), as sim_camera uses it.
DEFAULT_E_T_C = (-0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class SimEgmRobotNodeParams:
    """The sim_egm_robot's own parameters (the controller's: EgmControllerConfig)."""

    bridge_address: str = param('127.0.0.1', 'where egm_bridge listens (UdpUc remote '
                                'address)', read_only=True)
    bridge_port: int = param(6511, 'egm_bridge UDP port (UdpUc remote port)', lo=0,
                             hi=65535, read_only=True)
    local_address: str = param('127.0.0.1', "the controller's own address", read_only=True)
    local_port: int = param(0, "the controller's own UDP port (0: any free one)", lo=0,
                            hi=65535, read_only=True)
    initial_pose_from: str = param(
        'auto', "'features' (the flange that puts the camera at initial_features + "
        'initial_roll of the pipe at pipe_pose, through e_T_c, as sim_camera does), '
        "'flange_pose' (initial_flange_pose) or 'auto' (flange_pose if initial_flange_pose "
        'is set, i.e. not the identity, else features)',
        choices=('auto', 'features', 'flange_pose'), read_only=True)
    initial_flange_pose: tuple = param(IDENTITY_POSE, 'flange in world at start, [x, y, z, '
                                       'qx, qy, qz, qw]', 'm', length=7, read_only=True)
    initial_features: tuple = param(PAPER_INITIAL_FEATURES, 'initial camera features [x_o, '
                                    'y_s, z_o, u, w] (m, m, m, 1, 1)', length=5,
                                    read_only=True)
    initial_roll: float = param(0.0, 'initial roll about the pipe axis', 'rad', lo=-math.pi,
                                hi=math.pi, read_only=True)
    pipe_pose: tuple = param(IDENTITY_POSE, 'pipe frame in world [x, y, z, qx, qy, qz, qw]',
                             'm', length=7, read_only=True)
    e_T_c: tuple = param(DEFAULT_E_T_C, 'hand-eye (camera in flange) [x, y, z, qx, qy, qz, '
                         'qw], for initial_pose_from features', 'm', length=7, read_only=True)
    e_T_tool: tuple = param(IDENTITY_POSE, 'the EGM tool in the flange, [x, y, z, qx, qy, qz, '
                            'qw]; identity for tool0', 'm', length=7, read_only=True)
    frame_id: str = param('world', 'frame_id of sim/flange_pose', read_only=True)
    stream: bool = param(True, 'send EgmRobot between sessions too (EGMStreamStart)',
                         read_only=True)
    loss: float = param(0.0, 'test impairment: probability of losing a packet', lo=0.0,
                        hi=0.9, read_only=True)
    jitter: float = param(0.0, 'test impairment: max extra delay of sent packets', 's',
                          lo=0.0, hi=1.0, read_only=True)
    seed: int = param(-1, 'impairment random seed (-1: from the clock)', lo=-1,
                      hi=2**32 - 1, read_only=True)
    publish_rate: float = param(100.0, 'rate of sim/flange_pose', 'Hz', lo=1.0, hi=250.0,
                                read_only=True)
    move_linear_speed: float = param(0.0, 'MoveL speed for sim/move_flange (0: jump there)',
                                     'm/s', lo=0.0, hi=2.0)
    move_angular_speed: float = param(0.0, 'MoveL angular speed (0: jump)', 'rad/s', lo=0.0,
                                      hi=10.0)

    def __post_init__(self):
        for name in ('initial_flange_pose', 'pipe_pose', 'e_T_c', 'e_T_tool'):
            vector_to_matrix(getattr(self, name), name)


#: the parameter classes of this node, in declaration order (README table, YAML tests)
PARAMETER_CLASSES = (SimEgmRobotNodeParams, EgmControllerConfig)


class SimEgmRobot(Node):
    """sim_egm_robot: see the module docstring and the package README."""

    def __init__(self, **kwargs):
        super().__init__('sim_egm_robot', namespace='slvs', **kwargs)
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES)
        config = self.parameters.build(
            EgmControllerConfig, e_T_tool=vector_to_matrix(self._p('e_T_tool'), 'e_T_tool'))
        start = self._initial_flange_pose()
        self._core = EgmControllerCore(start, config, now=time.monotonic())
        seed = self._p('seed')
        self._server = EgmControllerServer(
            self._core, self._p('bridge_address'), self._p('bridge_port'),
            self._p('local_address'), self._p('local_port'), stream=self._p('stream'),
            loss=self._p('loss'), jitter=self._p('jitter'), seed=None if seed < 0 else seed)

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
            given = list(self._p('initial_flange_pose')) != list(IDENTITY_POSE)
            mode = 'flange_pose' if given else 'features'
        if mode == 'flange_pose':
            return vector_to_matrix(self._p('initial_flange_pose'), 'initial_flange_pose')
        if mode == 'features':
            c_T_pipe = pose_from_features(self._p('initial_features'),
                                          self._p('initial_roll'))
            w_T_c = ground_truth.world_camera_pose(
                vector_to_matrix(self._p('pipe_pose'), 'pipe_pose'), c_T_pipe)
            return w_T_c @ np.linalg.inv(vector_to_matrix(self._p('e_T_c'), 'e_T_c'))
        raise ValueError("initial_pose_from must be 'auto', 'features' or 'flange_pose', "
                         f'got {mode!r}')

    def _p(self, name):
        return self.parameters[name]

    def _on_move(self, msg):
        try:
            target = pose_to_matrix(msg.pose, 'sim/move_flange')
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
        matrix_to_pose(T, msg.pose)
        self._pose_pub.publish(msg)

    def destroy_node(self):
        self._server.stop()
        return super().destroy_node()


def main(args=None):
    """Run the sim_egm_robot (exit status: 0, or 2 for a refused start-up parameter)."""
    return run_node(SimEgmRobot, args, name='sim_egm_robot')


if __name__ == '__main__':
    raise SystemExit(main())
