"""The sim_camera node: a simulated camera + projector rig looking at the pipe joint.

With `scene: board` it looks at the calibration board instead (slvs_sim.target: the
board of `board_file`, default slvs_phase.calibrate.board.Board(), fixed at `board_pose`
in the world, rendered with the rig's optics, the radiometry and the noise), and renders
every pattern a calibration capture asks for: column and row fringes
(FringePattern.direction) and flat frames (DIRECTION_FLAT at `level`). The pipe scene
renders column fringes only and ignores other requests with a warning.

Holds the camera pose in the world, answers every slvs_msgs/PatternRequest on
`projector/pattern` with a rendered sensor_msgs/Image on `camera/image_raw` whose
header.stamp equals the request's, and publishes the rig as `camera/camera_info` and
`projector/camera_info` (reliable, transient local; projector p = K_p [R | t] with
(R, t) = p_T_c). The pose moves by either

- `motion_source: twist`: geometry_msgs/Twist on `cmd_vel` (camera velocity in the camera
  optical frame), each command valid for `cmd_timeout` s, integrated exactly and published
  at `integration_rate`;
- `motion_source: flange_pose`: geometry_msgs/PoseStamped on `sim/flange_pose` (flange in
  world, from sim_egm_robot); camera = flange e_T_c.

Frames are paced like a real camera's: frame k of a sequence goes out no earlier than the
arrival of its first request + k / `frame_rate` (60 Hz, the GO-5000M); a renderer slower than
that publishes each frame when it is ready and logs once that it cannot keep the rate.
A request's `exposure_time` (s, > 0) scales the collected light (projector and ambient) by
exposure_time / nominal exposure before noise and saturation, so exposure control and HDR
brackets meet the world's physics; 0 renders at the nominal exposure.
`sim/set_camera_pose` (PoseStamped, camera in world) places the camera. Ground truth:
`sim/camera_pose` (PoseStamped, camera in world) and `sim/ground_truth`
(slvs_msgs/ServoFeatures, the exact features). Rendering runs on a worker thread; the
geometry is ray-traced once per pose and cached. See the package README.
"""

from collections import deque
from dataclasses import dataclass, replace
import math
import threading
import time

import cv2
from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from slvs_msgs.msg import PatternRequest, ServoFeatures
from slvs_phase.calibration import default_rig, load_rig, rig_to_camera_info_fields
from slvs_phase.features import pose_from_features
from slvs_phase.parameters import param
from slvs_phase.patterns import FlatPattern, Pattern, PatternGroup, PatternSet
from slvs_phase.ros.conversions import (
    array_to_features, array_to_image, matrix_to_pose, pose_to_matrix, twist_to_array,
    vector_to_matrix)
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters

from slvs_sim import ground_truth
from slvs_sim.motion import TwistIntegrator
from slvs_sim.render import Noise, Optics, Radiometry, Renderer
from slvs_sim.robot_model import RobotModel
from slvs_sim.scene import load_scene, PipeScene
from slvs_sim.target import expose, SIM_W_T_BOARD, TargetRenderer
from slvs_sim.world import load_world

PAPER_INITIAL_FEATURES = (0.03, 0.0, 0.5, 0.5, -0.2)
IDENTITY_POSE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
MOTION_SOURCES = ('twist', 'flange_pose')
QUEUE_DEPTH = 64
#: cmd_vel bounds: a Twist with |v| above MAX_TWIST_LINEAR_SPEED (m/s) or |omega| above
#: MAX_TWIST_ANGULAR_SPEED (rad/s), or a non-finite component, is dropped with a warning
#: (finite but huge values, 1e300, overflowed the pose integration and lost the pose).
#: Far above any welding robot (~2 m/s, ~10 rad/s at the flange).
MAX_TWIST_LINEAR_SPEED = 10.0
MAX_TWIST_ANGULAR_SPEED = 100.0
#: nominal exposure when neither the parameter nor the world's radiometry gives one, s
DEFAULT_NOMINAL_EXPOSURE = 0.008


