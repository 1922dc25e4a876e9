"""Calibration capture through the running graph (`calibrate capture rig|hand_eye`).

For every view: the robot goes to the view's flange pose through a *placer*, the
trigger_driver's `capture` service captures one calibration view (Capture.Request.kind =
KIND_CALIBRATION: white, black, a column and a row fringe set, slvs_phase.patterns
.CalibrationSequence), the FringeFrames of that sequence are collected from
`fringe/frames`, the view is analysed at once (corners found, lit, blur: one progress
line) and written into the capture folder with the flange pose b_T_e the robot reports
(hand-eye). The folder is staged (`<out>.partial`, renamed at the end): on Ctrl-C or an
error nothing half-written is left under `<out>`.

Placers (`place(b_T_e) -> reached b_T_e`, flange in base / world, m):

- `FlangePlacer` (sim_egm): sim/move_flange (RAPID's MoveL in sim_egm_robot), the reached
  pose read on sim/flange_pose, then waits until the simulated camera (sim/camera_pose)
  moved and holds still;
- `CameraPlacer` (sim_twist, sim_camera alone): sim/set_camera_pose with w_T_c = b_T_e
  e_T_c, the reached camera pose on sim/camera_pose back through e_T_c;
- `ManualPlacer` (a real cell): prints the pose wanted (if any), waits for Enter while the
  operator jogs the robot (or runs a RAPID MoveL to the listed pose), reads the flange pose
  on robot/pose (egm_bridge: flange in the base frame).

Poses come from a YAML list (`load_pose_list`, any placer) or, in simulation, are drawn
around the board (`sim_view_poses`: slvs_sim.target.random_board_poses through the
board's pose in the world and e_T_c).
"""

import os
import threading
import time

import numpy as np
from slvs_phase.calibration import pose_from_dict
from slvs_phase.patterns import calibration_sequence_from_frames
from slvs_sim.pose_tracker import pose_close, PoseTracker
import yaml

DIRECTIONS = {0: 'columns', 1: 'rows', 2: 'flat'}


class LiveCaptureError(RuntimeError):
    """The graph did not do what a live capture asked; the message says what."""


# -- poses ------------------------------------------------------------------------------

def load_pose_list(path):
    """Flange poses b_T_e of a YAML list, in order.

    Each entry is {translation: [x, y, z], rotation: [qx, qy, qz, qw]} (m), or
    {name: ..., b_T_e: {translation, rotation}}. Returns a list of (4, 4) arrays;
    ValueError naming the bad entry.
    """
    with open(path) as f:
        data = yaml.safe_load(f)
    if isinstance(data, dict) and 'poses' in data:
        data = data['poses']
    if not isinstance(data, list) or not data:
        raise ValueError(f'{path}: expected a non-empty list of poses {{translation, '
                         f'rotation}} (or {{poses: [...]}})')
    out = []
    for k, e in enumerate(data):
        if isinstance(e, dict) and 'b_T_e' in e:
            e = e['b_T_e']
        out.append(pose_from_dict(e, f'{path}: pose {k}'))
    return out


def pose_from_vector(values, what='pose'):
    """(4, 4) of [x, y, z, qx, qy, qz, qw] (m); ValueError naming `what`."""
    from slvs_phase.ros.conversions import vector_to_matrix
    return vector_to_matrix(values, what)


def sim_view_poses(board, n, w_T_board, e_T_c, seed=0):
    """`n` flange poses w_T_e that show the board from spread, tilted views (simulation).

    slvs_sim.target.random_board_poses (camera-relative board poses, seed `seed`: the
    poses `calibrate simulate` renders) turned into flange poses for a board at
    `w_T_board` and a camera at `e_T_c` on the flange.
    """
    from slvs_sim import target
    return target.flange_poses_for_views(target.random_board_poses(board, n, seed=seed),
                                         w_T_board, e_T_c)


# -- placers ----------------------------------------------------------------------------

def _pose_msg(node, T):
    from geometry_msgs.msg import PoseStamped
    from slvs_phase.ros.conversions import matrix_to_pose
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.header.stamp = node.get_clock().now().to_msg()
    matrix_to_pose(np.asarray(T, float), msg.pose)
    return msg


def _wait_subscribed(pub, timeout, topic):
    end = time.monotonic() + timeout
    # rclpy has no matched event for a subscription count query: a bounded poll
    while pub.get_subscription_count() == 0:
        if time.monotonic() > end:
            raise LiveCaptureError(f'nobody subscribes to {topic} within {timeout} s: is the '
                                   f'simulator running?')
        time.sleep(0.02)


