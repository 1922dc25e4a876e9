"""The path optimizer: walk a preplanned torch path, servo at each point, keep the result.

For each point k of the path (slvs_bringup.path_io, poses in the pipe frame, placed in the
world by the path's nominal `world_T_pipe` and the nominal tool e_T_t):

1. the cell moves the robot there (RAPID MoveL; in simulation sim/move_flange or
   sim/set_camera_pose);
2. the PC sends a `servo/servo_to` goal (slvs_msgs/action/ServoTo) and waits for it;
3. the reached pose is read back (RAPID CRobT through RWS; in simulation the emulator's
   pose) and stored, atomically, in the run folder (slvs_bringup.result_store).

A rerun after a crash or kill resumes at the first unfinished point. When all points are
done the corrected path is written as CSV, YAML and an ABB RAPID module of robtargets.

Cells (how "move there" and "read the pose" happen):

- `RapidCell` drives the RAPID program docs/rapid/SLVS_PathOpt.mod through its PERS
  variables (nSlvsPoint, bSlvsGo, bSlvsAtPoint, bSlvsConverged, bSlvsStored,
  pSlvsReached). `RwsRapidLink` reaches a real controller over RWS (abb-robot-client);
  `SimRapidController` emulates the same program against sim_egm_robot (variant b), so the
  PC side of the real-cell sequence runs unchanged in simulation.
- `SimCameraCell` (variant a) places the simulated camera directly.

See docs/path_optimizer.md.
"""

import argparse
import os
import re
import sys
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation
from slvs_bringup import path_io, rapid
from slvs_bringup.result_store import PointResultStore
from slvs_bringup.rosutil import GraphPeer, wait_future, wait_until
from slvs_phase.atomic import write_text as atomic_write_text
from slvs_phase.calibration import load_rig, pose_to_dict
from slvs_phase.ros.conversions import (matrix_to_pose as matrix_to_pose_msg,
                                        pose_to_matrix as pose_msg_to_matrix)
import yaml


class CellError(RuntimeError):
    """The robot cell did not do what was asked (timeout, bad state); the message says what."""


def pose_close(A, B, position=1e-4, angle=1e-3):
    """True when two poses differ by less than `position` m and `angle` rad."""
    dA = np.linalg.inv(A) @ B
    return (np.linalg.norm(dA[:3, 3]) < position
            and np.linalg.norm(Rotation.from_matrix(dA[:3, :3]).as_rotvec()) < angle)


class _LatestPose:
    """Keeps the newest PoseStamped of a topic as (receive time, 4 x 4)."""

    def __init__(self, node, topic, keep_history=False):
        from geometry_msgs.msg import PoseStamped
        self._lock = threading.Lock()
        self.value = None
        self.stamp = 0.0
        self.history = [] if keep_history else None
        self.recording = False
        node.create_subscription(PoseStamped, topic, self._on, 10)

    def _on(self, msg):
        T = pose_msg_to_matrix(msg.pose)
        now = time.monotonic()
        with self._lock:
            self.value, self.stamp = T, now
            if self.history is not None and self.recording:
                self.history.append((now, T[:3, 3].copy()))

    def get(self):
        with self._lock:
            return self.value, self.stamp

    def fresh(self, after):
        """The pose if one arrived after monotonic time `after`, else None."""
        with self._lock:
            return self.value if self.stamp > after else None


# --- RAPID link ------------------------------------------------------------------------------

RAPID_MODULE = 'SLVS_PathOpt'
_ROBTARGET = re.compile(r'\[\[([^\]]*)\],\[([^\]]*)\]')


