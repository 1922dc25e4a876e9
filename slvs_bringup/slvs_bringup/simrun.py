"""A simulated path run: scenario, graph, teach, cell; shared by the demo, tests and benches.

`SimRun` draws the true world from the nominal one (slvs_bringup.evaluation), starts the
graph of a simulation variant with the simulator rendering the true world and the
perception / robot side using the nominal calibration, and offers the steps of a run:
teach s* at the exact torch pose of a point, a path-optimizer cell (the emulated RAPID
program for sim_egm, the direct camera placement for sim_twist), evaluation.
"""

import math
import os
import time

import numpy as np
from slvs_bringup import bringup, evaluation, path_io, rapid
from slvs_bringup.cells import CellError, RapidCell, SimCameraCell
from slvs_bringup.path_optimizer import callback_logger, PathOptimizer
from slvs_bringup.rosutil import GraphPeer, wait_until
from slvs_bringup.servo_client import pose_close, PoseTracker, ServoClient
from slvs_bringup.supervisor import Supervisor
from slvs_phase.calibration import default_rig, load_rig, save_rig
from slvs_phase.ros.conversions import (matrix_to_pose as matrix_to_pose_msg,
                                        matrix_to_vector as pose_to_vector)
from slvs_sim.pose_tracker import LatestMessage
from slvs_sim.rapid_emulator import SimRapidController


def demo_path(n_points, step_deg=5.0):
    """`n_points` points every `step_deg` centred on the top of the pipe (angle 0)."""
    step = math.radians(step_deg)
    return path_io.circumferential_path(n_points, step, start=-step * (n_points - 1) / 2)


def nominal_scenario(camera_binning=2):
    """The nominal world with the default rig at 2560 / `camera_binning` columns."""
    rig = default_rig(1)
    if camera_binning != 1:
        rig.camera = rig.camera.scaled(camera_binning)
    return evaluation.Scenario(rig_true=rig, rig_nominal=rig)


def graph_overrides(scenario, run_dir, start_world_T_e, seed, rig_file=None):
    """Per-node parameters that put the scenario into the graph.

    The simulator renders the true world; the feature extractor and the EGM bridge use
    the nominal calibration (what a real cell would know), or the rig YAML `rig_file`
    (e.g. the cell's calibration) when given.
    """
    true_file = os.path.join(run_dir, 'rig_true.yaml')
    nominal = os.path.join(run_dir, 'rig_nominal.yaml')
    save_rig(scenario.rig_true, true_file)
    save_rig(scenario.rig_nominal, nominal)
    if rig_file is not None:
        nominal = os.path.abspath(rig_file)
    return {
        'sim_camera': {
            'rig_file': true_file,
            'radius': scenario.radius_true, 'gap': scenario.gap_width,
            'pipe_pose': pose_to_vector(scenario.world_T_pipe_true),
            'initial_pose_from': 'camera_pose',
            'initial_camera_pose': pose_to_vector(start_world_T_e @ scenario.rig_true.e_T_c),
            'seed': int(seed)},
        'feature_extractor': {'calibration_file': nominal, 'radius': scenario.radius_nominal},
        'egm_bridge': {'rig_calibration': nominal},
        'sim_egm_robot': {'initial_flange_pose': pose_to_vector(start_world_T_e)},
    }


def merge_overrides(a, b):
    out = {k: dict(v) for k, v in a.items()}
    for k, v in (b or {}).items():
        out.setdefault(k, {}).update(v)
    return out


class _ModelDesiredOptimizer(PathOptimizer):
    """A PathOptimizer whose goal of point k carries `desired_of(k)` (per-point model s*)."""

    desired_of = None

    def run_point(self, k):
        self.desired = self.desired_of(k)
        return super().run_point(k)