class _SettledCamera:
    """Waits until sim/camera_pose moved away from a pose and holds still.

    Moved: away from the pose before the move (and, with `expected`, within 5 mm / 0.02
    rad of it: a world with robot errors puts the camera near, not at, b_T_e e_T_c);
    still: two consecutive poses within 0.1 mm / 1 mrad (the repeatability of such a
    world moves it by micrometres from one flange pose message to the next).
    """

    def __init__(self, node):
        self.tracker = PoseTracker(node, 'sim/camera_pose')

    def current(self, timeout):
        return self.tracker.wait_for(after=self.tracker.clock(), timeout=timeout)

    def wait_moved(self, before, timeout, expected=None):
        end = time.monotonic() + timeout
        last = None
        while time.monotonic() < end:
            T = self.tracker.wait_for(after=self.tracker.clock(),
                                      timeout=max(end - time.monotonic(), 1e-3))
            if T is None:
                break
            moved = (before is None or not pose_close(T, before, 1e-9, 1e-9)) and (
                expected is None or pose_close(T, expected, 5e-3, 2e-2))
            if moved and last is not None and pose_close(T, last, 1e-4, 1e-3):
                return T
            last = T if moved else None
        raise LiveCaptureError(f'the simulated camera did not follow the robot within '
                               f'{timeout} s (sim/camera_pose)')


class FlangePlacer:
    """sim_egm: MoveL through sim/move_flange; the reached flange pose on `pose_topic`.

    Parameters
    ----------
    node : rclpy Node (spun by the caller's executor)
    timeout : float
        Bound on every wait, s.
    pose_topic : str
        Where the robot reports its flange pose: 'sim/flange_pose' (sim_egm_robot) or
        'robot/pose' (egm_bridge, what a real cell knows).
    e_T_c : (4, 4), optional
        The camera on the flange (the rig the simulator renders): the camera is taken to
        have followed once it is near b_T_e e_T_c.
    """

    def __init__(self, node, timeout=30.0, pose_topic='sim/flange_pose', e_T_c=None):
        from geometry_msgs.msg import PoseStamped
        self.node, self.timeout = node, float(timeout)
        self.pub = node.create_publisher(PoseStamped, 'sim/move_flange', 10)
        self.flange = PoseTracker(node, 'sim/flange_pose')
        self.reported = self.flange if pose_topic == 'sim/flange_pose' \
            else PoseTracker(node, pose_topic)
        self.pose_topic = pose_topic
        self.e_T_c = None if e_T_c is None else np.asarray(e_T_c, float)
        self.camera = _SettledCamera(node)

    def place(self, b_T_e):
        _wait_subscribed(self.pub, self.timeout, 'sim/move_flange')
        sent = self.flange.clock()
        here = self.flange.wait_for(after=sent - 1.0, timeout=self.timeout)
        if here is None:
            raise LiveCaptureError(f'no sim/flange_pose within {self.timeout} s: is '
                                   f'sim_egm_robot running?')
        if not pose_close(here, b_T_e, 1e-7, 1e-6):
            before = self.camera.current(self.timeout)
            self.pub.publish(_pose_msg(self.node, b_T_e))
            if self.flange.wait_close(b_T_e, sent, self.timeout) is None:
                raise LiveCaptureError(f'the robot did not reach the view pose within '
                                       f'{self.timeout} s (sim/flange_pose)')
            expected = None if self.e_T_c is None else np.asarray(b_T_e, float) @ self.e_T_c
            self.camera.wait_moved(before, self.timeout, expected)
        T = self.reported.wait_for(after=self.reported.clock(), timeout=self.timeout)
        if T is None:
            raise LiveCaptureError(f'no flange pose on {self.pose_topic} within '
                                   f'{self.timeout} s')
        return T


class CameraPlacer:
    """sim_twist / sim_camera alone: sim/set_camera_pose; `e_T_c` converts flange poses."""

    def __init__(self, node, e_T_c, timeout=30.0):
        from geometry_msgs.msg import PoseStamped
        self.node, self.timeout = node, float(timeout)
        self.e_T_c = np.asarray(e_T_c, float)
        self.pub = node.create_publisher(PoseStamped, 'sim/set_camera_pose', 10)
        self.pose = PoseTracker(node, 'sim/camera_pose')

    def place(self, b_T_e):
        _wait_subscribed(self.pub, self.timeout, 'sim/set_camera_pose')
        w_T_c = np.asarray(b_T_e, float) @ self.e_T_c
        sent = self.pose.clock()
        self.pub.publish(_pose_msg(self.node, w_T_c))
        T = self.pose.wait_close(w_T_c, sent, self.timeout, 1e-7, 1e-6)
        if T is None:
            raise LiveCaptureError(f'the simulated camera did not take the view pose within '
                                   f'{self.timeout} s (sim/camera_pose)')
        return T @ np.linalg.inv(self.e_T_c)