def parse_robtarget(text):
    """A 4 x 4 pose (m) from a RAPID robtarget value '[[x,y,z],[q1,q2,q3,q4],...]' (mm)."""
    m = _ROBTARGET.search(text.replace(' ', ''))
    if not m:
        raise ValueError(f'not a RAPID robtarget: {text!r}')
    t = np.array([float(v) for v in m.group(1).split(',')]) / 1000.0
    q = np.array([float(v) for v in m.group(2).split(',')])
    if t.shape != (3,) or q.shape != (4,):
        raise ValueError(f'robtarget needs 3 positions and 4 quaternion values: {text!r}')
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.r_[q[1:], q[0]]).as_matrix()
    T[:3, 3] = t
    return T


class RwsRapidLink:
    """RAPID PERS variables of the SLVS_PathOpt module on a real controller, over RWS."""

    def __init__(self, url, username=None, password=None, task='T_ROB1', module=RAPID_MODULE):
        from abb_robot_client.rws import RWS
        self._rws = RWS(url, username, password)
        self.task, self.module = task, module

    def get(self, var):
        return self._rws.get_rapid_variable(f'{self.module}/{var}', self.task)

    def set(self, var, value):  # noqa: A003 (the RapidLink interface)
        self._rws.set_rapid_variable(f'{self.module}/{var}', value, self.task)


#: EgmStatus.mci_state of a running EGM session (EgmMCIState MCI_RUNNING)
MCI_RUNNING = 3