class SimRun:
    """One simulated run of `n_points` points (use as a context manager).

    Parameters
    ----------
    variant : {'sim_egm', 'sim_twist'}
    run_dir : str
        Graph logs, params, rig files.
    n_points, seed : int
        Path length and the seed of the injected errors.
    magnitudes : ErrorMagnitudes, optional
        Default: slvs_bringup.evaluation.ErrorMagnitudes().
    camera_binning : int
        2 for 1280 x 1024 (default), 4 for a quick 640 x 512 test camera, 1 for 2560 x 2048.
    overrides : dict
        Extra {node: {param: value}}, applied last.
    start_at : {'teach', 'olp'}
        Where the robot starts: the exact pose of point 0 (to teach) or its OLP target
        (an attribute; read by `start`).
    world : str, optional
        slvs_sim world preset or file for sim_camera (its robot errors also move the
        evaluated torch: reached = RobotModel.reached(commanded)); None: the ideal world.
    rig_file : str, optional
        Rig YAML the perception and robot side use instead of the nominal rig (the
        calibrated cell); its e_T_t (a calibrated TCP) enters the model desired features
        only, the robot side keeps the nominal tool (the offline program's tooldata).
    """

    def __init__(self, variant, run_dir, n_points=8, seed=2, magnitudes=None,
                 camera_binning=2, composed=False, overrides=None, echo=False, log=print,
                 start_at='teach', world=None, rig_file=None):
        if variant not in ('sim_egm', 'sim_twist'):
            raise ValueError(f'SimRun runs sim_egm or sim_twist, not {variant!r}')
        self.variant, self.run_dir, self.seed = variant, os.path.abspath(run_dir), seed
        os.makedirs(self.run_dir, exist_ok=True)
        self.scenario = evaluation.inject_errors(
            nominal_scenario(camera_binning),
            evaluation.ErrorMagnitudes() if magnitudes is None else magnitudes, seed)
        self.path = demo_path(n_points)
        self.path.world_T_pipe = self.scenario.world_T_pipe_nominal
        self.e_T_t = self.scenario.rig_nominal.e_T_t
        self.rig_file = rig_file
        # the rig the perception and robot side believe (nominal or calibrated)
        self.rig_used = load_rig(rig_file) if rig_file else self.scenario.rig_nominal
        self.olp = [evaluation.flange_target(self.path.world_T_pipe, p.pipe_T_t, self.e_T_t)
                    for p in self.path]
        self.log = log
        self.start_at = start_at
        # world: a slvs_sim.world preset name (None: the nodes' defaults, the ideal world)
        from slvs_sim.robot_model import RobotModel
        from slvs_sim.world import load_world
        self.world = load_world(world) if world else None
        # the robot errors act where a robot moves the camera: sim_egm
        self.robot = RobotModel(self.world.robot) if self.world and variant == 'sim_egm' \
            else RobotModel()
        if self.world:
            # a world renders a heavier scene: longer frame and capture timeouts
            overrides = merge_overrides({'sim_camera': {'world': world},
                                         'sim_egm_robot': {'lag': self.world.robot.egm_lag},
                                         'trigger_driver': {'timing.frame_timeout': 60.0},
                                         'servo_controller': {'capture_timeout': 120.0}},
                                        overrides)
        self._overrides = overrides
        self._sup_args = {'composed': composed, 'echo': echo, 'on_death': 'keep', 'log': log}
        self.specs = None
        self.supervisor = None
        self.peer = None
        self.servo = None
        self._link = None
        self._features = None

    def exact_pose(self, k):
        """The flange pose that puts the true torch exactly at point k of the true pipe."""
        return self.robot.command_for(evaluation.flange_target(
            self.scenario.world_T_pipe_true, self.path[k].pipe_T_t, self.scenario.rig_true.e_T_t))

    def start(self, timeout=120.0):
        from slvs_msgs.msg import ServoFeatures
        start = self.exact_pose(0) if self.start_at == 'teach' else self.olp[0]
        self.specs = bringup.node_specs(self.variant, overrides=merge_overrides(
            graph_overrides(self.scenario, self.run_dir, start, self.seed, self.rig_file),
            self._overrides))
        self.supervisor = Supervisor(self.specs, os.path.join(self.run_dir, 'graph'),
                                     **self._sup_args)
        self.supervisor.start()
        try:
            self.supervisor.wait_for_nodes(timeout)
            self.peer = GraphPeer(f'slvs_simrun_{os.getpid()}')
            self.servo = ServoClient(self.peer.node, self.peer.executor)
            self.servo.wait_ready(timeout)
            # the graph is connected when the simulator listens to the driver's patterns
            node = self.peer.node
            if not wait_until(lambda: node.count_subscribers('projector/pattern') > 0
                              and node.count_publishers('projector/pattern') > 0
                              and node.count_subscribers('phase/map') > 0, timeout):
                raise CellError(f'the graph did not connect within {timeout} s')
            self._features = LatestMessage(self.peer.node, ServoFeatures, 'features')
        except BaseException:
            self.close()
            raise
        return self

    def place(self, world_T_e, timeout=30.0):
        """Put the flange (sim_egm) or the camera (sim_twist) at a pose, wait until there."""
        from geometry_msgs.msg import PoseStamped
        node = self.peer.node
        if not hasattr(self, '_place_pub'):
            topic = 'sim/move_flange' if self.variant == 'sim_egm' else 'sim/set_camera_pose'
            self._place_pub = node.create_publisher(PoseStamped, topic, 10)
            self._place_pose = PoseTracker(node, 'sim/flange_pose' if self.variant == 'sim_egm'
                                           else 'sim/camera_pose')
        T = world_T_e if self.variant == 'sim_egm' else \
            world_T_e @ self.scenario.rig_true.e_T_c
        msg = PoseStamped()
        msg.header.frame_id = 'world'
        matrix_to_pose_msg(T, msg.pose)
        # rclpy has no event for a matched subscription: a bounded graph poll
        wait_until(lambda: self._place_pub.get_subscription_count() > 0, timeout)
        sent = self._place_pose.clock()
        here = self._place_pose.wait_for(after=sent - 1.0, timeout=5.0)
        if here is not None and pose_close(here, T, 1e-7, 1e-6):
            return      # already there (the emulator's timed MoveL cannot move by zero)
        self._place_pub.publish(msg)
        if self._place_pose.wait_close(T, sent, timeout) is None:
            raise CellError(f'the simulator did not take the pose within {timeout} s')
        if self.variant == 'sim_egm':   # and the simulated camera followed the flange
            if not hasattr(self, '_camera_pose'):
                self._camera_pose = PoseTracker(node, 'sim/camera_pose')
            T_c = self.robot.reached(T) @ self.scenario.rig_true.e_T_c
            if self._camera_pose.wait_close(T_c, sent, timeout) is None:
                raise CellError(f'the simulated camera did not follow within {timeout} s')

    def capture_features(self, timeout=180.0, attempts=3, retry_interval=1.0):
        """One capture; returns the ServoFeatures it produced (valid or not).

        A refused capture (discovery between the driver and the simulator may lag) is
        asked again up to `attempts` times, `retry_interval` s apart.
        """
        asked = self._features.clock()
        for attempt in range(attempts):
            try:
                self.servo.capture(timeout)
                break
            except CellError:
                if attempt == attempts - 1:
                    raise
                self.log(f'capture refused, asking again in {retry_interval} s')
                time.sleep(retry_interval)
        f = self._features.wait_for(after=asked, timeout=timeout)
        if f is None:
            raise CellError(f'no features within {timeout} s of a capture')
        return f

    def teach(self, k=0, timeout=300.0):
        """Place the torch exactly at point k, capture, teach s* from those features.

        A first capture warms the graph up (the decoder compiles its kernels on first use,
        which can take longer than the servo's feature_max_age).
        """
        self.place(self.exact_pose(k))
        self.capture_features(timeout)
        f = self.capture_features(timeout)
        if not f.valid:
            raise CellError(f'the features at the teach pose are invalid: {f.reason}')
        # teach exactly this set (not 'the latest'): under load the pipeline can take longer
        # than the servo's feature_max_age, and the set is known to belong to this pose
        return self.servo.teach(f)

    def teach_features(self, s):
        """Teach given s* = [x_o, y_s, z_o, u, w] (a resumed run reuses the first teach)."""
        from slvs_msgs.msg import ServoFeatures
        return self.servo.teach(ServoFeatures(x_o=s[0], y_s=s[1], z_o=s[2], u=s[3], w=s[4],
                                              valid=True))

    def use_rig_file(self, rig_file):
        """Let the perception and robot side use the rig YAML `rig_file` (before `start`)."""
        self.rig_file = os.path.abspath(rig_file)
        self.rig_used = load_rig(self.rig_file)

    def model_desired(self, k, rig=None):
        """Model s* (5,) of point k: slvs_servo.desired from `rig` (default `rig_used`).

        The camera pose that puts the torch at the path point's pipe_T_t given the rig's
        hand-eye e_T_c and tool e_T_t, seen as features (no image involved).
        """
        from slvs_servo.desired import desired_features_for_rig
        return desired_features_for_rig(self.rig_used if rig is None else rig,
                                        self.path[k].pipe_T_t)

    def make_cell(self):
        """The cell of the variant and a trajectory pose source for the plots."""
        node = self.peer.node
        if self.variant == 'sim_egm':
            targets = [T @ self.e_T_t for T in self.olp]
            # the camera-follows check compares with flange e_T_c: without robot errors only
            self._link = SimRapidController(
                node, targets, self.e_T_t, rapid.robtarget_literal,
                e_T_c_sim=self.scenario.rig_true.e_T_c if self.robot.errors.exact else None)
            return RapidCell(self._link, self.e_T_t), PoseTracker(node, 'robot/pose', True)
        return (SimCameraCell(node, self.scenario.rig_true.e_T_c),
                PoseTracker(node, 'sim/camera_pose', True))

    def optimizer(self, store, out=print, desired='taught', **kwargs):
        """A PathOptimizer on this graph; its progress lines go to `out(text)`.

        `desired`: 'taught' servos every point to the taught s*; 'model' to
        `model_desired(k)` of each point k.
        """
        if desired not in ('taught', 'model'):
            raise ValueError(f"desired must be 'taught' or 'model', not {desired!r}")
        cell, traj = self.make_cell()
        cls = PathOptimizer if desired == 'taught' else _ModelDesiredOptimizer
        opt = cls(self.path, self.e_T_t, cell, self.servo, store, trajectory=traj,
                  log=callback_logger(out), **kwargs)
        if desired == 'model':
            opt.desired_of = self._desired_msg
        return opt

    def _desired_msg(self, k):
        from slvs_msgs.msg import ServoFeatures
        s = self.model_desired(k)
        return ServoFeatures(x_o=float(s[0]), y_s=float(s[1]), z_o=float(s[2]),
                             u=float(s[3]), w=float(s[4]), valid=True)

    def evaluate(self, results):
        """Rows and summary of the paper's measures: OLP vs the stored corrected poses."""
        by_index = {r['index']: r for r in results}
        corrected = [np.asarray(by_index[k]['world_T_e']) if k in by_index else None
                     for k in range(len(self.path))]
        # the torch is where the robot really put the flange (the world's robot errors)
        rows = evaluation.evaluate_points(
            self.scenario, [self.robot.reached(T) for T in self.olp],
            [None if T is None else self.robot.reached(T) for T in corrected])
        return rows, evaluation.summarize(rows)

    def close(self):
        if getattr(self, 'servo', None) is not None:
            self.servo.close()
        if self._link is not None:
            self._link.close()
            self._link = None
        if self.peer is not None:
            self.peer.close()
            self.peer = None
        return self.supervisor.shutdown() if self.supervisor is not None else {}

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