class ManualPlacer:
    """A real cell: the operator jogs the robot and presses Enter; pose from `pose_topic`."""

    def __init__(self, node, timeout=10.0, pose_topic='robot/pose', ask=input, say=print):
        self.node, self.timeout, self.pose_topic = node, float(timeout), pose_topic
        self.pose = PoseTracker(node, pose_topic)
        self.ask, self.say = ask, say

    def place(self, b_T_e=None):
        if b_T_e is not None:
            from slvs_phase.calibration import pose_to_dict
            d = pose_to_dict(np.asarray(b_T_e, float))
            self.say(f'move the robot to flange pose translation {d["translation"]} m, '
                     f'rotation {d["rotation"]} (qx qy qz qw)')
        self.ask('jog the robot so that the camera sees the whole board, hold still, '
                 'press Enter ')
        T = self.pose.wait_for(after=self.pose.clock(), timeout=self.timeout)
        if T is None:
            raise LiveCaptureError(f'no flange pose on {self.pose_topic} within '
                                   f'{self.timeout} s: is egm_bridge running?')
        return T


# -- frames -----------------------------------------------------------------------------

def frame_description(msg):
    """The metadata of a FringeFrame as calibration_sequence_from_frames wants it."""
    p = msg.pattern
    return {'direction': DIRECTIONS.get(int(p.direction), f'unknown {int(p.direction)}'),
            'level': float(p.level), 'group': int(p.group), 'step': int(p.step),
            'group_periods_px': [float(v) for v in msg.group_periods_px],
            'group_steps': [int(v) for v in msg.group_steps],
            'width': int(p.width_px), 'height': int(p.height_px)}


class FrameCollector:
    """Keeps the calibration FringeFrames of the last sequences from fringe/frames."""

    def __init__(self, node, keep=3):
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from slvs_msgs.msg import FringeFrame
        self._kind = FringeFrame.KIND_CALIBRATION
        self._cv = threading.Condition()
        self._seqs = {}
        self._keep = int(keep)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.sub = node.create_subscription(FringeFrame, 'fringe/frames', self._on, qos)

    def _on(self, msg):
        if int(msg.kind) != self._kind:
            return
        with self._cv:
            sid = int(msg.sequence_id)
            self._seqs.setdefault(sid, {})[int(msg.index)] = msg
            while len(self._seqs) > self._keep:
                del self._seqs[min(self._seqs)]
            self._cv.notify_all()

    def wait(self, sequence_id, count, timeout):
        """The `count` frames of a sequence in index order (LiveCaptureError on timeout)."""
        with self._cv:
            ok = self._cv.wait_for(lambda: len(self._seqs.get(sequence_id, {})) >= count,
                                   timeout)
            frames = self._seqs.pop(sequence_id, {})
        if not ok:
            raise LiveCaptureError(f'sequence {sequence_id}: {len(frames)} of {count} frames '
                                   f'arrived on fringe/frames within {timeout} s')
        return [frames[k] for k in range(count)]


def frames_to_view(msgs):
    """(frames (count, H, W), CalibrationSequence) of one captured sequence's messages."""
    from slvs_phase.ros.conversions import image_to_array
    desc = [frame_description(m) for m in msgs]
    seq = calibration_sequence_from_frames(desc, desc[0]['width'], desc[0]['height'])
    images = [image_to_array(m.image, accept=('mono8', 'mono16')) for m in msgs]
    if len({(i.shape, i.dtype) for i in images}) != 1:
        raise ValueError('the frames of one view differ in size or dtype')
    return np.stack(images), seq


# -- the capture ------------------------------------------------------------------------