class SimRapidController:
    """The RAPID program SLVS_PathOpt emulated against sim_egm_robot (variant b).

    Holds the PERS variables in memory (the `RapidLink` interface: get / set strings) and
    runs the program's loop in a thread: on bSlvsGo it MoveL's to the robtarget of
    nSlvsPoint (sim/move_flange), waits until the flange is there, then (EGM session
    running) raises bSlvsAtPoint; on bSlvsConverged it ends the session (EGMStop:
    sim/egm_stop), stores the reached pose (CRobT: the flange pose of sim/flange_pose with
    the tool) in pSlvsReached and raises bSlvsStored.

    Parameters
    ----------
    node : rclpy Node
        Spun elsewhere; used for sim/move_flange and sim/flange_pose.
    targets_world_T_t : list of (4, 4)
        The program's robtargets pSlvsPath{1..n} (TCP in wobj0, m).
    e_T_t : (4, 4)
        The tool data tSlvsTorch (TCP in the flange).
    e_T_c_sim : (4, 4), optional
        The hand-eye the simulator renders with: MoveL then also waits until
        sim/camera_pose shows the camera at the point (a loaded simulator can lag behind
        sim/flange_pose, and a capture would see the old pose).
    """

    def __init__(self, node, targets_world_T_t, e_T_t, move_timeout=30.0, e_T_c_sim=None):
        from geometry_msgs.msg import PoseStamped
        self._node = node
        # the simulator's hand-eye: MoveL is done when the simulated camera is there too
        self._e_T_c = None if e_T_c_sim is None else np.asarray(e_T_c_sim, float)
        self._camera = _LatestPose(node, 'sim/camera_pose') if e_T_c_sim is not None else None
        self._targets = [np.asarray(T, float) for T in targets_world_T_t]
        self._e_T_t = np.asarray(e_T_t, float)
        self._vars = {'nSlvsPoint': '0', 'bSlvsGo': 'FALSE', 'bSlvsAtPoint': 'FALSE',
                      'bSlvsConverged': 'FALSE', 'bSlvsStored': 'FALSE',
                      'pSlvsReached': rapid.robtarget_literal(np.eye(4))}
        self._cond = threading.Condition()
        self._move_pub = node.create_publisher(PoseStamped, 'sim/move_flange', 10)
        from std_msgs.msg import Empty
        self._egm_stop_pub = node.create_publisher(Empty, 'sim/egm_stop', 10)
        self._empty = Empty
        self._flange = _LatestPose(node, 'sim/flange_pose')
        self._robot = _LatestPose(node, 'robot/pose')
        self._mci = [(0.0, 0)]
        from slvs_msgs.msg import EgmStatus
        node.create_subscription(EgmStatus, 'robot/egm_status',
                                 lambda m: self._mci.append((time.monotonic(), m.mci_state)),
                                 10)
        self._move_timeout = move_timeout
        self._stop = False
        self.error = None
        self._thread = threading.Thread(target=self._program, daemon=True)
        self._thread.start()

    # RapidLink
    def get(self, var):
        with self._cond:
            return self._vars[var]

    def set(self, var, value):  # noqa: A003 (the RapidLink interface)
        with self._cond:
            if var not in self._vars:
                raise ValueError(f'RAPID variable {var} is not in module {RAPID_MODULE}')
            self._vars[var] = value
            self._cond.notify_all()

    def _wait_var(self, var, value):
        with self._cond:
            while not self._stop and self._vars[var] != value:
                self._cond.wait(0.1)
            return not self._stop

    def _move_between_sessions(self, k, msg):
        """Send the MoveL while the EGM session is stopped (egm_bridge released its reference).

        Returns the time the move was sent.
        """
        asked = time.monotonic()
        if not wait_until(lambda: self._mci[-1][0] > asked, self._move_timeout, 0.002):
            raise CellError(f'no EGM status before MoveL to point {k} within '
                            f'{self._move_timeout} s')
        if self._session_running():
            self._egm_stop()     # a session still runs (e.g. the teach-in's): end it first
        sent = time.monotonic()
        self._move_pub.publish(msg)
        return sent

    def _session_running(self):
        return self._mci[-1][1] == MCI_RUNNING

    def _egm_stop(self):
        """End the session as `EGMStop egmSlvs, EGM_STOP_HOLD` does; wait until EGM reports it."""
        asked = time.monotonic()
        self._egm_stop_pub.publish(self._empty())
        if not wait_until(lambda: self._mci[-1][0] > asked and not self._session_running(),
                          self._move_timeout, 0.002):
            raise CellError(f'EGMStop: the session still runs after {self._move_timeout} s')

    def _holds(self, world_T_e, sent, hold=0.2):
        """The flange reached `world_T_e` after `sent` and stays there for `hold` s.

        (An egm_bridge that kept the old session's reference would pull the robot back
        within a few EGM cycles.)
        """
        if not wait_until(lambda: (lambda T: T is not None and pose_close(T, world_T_e))(
                self._flange.fresh(sent)), self._move_timeout):
            return False
        held = time.monotonic() + hold
        wait_until(lambda: time.monotonic() > held, 1.0)
        T_now = wait_until(lambda: self._flange.fresh(held), 5.0)
        return T_now is not None and pose_close(T_now, world_T_e, 1e-4, 1e-3)

    def _program(self):
        from geometry_msgs.msg import PoseStamped
        try:
            while self._wait_var('bSlvsGo', 'TRUE'):
                with self._cond:
                    k = int(float(self._vars['nSlvsPoint']))
                    self._vars['bSlvsGo'] = 'FALSE'
                    self._vars['bSlvsStored'] = 'FALSE'
                if not 1 <= k <= len(self._targets):
                    raise CellError(f'nSlvsPoint {k} outside 1 .. {len(self._targets)}')
                # MoveL pSlvsPath{k}, v50, fine, tSlvsTorch
                world_T_e = self._targets[k - 1] @ np.linalg.inv(self._e_T_t)
                msg = PoseStamped()
                msg.header.frame_id = 'world'
                msg.header.stamp = self._node.get_clock().now().to_msg()
                matrix_to_pose_msg(world_T_e, msg.pose)
                if not wait_until(lambda: self._move_pub.get_subscription_count() > 0,
                                  self._move_timeout):
                    raise CellError('nobody listens on sim/move_flange (sim_egm_robot)')
                sent = time.monotonic()
                here = wait_until(lambda: self._flange.fresh(sent - 1.0), 5.0)
                # a zero-length MoveL is skipped when the robot is there and its session runs
                if here is None or not self._session_running() or \
                        not pose_close(here, world_T_e, 1e-7, 1e-6):
                    for attempt in range(5):
                        sent = self._move_between_sessions(k, msg)
                        if self._holds(world_T_e, sent):
                            break
                    else:
                        raise CellError(f'the EGM session did not hold the robot at point {k} '
                                        f'after MoveL (egm_bridge kept an old reference)')
                elif not self._holds(world_T_e, sent - 1.0):
                    raise CellError(f'the robot is not at point {k}')
                arrived = time.monotonic()
                if self._camera is not None:
                    world_T_c = world_T_e @ self._e_T_c
                    ok = wait_until(lambda: (lambda T: T is not None and pose_close(
                        T, world_T_c))(self._camera.fresh(arrived)), self._move_timeout)
                    if not ok:
                        raise CellError(f'the simulated camera did not follow MoveL to point '
                                        f'{k} within {self._move_timeout} s (sim/camera_pose)')
                # the bridge reports the pose the session started from
                ok = wait_until(lambda: (lambda T: T is not None and pose_close(T, world_T_e))(
                    self._robot.fresh(arrived)), self._move_timeout)
                if not ok:
                    T_r, _ = self._robot.get()
                    got = 'none' if T_r is None else np.round(T_r[:3, 3], 5).tolist()
                    raise CellError(f'no EGM feedback at point {k} within '
                                    f'{self._move_timeout} s (robot/pose at {got}, MoveL '
                                    f'target {np.round(world_T_e[:3, 3], 5).tolist()})')
                # EGMActPose / EGMRunPose \NoWaitCond: the session runs, the PC servos
                self.set('bSlvsAtPoint', 'TRUE')
                if not self._wait_var('bSlvsConverged', 'TRUE'):
                    return
                # EGMStop; pSlvsReached := CRobT(\Tool:=tSlvsTorch \WObj:=wobj0)
                self._egm_stop()
                T_e, _ = self._flange.get()
                with self._cond:
                    self._vars['pSlvsReached'] = rapid.robtarget_literal(T_e @ self._e_T_t)
                    self._vars['bSlvsAtPoint'] = 'FALSE'
                    self._vars['bSlvsConverged'] = 'FALSE'
                    self._vars['bSlvsStored'] = 'TRUE'
                    self._cond.notify_all()
        except Exception as exc:  # reported to the PC side through `error`
            self.error = exc
            with self._cond:
                self._cond.notify_all()

    def close(self):
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(5.0)