@dataclass(frozen=True)
class SimCameraNodeParams:
    """The sim_camera's own parameters (the rest: PipeScene, Radiometry, Noise)."""

    rig_file: str = param('', 'rig calibration YAML (empty: default_rig(binning))',
                          read_only=True)
    binning: int = param(2, 'default rig: 2 = 1280 x 1024, 1 = 2560 x 2048', choices=(1, 2),
                         read_only=True)
    scene_file: str = param('', 'pipe scene YAML (empty: the scene parameters)',
                            read_only=True)
    scene: str = param('pipe', "what the camera looks at: 'pipe' (the joint) or 'board' "
                       '(the calibration board at board_pose)', choices=('pipe', 'board'),
                       read_only=True)
    board_file: str = param('', "scene board: board YAML (Board.to_dict, a capture's "
                            "manifest 'board' block); empty: the default ChArUco Board()",
                            read_only=True)
    board_pose: tuple = param(SIM_W_T_BOARD, 'scene board: board frame in world [x, y, z, qx, '
                              'qy, qz, qw] (origin at the first corner, z into the board)',
                              'm', length=7, read_only=True)
    world: str = param('', "world preset ('ideal', 'pixel_area', 'realistic') or world YAML: "
                       'its effects, radiometry, noise, optics and robot errors replace the '
                       'radiometry and noise parameters (empty: those parameters)',
                       read_only=True)
    pipe_pose: tuple = param(IDENTITY_POSE, 'pipe frame in world [x, y, z, qx, qy, qz, qw]; '
                             'origin at the seam centre, z along the axis', 'm', length=7,
                             read_only=True)
    initial_pose_from: str = param(
        'features', "'features' (initial_features + initial_roll) or 'camera_pose' "
        '(initial_camera_pose)', choices=('features', 'camera_pose'), read_only=True)
    initial_features: tuple = param(PAPER_INITIAL_FEATURES, 'initial [x_o, y_s, z_o, u, w] '
                                    '(m, m, m, -, -)', length=5, read_only=True)
    initial_roll: float = param(0.0, 'initial roll about the pipe axis', 'rad',
                                lo=-math.pi, hi=math.pi, read_only=True)
    initial_camera_pose: tuple = param(IDENTITY_POSE, 'initial camera in world [x, y, z, qx, '
                                       'qy, qz, qw]', 'm', length=7, read_only=True)
    amplitude_offset: float = param(0.5, 'pattern offset A, fraction of full scale', lo=0.0,
                                    hi=1.0, read_only=True)
    amplitude: float = param(0.5, 'pattern amplitude B, fraction of full scale', lo=0.0,
                             hi=1.0, read_only=True)
    noise: bool = param(True, 'add read and shot noise', read_only=True)
    seed: int = param(-1, 'noise seed (-1: from the OS)', lo=-1, hi=2**32 - 1,
                      read_only=True)
    motion_source: str = param('twist', "'twist' (cmd_vel) or 'flange_pose' "
                               '(sim/flange_pose)', choices=MOTION_SOURCES, read_only=True)
    cmd_timeout: float = param(0.1, 'a cmd_vel command holds this long', 's', lo=0.001,
                               hi=10.0)
    integration_rate: float = param(100.0, 'pose update and ground-truth publish rate', 'Hz',
                                    lo=1.0, hi=1000.0, read_only=True)
    freeze_pose_per_sequence: bool = param(
        True, 'render all frames of a sequence at the pose of its first request (one ray '
        'trace per sequence)')
    world_frame: str = param('world', 'frame_id of poses in the world', read_only=True)
    nominal_exposure: float = param(
        0.0, "exposure the light levels hold at (a request's exposure_time scales the light "
        "by exposure_time / this); 0: the radiometry's exposure_time, or 8 ms when it is 0",
        's', lo=0.0, hi=10.0, read_only=True)
    frame_rate: float = param(
        60.0, 'frames per second of the camera simulated (GO-5000M: 60 at 2560 x 2048, binned '
        'or not): frame k of a sequence is published no earlier than its first request + k / '
        "frame_rate (monotonic clock), never faster; also the radiometry's frame_rate",
        'Hz', lo=0.1, hi=10000.0, read_only=True)

    def __post_init__(self):
        vector_to_matrix(self.pipe_pose, 'pipe_pose')
        vector_to_matrix(self.board_pose, 'board_pose')
        vector_to_matrix(self.initial_camera_pose, 'initial_camera_pose')


#: the parameter classes of this node, in declaration order (README table, YAML tests)
PARAMETER_CLASSES = (SimCameraNodeParams, PipeScene, Radiometry, Noise)