class LiveCapture:
    """Captures calibration views through the trigger_driver (see the module docstring).

    Parameters
    ----------
    node : rclpy Node, spun by the caller's executor in another thread
    timeout : float
        Bound on the capture service and on the frames, s.
    """

    def __init__(self, node, timeout=120.0):
        from slvs_msgs.srv import Capture
        self.node, self.timeout = node, float(timeout)
        self._Capture = Capture
        self.client = node.create_client(Capture, 'capture')
        self.frames = FrameCollector(node)

    def wait_ready(self, timeout=None):
        """Wait for the capture service and for fringe/frames to be connected."""
        timeout = self.timeout if timeout is None else timeout
        if not self.client.wait_for_service(timeout_sec=timeout):
            raise LiveCaptureError(f'no capture service within {timeout} s: is the '
                                   f'trigger_driver running?')
        end = time.monotonic() + timeout
        while self.frames.sub.get_publisher_count() == 0:
            if time.monotonic() > end:
                raise LiveCaptureError(f'nobody publishes fringe/frames within {timeout} s')
            time.sleep(0.02)

    def view(self, attempts=3):
        """Capture one view; returns (frames (count, H, W), CalibrationSequence)."""
        req = self._Capture.Request()
        req.kind = self._Capture.Request.KIND_CALIBRATION
        last = ''
        for attempt in range(attempts):
            fut = self.client.call_async(req)
            done = threading.Event()
            fut.add_done_callback(lambda _f: done.set())
            if not done.wait(self.timeout):
                self.client.remove_pending_request(fut)
                raise LiveCaptureError(f'the capture service did not answer within '
                                       f'{self.timeout} s')
            res = fut.result()
            if res.success:
                msgs = self.frames.wait(int(res.sequence_id), int(res.frames), self.timeout)
                return frames_to_view(msgs)
            last = res.message
            if 'calibration captures need' in last or 'kind must be' in last:
                break
        raise LiveCaptureError(f'capture refused: {last}')


def capture_views(kind, out_dir, placer, live, poses, board, progress=print, fmt='png'):
    """Capture `poses` views into a staged capture folder; returns `out_dir`.

    Parameters
    ----------
    kind : {'rig', 'hand_eye'}
    out_dir : path
        Must not hold a capture; written as `<out_dir>.partial`, renamed when complete.
    placer : FlangePlacer, CameraPlacer or ManualPlacer
    live : LiveCapture
    poses : list of (4, 4) or None
        Flange poses b_T_e in order (None entries: the operator chooses, ManualPlacer).
    board : slvs_phase.calibrate.board.Board
    progress : callable(str)
        One line per view.
    fmt : {'png', 'npy'}
    """
    from slvs_phase.calibrate.capture import CaptureWriter
    from slvs_phase.calibrate.rig import analyse_view
    writer = None
    n = len(poses)
    try:
        for k, b_T_e in enumerate(poses):
            reached = placer.place(b_T_e)
            frames, seq = live.view()
            if writer is None:
                writer = CaptureWriter(out_dir, kind, board, seq, fmt, staged=True)
            elif seq != writer.sequence:
                raise LiveCaptureError('the trigger_driver changed its calibration sequence '
                                       'during the capture (calibration.* parameters)')
            name = f'view_{len(writer.views):03d}'
            if kind == 'rig':
                v = analyse_view(name, frames, board, seq)
                line = (f'{len(v.ids)} corners, {int(np.isfinite(v.projector_px[:, 0]).sum())}'
                        f' lit, blur {v.blur_px:.2f} px'
                        + (f'; projector: {v.projector_reason}' if v.projector_reason else '')
                        if v.used else f'kept, but the calibration will skip it: {v.reason}')
            else:
                line = _hand_eye_line(frames[0], board)
            writer.add_view(frames, reached if kind == 'hand_eye' else None)
            t = reached[:3, 3]
            progress(f'[{k + 1}/{n}] {name}: flange at ({t[0]:.3f}, {t[1]:.3f}, '
                     f'{t[2]:.3f}) m; {line}')
        if writer is None:
            raise LiveCaptureError('no view was captured')
        writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    progress(f'capture written to {out_dir} ({len(writer.views)} views)')
    return out_dir


def _hand_eye_line(white, board):
    from slvs_phase.calibrate.board import detect
    det = detect(board, white, 6)
    if det is None:
        return 'kept, but the calibration will skip it: board not found'
    return f'{len(det.ids)} corners'


def staged_path_free(out_dir):
    """Raise ValueError when `out_dir` already holds files (a live capture makes a new one)."""
    if os.path.isdir(out_dir) and os.listdir(out_dir):
        raise ValueError(f'{out_dir} exists and is not empty; a live capture writes a new '
                         f'folder')