class RapidCell:
    """The PC side of the real-cell sequence, over any RapidLink (RWS or the emulator)."""

    def __init__(self, link, e_T_t, timeout=60.0, poll=0.02):
        self.link = link
        self.e_T_t = np.asarray(e_T_t, float)
        self.timeout = timeout
        self.poll = poll

    def _wait(self, var, value, what):
        def check():
            err = getattr(self.link, 'error', None)
            if err is not None:
                raise CellError(f'RAPID program stopped: {err}')
            return self.link.get(var) == value
        if not wait_until(check, self.timeout, self.poll):
            raise CellError(f'timed out after {self.timeout} s waiting for {what} '
                            f'({RAPID_MODULE}.{var} = {value})')

    def move_to(self, k, world_T_e):
        """Ask RAPID to MoveL to point k and wait until the EGM session runs there.

        k is 0-based here, 1-based in RAPID. After a PC crash the program may still hold
        a session: at point k it is reused, at another point it is released first.
        """
        if self.link.get('bSlvsAtPoint') == 'TRUE':
            if float(self.link.get('nSlvsPoint')) == k + 1:
                return
            self.link.set('bSlvsConverged', 'TRUE')
            self._wait('bSlvsStored', 'TRUE', 'the program to release an old session')
        self.link.set('bSlvsConverged', 'FALSE')
        self.link.set('nSlvsPoint', str(k + 1))
        self.link.set('bSlvsGo', 'TRUE')
        self._wait('bSlvsAtPoint', 'TRUE', f'the robot at point {k + 1}')

    def finish(self, k):
        """Tell RAPID the servo is done; returns the stored reached flange pose world_T_e."""
        self.link.set('bSlvsConverged', 'TRUE')
        self._wait('bSlvsStored', 'TRUE', f'the reached pose of point {k + 1}')
        world_T_t = parse_robtarget(self.link.get('pSlvsReached'))
        return world_T_t @ np.linalg.inv(self.e_T_t)

    def close(self):
        self.link.set('nSlvsPoint', '0')