def twist_from_msg(msg):
    """The (6,) twist of a cmd_vel message; ValueError when not finite or beyond the bounds."""
    xi = twist_to_array(msg)
    if not np.all(np.isfinite(xi)):
        raise ValueError(f'twist components must be finite, got {xi.tolist()}')
    # components first: the norm of 1e300s overflows
    v = float(np.max(np.abs(xi[:3])))
    w = float(np.max(np.abs(xi[3:])))
    if v <= MAX_TWIST_LINEAR_SPEED and w <= MAX_TWIST_ANGULAR_SPEED:
        v, w = float(np.linalg.norm(xi[:3])), float(np.linalg.norm(xi[3:]))
    if v > MAX_TWIST_LINEAR_SPEED or w > MAX_TWIST_ANGULAR_SPEED:
        raise ValueError(f'twist beyond the bounds |v| <= {MAX_TWIST_LINEAR_SPEED} m/s, '
                         f'|omega| <= {MAX_TWIST_ANGULAR_SPEED} rad/s (largest: {v:.3g} m/s, '
                         f'{w:.3g} rad/s)')
    return xi


class SimCamera(Node):
    """sim_camera: see the module docstring and the package README."""

    def __init__(self, **kwargs):
        super().__init__('sim_camera', namespace='slvs', **kwargs)
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES,
                                         on_change=self._on_parameters_changed)
        self._rig = self._load_rig()
        self._scene = self._load_scene()
        self._radiometry = self.parameters.build(Radiometry)
        noise = self.parameters.build(Noise) if self._p('noise') else None
        optics, self._robot = Optics(), RobotModel()
        if self._p('world'):
            world = load_world(self._p('world'))
            self._scene = world.apply_to_scene(self._scene)
            self._radiometry, optics = world.radiometry, world.optics
            noise = world.noise if self._p('noise') else None
            self._robot = RobotModel(world.robot)
        # the camera's rate is the one of record: the radiometry's (offline sequences'
        # frame times) follows it; the node's flicker phase is the request stamp
        self._frame_rate = float(self._p('frame_rate'))
        if self._radiometry.frame_rate != self._frame_rate:
            self.get_logger().info(
                f'radiometry frame_rate {self._radiometry.frame_rate:g} Hz replaced by the '
                f'camera frame_rate {self._frame_rate:g} Hz')
            self._radiometry = replace(self._radiometry, frame_rate=self._frame_rate)
        self._motion_source = self._p('motion_source')
        # the amplitudes matter; the set's groups are only a placeholder for the renderer
        pw = self._rig.projector.width
        self._pattern_set = PatternSet((PatternGroup(float(pw), 3),), pw,
                                       self._rig.projector.height,
                                       self._p('amplitude_offset'), self._p('amplitude'))
        self._board_scene = self._p('scene') == 'board'
        self._renderer = self._target = None
        if self._board_scene:
            self._w_T_board = vector_to_matrix(self._p('board_pose'), 'board_pose')
            self._noise = noise
            self._target = TargetRenderer(self._rig, self._load_board(), noise=noise,
                                          radiometry=self._radiometry)
        else:
            self._renderer = Renderer(self._rig, self._scene, self._pattern_set, noise=noise,
                                      radiometry=self._radiometry, optics=optics)
        self._nominal_exposure = (self._p('nominal_exposure') or self._radiometry.exposure_time
                                  or DEFAULT_NOMINAL_EXPOSURE)
        seed = self._p('seed')
        self._rng = np.random.default_rng(None if seed < 0 else seed)

        self._lock = threading.Lock()
        self._integrator = TwistIntegrator(self._initial_pose(), self._p('cmd_timeout'),
                                           time.monotonic())

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        stream = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self._image_pub = self.create_publisher(Image, 'camera/image_raw', stream)
        self._cam_info_pub = self.create_publisher(CameraInfo, 'camera/camera_info', latched)
        self._proj_info_pub = self.create_publisher(CameraInfo, 'projector/camera_info',
                                                    latched)
        self._pose_pub = self.create_publisher(PoseStamped, 'sim/camera_pose', reliable)
        self._gt_pub = self.create_publisher(ServoFeatures, 'sim/ground_truth', reliable)
        self.create_subscription(PatternRequest, 'projector/pattern', self._on_request, stream)
        self.create_subscription(PoseStamped, 'sim/set_camera_pose', self._on_set_pose,
                                 reliable)
        if self._motion_source == 'twist':
            self.create_subscription(Twist, 'cmd_vel', self._on_twist, reliable)
        else:
            # Keep only the newest pose: under load a backlog of 250 Hz poses would make
            # the camera trail the robot, and a capture after a move render the old pose.
            latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
            self.create_subscription(PoseStamped, 'sim/flange_pose', self._on_flange,
                                     latest)
        self._publish_camera_info()

        self._queue = deque()
        self._queue_cond = threading.Condition()
        self._stopping = False
        self._publish_lock = threading.Lock()
        self._sequence_pose = {}            # sequence_id -> pose of its first request
        self._sequence_start = {}           # sequence_id -> monotonic time of its frame 0
        self._geometry_cache = deque(maxlen=2)
        self._warned = set()
        self._worker = threading.Thread(target=self._work, name='sim_camera_render',
                                        daemon=True)
        self._worker.start()
        self.create_timer(1.0 / self._p('integration_rate'), self._tick)
        cam = self._rig.camera
        self.get_logger().info(
            f'sim_camera: {cam.width} x {cam.height}, {self._radiometry.bit_depth}-bit, '
            f'motion from {self._motion_source}, initial features '
            f'{np.round(self._features_of(self._integrator.pose)[0], 4).tolist()}')

    # -- parameters ------------------------------------------------------------------------

    def _p(self, name):
        return self.parameters[name]

    def _on_parameters_changed(self, changed):
        if 'cmd_timeout' in changed:
            with self._lock:
                self._integrator.timeout = changed['cmd_timeout']

    def _load_rig(self):
        path = self._p('rig_file')
        return load_rig(path) if path else default_rig(self._p('binning'))

    def _load_board(self):
        from slvs_phase.calibrate.board import Board
        path = self._p('board_file')
        if not path:
            return Board()
        import yaml
        with open(path) as f:
            d = yaml.safe_load(f)
        if isinstance(d, dict) and 'board' in d:      # a capture manifest
            d = d['board']
        return Board.from_dict(d)

    def _load_scene(self):
        path = self._p('scene_file')
        if path:
            return load_scene(path)
        return self.parameters.build(
            PipeScene, w_T_pipe=vector_to_matrix(self._p('pipe_pose'), 'pipe_pose'))

    def _initial_pose(self):
        mode = self._p('initial_pose_from')
        if mode == 'features':
            c_T_pipe = pose_from_features(self._p('initial_features'),
                                          self._p('initial_roll'))
            return ground_truth.world_camera_pose(self._scene.w_T_pipe, c_T_pipe)
        if mode == 'camera_pose':
            return vector_to_matrix(self._p('initial_camera_pose'), 'initial_camera_pose')
        raise ValueError(f"initial_pose_from must be 'features' or 'camera_pose', "
                         f'got {mode!r}')

    # -- motion ----------------------------------------------------------------------------

    def _on_twist(self, msg):
        try:
            xi = twist_from_msg(msg)
            with self._lock:
                self._integrator.command(xi, time.monotonic())
        except ValueError as exc:
            self.get_logger().warning(f'cmd_vel ignored: {exc}')

    def _on_flange(self, msg):
        try:
            w_T_e = pose_to_matrix(msg.pose, 'sim/flange_pose')
        except ValueError as exc:
            self.get_logger().warning(f'sim/flange_pose ignored: {exc}')
            return
        now = time.monotonic()
        w_T_e = self._robot.reached(w_T_e, now)      # where the real flange is (world model)
        with self._lock:
            self._integrator.set_pose(w_T_e @ self._rig.e_T_c, now)

    def _on_set_pose(self, msg):
        try:
            w_T_c = pose_to_matrix(msg.pose, 'sim/set_camera_pose')
        except ValueError as exc:
            self.get_logger().warning(f'sim/set_camera_pose ignored: {exc}')
            return
        if self._motion_source == 'flange_pose':
            self.get_logger().warning('sim/set_camera_pose: the next sim/flange_pose will '
                                      'override this pose (motion_source is flange_pose)')
        with self._lock:
            self._integrator.set_pose(w_T_c, time.monotonic())
        self._tick()

    def _current_pose(self):
        with self._lock:
            return self._integrator.advance(time.monotonic())

    def _features_of(self, w_T_c):
        c_T_pipe = ground_truth.camera_pipe_pose(w_T_c, self._scene.w_T_pipe)
        try:
            return ground_truth.features(c_T_pipe), ''
        except ValueError as exc:
            return np.full(5, np.nan), str(exc)

    def _tick(self):
        w_T_c = self._current_pose()
        stamp = self.get_clock().now().to_msg()
        pose = PoseStamped()
        pose.header.stamp = stamp
        pose.header.frame_id = self._p('world_frame')
        matrix_to_pose(w_T_c, pose.pose)
        self._pose_pub.publish(pose)
        s, reason = self._features_of(w_T_c)
        gt = ServoFeatures()
        gt.header.stamp = stamp
        gt.header.frame_id = self._rig.camera_frame
        array_to_features(s, valid=not reason, reason=reason, msg=gt)
        self._gt_pub.publish(gt)

    # -- camera ----------------------------------------------------------------------------

    def _publish_camera_info(self):
        for fields, pub in zip(rig_to_camera_info_fields(self._rig),
                               (self._cam_info_pub, self._proj_info_pub)):
            msg = CameraInfo()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = fields['frame_id']
            msg.width, msg.height = fields['width'], fields['height']
            msg.distortion_model = fields['distortion_model']
            msg.d = fields['d']
            msg.k, msg.r, msg.p = fields['k'], fields['r'], fields['p']
            pub.publish(msg)

    def _pattern_of(self, msg):
        """The Pattern or FlatPattern of a request (ValueError naming what is wrong)."""
        fp = msg.pattern
        direction = int(fp.direction)
        if direction not in (fp.DIRECTION_COLUMNS, fp.DIRECTION_ROWS, fp.DIRECTION_FLAT):
            raise ValueError(f'pattern direction {direction} is not columns (0), rows (1) or '
                             f'flat (2)')
        if direction != fp.DIRECTION_COLUMNS and not self._board_scene:
            raise ValueError('the pipe scene renders column fringes only (a '
                             f'{"row" if direction == fp.DIRECTION_ROWS else "flat"} pattern '
                             'was asked; scene board renders the calibration sequence)')
        if direction == fp.DIRECTION_FLAT:
            if not (math.isfinite(fp.level) and 0.0 <= fp.level <= 1.0):
                raise ValueError(f'flat pattern level {fp.level!r} is not in [0, 1] of full '
                                 f'scale')
            return FlatPattern('flat', float(fp.level))
        rows = direction == fp.DIRECTION_ROWS
        if not (math.isfinite(fp.period_px) and fp.period_px > 0 and fp.steps >= 3
                and fp.step < fp.steps):
            raise ValueError(f'pattern period {fp.period_px} px, step {fp.step} of '
                             f'{fp.steps} is not a valid phase-shift pattern')
        if fp.width_px and fp.width_px != self._rig.projector.width \
                and 'width' not in self._warned:
            self._warned.add('width')
            self.get_logger().warning(
                f'pattern requests are for a {fp.width_px} px wide projector but the rig '
                f'projector has {self._rig.projector.width} columns; rendering the period '
                f'in rig projector pixels')
        if rows and fp.height_px and fp.height_px != self._rig.projector.height \
                and 'height' not in self._warned:
            self._warned.add('height')
            self.get_logger().warning(
                f'pattern requests are for a {fp.height_px} px high projector but the rig '
                f'projector has {self._rig.projector.height} rows; rendering the period in '
                f'rig projector pixels')
        return Pattern(int(msg.index), int(fp.group), float(fp.period_px), int(fp.steps),
                       int(fp.step), 'rows' if rows else 'columns')

    def _on_request(self, msg):
        try:
            pattern = self._pattern_of(msg)
        except ValueError as exc:
            self.get_logger().warning(f'projector/pattern ignored: {exc}')
            return
        exposure = float(msg.exposure_time)
        if not (math.isfinite(exposure) and 0.0 <= exposure <= 10.0):
            self.get_logger().warning(f'projector/pattern ignored: exposure_time {exposure!r} s '
                                      f'is not in 0 .. 10 s')
            return
        light = exposure / self._nominal_exposure if exposure > 0 else 1.0
        now = time.monotonic()
        seq = int(msg.sequence_id)
        if msg.index == 0 or seq not in self._sequence_start:
            # frame 0's slot: this request's arrival (less the slots of a sequence that is
            # joined late)
            self._sequence_start = {seq: now - msg.index / self._frame_rate}
        not_before = self._sequence_start[seq] + msg.index / self._frame_rate
        w_T_c = self._current_pose()
        if self._p('freeze_pose_per_sequence'):
            seq = int(msg.sequence_id)
            if msg.index == 0 or seq not in self._sequence_pose:
                self._sequence_pose = {seq: w_T_c}
            w_T_c = self._sequence_pose[seq]
        with self._queue_cond:
            if len(self._queue) >= QUEUE_DEPTH:
                self._queue.popleft()
                self.get_logger().warning('render queue full: dropped the oldest request')
            self._queue.append((msg.header.stamp, pattern, int(msg.index), w_T_c, light,
                                not_before))
            self._queue_cond.notify()

    def _geometry(self, w_T_c):
        key = w_T_c.tobytes()
        for k, g in self._geometry_cache:
            if k == key:
                return g
        if self._board_scene:
            g = self._target.geometry(np.linalg.inv(w_T_c) @ self._w_T_board)
        else:
            g = self._renderer.geometry(ground_truth.camera_pipe_pose(w_T_c,
                                                                      self._scene.w_T_pipe))
        self._geometry_cache.append((key, g))
        return g

    def _work(self):
        while True:
            with self._queue_cond:
                while not self._queue and not self._stopping:
                    self._queue_cond.wait()
                if self._stopping:
                    return
                stamp, pattern, index, w_T_c, light, not_before = self._queue.popleft()
            try:
                img = self._render(w_T_c, pattern, stamp, light)
            except ValueError as exc:
                self.get_logger().warning(f'cannot render this pose: {exc}')
                continue
            msg = Image()
            msg.header.stamp = stamp
            msg.header.frame_id = self._rig.camera_frame
            array_to_image(img, header=msg.header, msg=msg)
            if not self._pace(not_before, index):
                return
            # under the publish lock: once destroy_node holds it, no publish starts (a
            # publisher destroyed under a publish in flight crashed the process, SIGSEGV)
            with self._publish_lock:
                if self._stopping:
                    return
                try:
                    self._image_pub.publish(msg)
                except Exception as exc:           # the context may be shutting down
                    self.get_logger().warning(f'image publish failed: {exc}')

    def _render(self, w_T_c, pattern, stamp, light):
        """One camera image of the scene at camera pose w_T_c under `pattern`."""
        geom = self._geometry(w_T_c)
        if not self._board_scene:
            return self._renderer.frame(geom, pattern, self._rng,
                                        stamp.sec + 1e-9 * stamp.nanosec, light_scale=light)
        amplitudes = (self._p('amplitude_offset'), self._p('amplitude'))
        signal = self._target.signal(geom, pattern, amplitudes)
        if light != 1.0:
            signal = signal * np.float32(light)
        return expose(signal, self._radiometry, self._noise, self._rng)

    def _pace(self, not_before, index):
        """Hold a frame until its slot (monotonic time `not_before`); False when stopping.

        A frame ready more than one frame period after its slot means the renderer cannot
        keep the camera's rate: logged once, and the frame goes out at once.
        """
        late = time.monotonic() - not_before
        if late > 1.0 / self._frame_rate and 'rate' not in self._warned:
            self._warned.add('rate')
            self.get_logger().warning(
                f'sim_camera cannot keep {self._frame_rate:g} fps: frame {index} was ready '
                f'{1e3 * late:.0f} ms after its slot; frames go out as they are ready')
        with self._queue_cond:
            while not self._stopping:
                wait = not_before - time.monotonic()
                if wait <= 0.0:
                    return True
                self._queue_cond.wait(wait)
        return False

    def destroy_node(self):
        with self._queue_cond:
            self._stopping = True
            self._queue_cond.notify_all()
        with self._publish_lock:
            pass                       # a publish in flight ends; none starts after this
        self._worker.join(5.0)
        return super().destroy_node()


def main(args=None):
    """Run the sim_camera (exit status: 0, or 2 for a refused start-up parameter)."""
    # its own process: OpenCV's defocus blurs on the render thread alone (two cv2 threads
    # cost 2 x the CPU and 2.5 x the wall time per blur on a loaded 2-core machine); a
    # composed process keeps OpenCV's setting
    cv2.setNumThreads(1)
    return run_node(SimCamera, args, name='sim_camera')


if __name__ == '__main__':
    raise SystemExit(main())