class SimCameraCell:
    """Variant (a): no robot; sim/set_camera_pose places the camera, sim/camera_pose reads it.

    `e_T_c` converts flange targets to camera poses and back (in simulation, the rig the
    simulator renders with: the cell plays a perfect robot).
    """

    def __init__(self, node, e_T_c, timeout=20.0):
        from geometry_msgs.msg import PoseStamped
        self.e_T_c = np.asarray(e_T_c, float)
        self._pub = node.create_publisher(PoseStamped, 'sim/set_camera_pose', 10)
        self._pose = _LatestPose(node, 'sim/camera_pose')
        self._node = node
        self.timeout = timeout

    def move_to(self, k, world_T_e):
        from geometry_msgs.msg import PoseStamped
        world_T_c = np.asarray(world_T_e) @ self.e_T_c
        msg = PoseStamped()
        msg.header.frame_id = 'world'
        msg.header.stamp = self._node.get_clock().now().to_msg()
        matrix_to_pose_msg(world_T_c, msg.pose)
        sent = time.monotonic()
        self._pub.publish(msg)
        if not wait_until(lambda: (lambda T: T is not None and pose_close(T, world_T_c))(
                self._pose.fresh(sent)), self.timeout):
            raise CellError(f'the simulated camera did not reach point {k + 1} within '
                            f'{self.timeout} s (sim/camera_pose)')

    def finish(self, k):
        sent = time.monotonic()
        T = wait_until(lambda: self._pose.fresh(sent), self.timeout)
        if T is None:
            raise CellError('no sim/camera_pose after the servo')
        return T @ np.linalg.inv(self.e_T_c)

    def close(self):
        pass


# --- servo client ----------------------------------------------------------------------------

class ServoClient:
    """servo/servo_to and servo/teach from a node spun elsewhere.

    rclpy's ActionClient registers a request only after sending it, so a response handled
    at once by the spinning thread is dropped ("Ignoring unexpected goal response"). With
    `executor` given, goal, result and cancel requests are sent from inside that executor.
    """

    def __init__(self, node, executor=None):
        self._executor = executor
        from rclpy.action import ActionClient
        from slvs_msgs.action import ServoTo
        from slvs_msgs.srv import Capture, TeachFeatures
        self._node = node
        self._ServoTo = ServoTo
        self._action = ActionClient(node, ServoTo, 'servo/servo_to')
        self._teach = node.create_client(TeachFeatures, 'servo/teach')
        self._capture = node.create_client(Capture, 'capture')

    def _call(self, make_future, timeout):
        """The result of the future `make_future()`, created in the executor when known."""
        if self._executor is None:
            return wait_future(make_future(), timeout)

        async def run():
            return await make_future()
        return wait_future(self._executor.create_task(run), timeout)

    def wait_ready(self, timeout=30.0):
        if not self._action.wait_for_server(timeout_sec=timeout):
            raise CellError(f'action servo/servo_to not available after {timeout} s')

    def capture(self, timeout=30.0):
        from slvs_msgs.srv import Capture
        if not self._capture.wait_for_service(timeout_sec=timeout):
            raise CellError('service capture not available')
        res = wait_future(self._capture.call_async(Capture.Request(timeout=timeout)), timeout)
        if res is None or not res.success:
            raise CellError(f'capture failed: {getattr(res, "message", "no response")}')
        return res

    def teach(self, features=None, timeout=10.0):
        """Store s*: the latest valid features (None) or the given ServoFeatures."""
        from slvs_msgs.srv import TeachFeatures
        if not self._teach.wait_for_service(timeout_sec=timeout):
            raise CellError('service servo/teach not available')
        req = TeachFeatures.Request(from_current=features is None)
        if features is not None:
            req.features = features
        res = wait_future(self._teach.call_async(req), timeout)
        if res is None or not res.success:
            raise CellError(f'teach failed: {getattr(res, "message", "no response")}')
        return res.features

    def servo(self, desired=None, position_tolerance=0.0, angle_tolerance=0.0,
              max_iterations=0, timeout=300.0, on_feedback=None, accept_timeout=120.0):
        """Run one goal to its end; returns (result, feedback list [(t, fb)], status)."""
        goal = self._ServoTo.Goal(use_taught=desired is None,
                                  position_tolerance=float(position_tolerance),
                                  angle_tolerance=float(angle_tolerance),
                                  max_iterations=int(max_iterations))
        if desired is not None:
            goal.desired = desired
        feedback = []

        def fb(msg):
            feedback.append((time.monotonic(), msg.feedback))
            if on_feedback is not None:
                on_feedback(msg.feedback)
        # a goal left running by a killed client is refused until it ends: retry for a while
        deadline = time.monotonic() + accept_timeout
        while True:
            handle = self._call(
                lambda: self._action.send_goal_async(goal, feedback_callback=fb), 10.0)
            if handle is not None and handle.accepted:
                break
            if time.monotonic() > deadline:
                raise CellError(f'the servo controller refused the goal for '
                                f'{accept_timeout} s (another goal active?)')
            time.sleep(0.5)
        res = self._call(handle.get_result_async, timeout)
        if res is None:
            self._call(handle.cancel_goal_async, 5.0)
            raise CellError(f'servo goal did not finish within {timeout} s (canceled)')
        return res.result, feedback, res.status


# --- the optimizer ---------------------------------------------------------------------------

class PathOptimizer:
    """Walk `path` with `cell` and `servo`, storing each point in `store`.

    Parameters
    ----------
    path : TorchPath
        Needs `world_T_pipe` (the nominal pipe pose the offline program used).
    e_T_t : (4, 4)
        The nominal tool (TCP in the flange), as the controller's tool data.
    trajectory : _LatestPose, optional
        A pose topic to sample during each servo (for the convergence plots).
    """

    def __init__(self, path, e_T_t, cell, servo, store, desired=None,
                 position_tolerance=0.0, angle_tolerance=0.0, max_iterations=0,
                 servo_timeout=300.0, trajectory=None, out=print):
        if path.world_T_pipe is None:
            raise ValueError('the path file must give world_T_pipe (the nominal pipe pose)')
        self.path, self.e_T_t = path, np.asarray(e_T_t, float)
        self.cell, self.servo, self.store = cell, servo, store
        self.desired = desired
        self.tol = (position_tolerance, angle_tolerance, max_iterations)
        self.servo_timeout = servo_timeout
        self.trajectory = trajectory
        self.out = out

    def target(self, k):
        """The offline-programmed flange pose of point k (world)."""
        return self.path.world_T_pipe @ self.path[k].pipe_T_t @ np.linalg.inv(self.e_T_t)

    def run_point(self, k):
        p = self.path[k]
        n = len(self.path)
        t0 = time.monotonic()
        target = self.target(k)
        self.cell.move_to(k, target)
        t_moved = time.monotonic()
        if self.trajectory is not None:
            self.trajectory.history.clear()
            self.trajectory.recording = True
        last = [0.0]

        def progress(fb):
            now = time.monotonic()
            if now - last[0] > 0.25:
                last[0] = now
                e = np.asarray(fb.error)
                self.out(f'\r  point {k + 1}/{n} {p.name}: iteration {fb.iteration}, '
                         f'|e_pos| {1e3 * np.max(np.abs(e[:3])):.3f} mm', end='', flush=True)
        result, feedback, status = self.servo.servo(self.desired, *self.tol,
                                                    timeout=self.servo_timeout,
                                                    on_feedback=progress)
        t_servoed = time.monotonic()
        world_T_e = self.cell.finish(k)
        if self.trajectory is not None:
            self.trajectory.recording = False
        err = np.asarray(result.final_error, float)
        fb_t0 = feedback[0][0] if feedback else t0
        record = {
            'name': p.name, 'angle': p.angle,
            'converged': bool(result.converged), 'iterations': int(result.iterations),
            'final_error': err.tolist(), 'message': result.message, 'status': int(status),
            'olp_world_T_e': target.tolist(), 'world_T_e': world_T_e.tolist(),
            'duration': time.monotonic() - t0,
            # s: move to the point, servo to convergence, store the reached pose
            'timing': {'move': t_moved - t0, 'servo': t_servoed - t_moved,
                       'finish': time.monotonic() - t_servoed},
            'trace': {'t': [t - fb_t0 for t, _ in feedback],
                      'iteration': [int(f.iteration) for _, f in feedback],
                      'error': [list(f.error) for _, f in feedback],
                      'twist': [[f.twist.linear.x, f.twist.linear.y, f.twist.linear.z,
                                 f.twist.angular.x, f.twist.angular.y, f.twist.angular.z]
                                for _, f in feedback]},
        }
        if self.trajectory is not None and self.trajectory.history:
            record['trace']['position_t'] = [t - fb_t0 for t, _ in self.trajectory.history]
            record['trace']['position'] = [x.tolist() for _, x in self.trajectory.history]
        self.store.save(k, record)
        self.out(f'\r  point {k + 1}/{n} {p.name}: '
                 f'{"converged" if result.converged else "NOT converged"} in '
                 f'{result.iterations} iterations, |e_pos| {1e3 * np.max(np.abs(err[:3])):.4f} '
                 f'mm, {record["duration"]:.1f} s'
                 + ('' if result.converged else f' ({result.message})'), flush=True)
        return record

    def run(self):
        """Walk from the first unfinished point to the end; returns all stored results."""
        n = len(self.path)
        first = self.store.first_unfinished()
        if first is None:
            self.out(f'all {n} points already done in {self.store.directory}')
        else:
            done = len(self.store.done_indices())
            if done:
                self.out(f'resuming at point {first + 1} of {n} ({done} done)')
            for k in range(first, n):
                if self.store.load(k) is None:
                    self.run_point(k)
        self.cell.close()
        return self.store.results()


def write_corrected_path(out_dir, results, e_T_t, module_name='SLVS_CorrectedPath'):
    """corrected_path.csv / .yaml (TCP in world, m) and <module_name>.mod; returns paths."""
    names = [r['name'] for r in results]
    angles = [r['angle'] for r in results]
    world_T_t = [np.asarray(r['world_T_e']) @ e_T_t for r in results]
    files = {'csv': os.path.join(out_dir, 'corrected_path.csv'),
             'yaml': os.path.join(out_dir, 'corrected_path.yaml'),
             'rapid': os.path.join(out_dir, f'{module_name}.mod')}
    atomic_write_text(files['csv'], path_io.poses_to_csv_text(
        names, angles, world_T_t,
        extra={'converged': [int(r['converged']) for r in results],
               'iterations': [r['iterations'] for r in results]}))
    atomic_write_text(files['yaml'], yaml.safe_dump({
        'frame': 'world', 'tool_e_T_t': pose_to_dict(e_T_t),
        'points': [dict(name=n, angle=a, converged=r['converged'],
                        iterations=r['iterations'], **pose_to_dict(T))
                   for n, a, r, T in zip(names, angles, results, world_T_t)]},
        sort_keys=False))
    bad = [r['name'] for r in results if not r['converged']]
    comment = 'SLVS corrected torch path (robtargets reached after visual servoing).'
    if bad:
        comment += f'\nNOT converged: {", ".join(bad)}'
    atomic_write_text(files['rapid'], rapid.rapid_module(
        module_name, names, world_T_t, e_T_t=e_T_t, comment=comment,
        array_name='pSlvsCorrected'))
    return files


def main(argv=None):
    p = argparse.ArgumentParser(prog='path_optimizer', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--path', required=True, help='preplanned path (.yaml with world_T_pipe)')
    p.add_argument('--out', required=True, help='run folder (resumed when it exists)')
    p.add_argument('--rig', required=True, help='rig calibration YAML (nominal tool e_T_t)')
    p.add_argument('--cell', choices=('sim_egm', 'sim_twist', 'rws'), default='sim_egm')
    p.add_argument('--cell-rig', help='simulation: the rig the simulator renders with (its '
                   'hand-eye places / checks the simulated camera; default --rig)')
    p.add_argument('--rws-url', default='http://127.0.0.1:80')
    p.add_argument('--rws-user', default=None)
    p.add_argument('--rws-password', default=None)
    p.add_argument('--position-tolerance', type=float, default=0.0, help='m (0: controller)')
    p.add_argument('--angle-tolerance', type=float, default=0.0, help='rad (0: controller)')
    p.add_argument('--max-iterations', type=int, default=0)
    p.add_argument('--restart', action='store_true', help='discard earlier results')
    ns = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        path = path_io.load_path(ns.path)
        rig = load_rig(ns.rig)
    except ValueError as exc:
        print(f'path_optimizer: {exc}', file=sys.stderr)
        return 2
    code = 0
    peer = GraphPeer(f'slvs_path_optimizer_{os.getpid()}', threads=1)
    cell = None
    try:
        store = PointResultStore(os.path.join(ns.out, 'points'), path.fingerprint(), len(path),
                                 restart=ns.restart)
        if ns.cell == 'sim_twist':
            cell_rig = load_rig(ns.cell_rig) if ns.cell_rig else rig
            cell = SimCameraCell(peer.node, cell_rig.e_T_c)
            traj = _LatestPose(peer.node, 'sim/camera_pose', keep_history=True)
        else:
            if ns.cell == 'rws':
                link = RwsRapidLink(ns.rws_url, ns.rws_user, ns.rws_password)
            else:
                targets = [path.world_T_pipe @ q.pipe_T_t for q in path]
                cell_rig = load_rig(ns.cell_rig) if ns.cell_rig else None
                link = SimRapidController(peer.node, targets, rig.e_T_t,
                                          e_T_c_sim=None if cell_rig is None else cell_rig.e_T_c)
            cell = RapidCell(link, rig.e_T_t)
            traj = _LatestPose(peer.node, 'robot/pose', keep_history=True)
        servo = ServoClient(peer.node, peer.executor)
        servo.wait_ready()
        opt = PathOptimizer(path, rig.e_T_t, cell, servo, store,
                            position_tolerance=ns.position_tolerance,
                            angle_tolerance=ns.angle_tolerance,
                            max_iterations=ns.max_iterations, trajectory=traj)
        print(f'path_optimizer: {len(path)} points from {ns.path}, results in {ns.out}',
              flush=True)
        results = opt.run()
        files = write_corrected_path(ns.out, results, rig.e_T_t)
        print(f'corrected path: {files["csv"]}, {files["yaml"]}, {files["rapid"]}')
    except (CellError, ValueError) as exc:
        print(f'\npath_optimizer: {exc}', file=sys.stderr)
        code = 1
    except KeyboardInterrupt:
        print('\npath_optimizer: interrupted; rerun to resume', file=sys.stderr)
        code = 130
    finally:
        if isinstance(getattr(cell, 'link', None), SimRapidController):
            cell.link.close()
        peer.close()
    return code


if __name__ == '__main__':
    sys.exit(main())
