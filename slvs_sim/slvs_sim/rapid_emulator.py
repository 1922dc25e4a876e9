"""The RAPID program SLVS_PathOpt (docs/rapid/SLVS_PathOpt.mod) emulated against sim_egm_robot.

The path optimiser's real-cell sequence (slvs_bringup.cells.RapidCell) talks to the
program through its PERS variables (nSlvsPoint, bSlvsGo, bSlvsAtPoint, bSlvsConverged,
bSlvsStored, pSlvsReached): over RWS on a real controller, to `SimRapidController` in
simulation, so the PC side runs unchanged. The emulator holds the variables in memory
(the RapidLink interface: `get` / `set` strings, `wait_for`) and runs the program's loop
in a thread: on bSlvsGo it MoveL's to the robtarget of nSlvsPoint (sim/move_flange),
waits until the flange is there and the EGM session runs, raises bSlvsAtPoint; on
bSlvsConverged it ends the session (EGMStop: sim/egm_stop), stores the reached pose
(CRobT: the flange pose of sim/flange_pose with the tool) in pSlvsReached and raises
bSlvsStored. Every wait is an event wait on a topic or a variable, with a bound.
"""

import threading
import time

from abb_robot_client._egm_protobuf import egm_pb2
import numpy as np
from slvs_phase.geometry import matrix_to_quaternion
from slvs_sim.pose_tracker import LatestMessage, pose_close, PoseTracker

#: The RAPID module whose PERS variables the program uses.
RAPID_MODULE = 'SLVS_PathOpt'
#: EgmStatus.mci_state of a running EGM session.
MCI_RUNNING = int(egm_pb2.EgmMCIState.MCI_RUNNING)


class RapidProgramError(RuntimeError):
    """The emulated RAPID program stopped (timeout, bad state); the message says what."""


def _pose_msg(T, stamp):
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.header.stamp = stamp
    q = matrix_to_quaternion(T[:3, :3])
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in T[:3, 3])
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


class SimRapidController:
    """The RAPID program SLVS_PathOpt emulated against sim_egm_robot (variant b).

    Parameters
    ----------
    node : rclpy Node
        Spun elsewhere; used for sim/move_flange, sim/egm_stop, sim/flange_pose,
        robot/pose and robot/egm_status.
    targets_world_T_t : list of (4, 4)
        The program's robtargets pSlvsPath{1..n} (TCP in wobj0, m).
    e_T_t : (4, 4)
        The tool data tSlvsTorch (TCP in the flange).
    move_timeout : float
        Bound on each wait of the program, s.
    e_T_c_sim : (4, 4), optional
        The hand-eye the simulator renders with: MoveL then also waits until
        sim/camera_pose shows the camera at the point (a loaded simulator can lag behind
        sim/flange_pose, and a capture would see the old pose).
    robtarget_literal : callable
        4 x 4 TCP pose (m) -> RAPID robtarget text: the PC side's writer
        (slvs_bringup.rapid.robtarget_literal), so that both ends speak one format.
    """

    def __init__(self, node, targets_world_T_t, e_T_t, robtarget_literal, move_timeout=30.0,
                 e_T_c_sim=None):
        from geometry_msgs.msg import PoseStamped
        from slvs_msgs.msg import EgmStatus
        from std_msgs.msg import Empty
        self._literal = robtarget_literal
        self._node = node
        self._e_T_c = None if e_T_c_sim is None else np.asarray(e_T_c_sim, float)
        self._camera = PoseTracker(node, 'sim/camera_pose') if e_T_c_sim is not None else None
        self._targets = [np.asarray(T, float) for T in targets_world_T_t]
        self._e_T_t = np.asarray(e_T_t, float)
        self._vars = {'nSlvsPoint': '0', 'bSlvsGo': 'FALSE', 'bSlvsAtPoint': 'FALSE',
                      'bSlvsConverged': 'FALSE', 'bSlvsStored': 'FALSE',
                      'pSlvsReached': self._literal(np.eye(4))}
        self._cond = threading.Condition()
        self._move_pub = node.create_publisher(PoseStamped, 'sim/move_flange', 10)
        self._egm_stop_pub = node.create_publisher(Empty, 'sim/egm_stop', 10)
        self._empty = Empty
        self._flange = PoseTracker(node, 'sim/flange_pose')
        self._robot = PoseTracker(node, 'robot/pose')
        self._mci = LatestMessage(node, EgmStatus, 'robot/egm_status',
                                  lambda m: int(m.mci_state))
        self._move_timeout = move_timeout
        self._stop = False
        self.error = None
        self._thread = threading.Thread(target=self._program, name='rapid_emulator',
                                        daemon=True)
        self._thread.start()

    # -- RapidLink -------------------------------------------------------------------------
    def get(self, var):
        """The value text of PERS variable `var`."""
        with self._cond:
            return self._vars[var]

    def set(self, var, value):  # noqa: A003 (the RapidLink interface)
        """Set PERS variable `var` to the text `value`."""
        with self._cond:
            if var not in self._vars:
                raise ValueError(f'RAPID variable {var} is not in module {RAPID_MODULE}')
            self._vars[var] = value
            self._cond.notify_all()

    def wait_for(self, var, value, timeout):
        """Block until `var` == `value` (True), the timeout passes (False) or the program stops.

        Raises
        ------
        RapidProgramError
            If the program stopped with an error.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._vars[var] != value:
                if self.error is not None:
                    raise RapidProgramError(f'RAPID program stopped: {self.error}')
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop:
                    return False
                self._cond.wait(remaining)
            return True

    # -- the program -----------------------------------------------------------------------
    def _wait_var(self, var, value):
        with self._cond:
            self._cond.wait_for(lambda: self._stop or self._vars[var] == value)
            return not self._stop

    def _session_running(self):
        return self._mci.get()[0] == MCI_RUNNING

    def _move_between_sessions(self, k, msg):
        """Send the MoveL while the EGM session is stopped; returns the time it was sent."""
        asked = self._mci.clock()
        if self._mci.wait_for(after=asked, timeout=self._move_timeout) is None:
            raise RapidProgramError(f'no EGM status before MoveL to point {k} within '
                                    f'{self._move_timeout} s')
        if self._session_running():
            self._egm_stop()     # a session still runs (e.g. the teach-in's): end it first
        sent = self._flange.clock()
        self._move_pub.publish(msg)
        return sent

    def _egm_stop(self):
        """End the session as `EGMStop egmSlvs, EGM_STOP_HOLD` does; wait until EGM reports it."""
        asked = self._mci.clock()
        self._egm_stop_pub.publish(self._empty())
        if self._mci.wait_for(lambda m: m != MCI_RUNNING, asked, self._move_timeout) is None:
            raise RapidProgramError(f'EGMStop: the session still runs after '
                                    f'{self._move_timeout} s')

    def _holds(self, world_T_e, sent, hold=0.2):
        """The flange reached `world_T_e` after `sent` and is still there `hold` s later.

        (An egm_bridge that kept the old session's reference would pull the robot back
        within a few EGM cycles.) The second look is the first pose received after the
        hold: an event, not a sleep.
        """
        there = self._flange.wait_close(world_T_e, sent, self._move_timeout)
        if there is None:
            return False
        later = self._flange.wait_for(after=self._flange.clock() + hold, timeout=5.0 + hold)
        return later is not None and pose_close(later, world_T_e, 1e-4, 1e-3)

    def _wait_listener(self):
        # rclpy offers no event for a matched subscription: poll the graph, bounded
        deadline = time.monotonic() + self._move_timeout
        while self._move_pub.get_subscription_count() == 0:
            if time.monotonic() > deadline or self._stop:
                raise RapidProgramError('nobody listens on sim/move_flange (sim_egm_robot)')
            with self._cond:
                self._cond.wait(0.01)

    def _move_to_point(self, k):
        # MoveL pSlvsPath{k}, v50, fine, tSlvsTorch
        world_T_e = self._targets[k - 1] @ np.linalg.inv(self._e_T_t)
        msg = _pose_msg(world_T_e, self._node.get_clock().now().to_msg())
        self._wait_listener()
        sent = self._flange.clock()
        here = self._flange.wait_for(after=sent - 1.0, timeout=5.0)
        # a zero-length MoveL is skipped when the robot is there and its session runs
        if here is None or not self._session_running() or \
                not pose_close(here, world_T_e, 1e-7, 1e-6):
            for _ in range(5):
                sent = self._move_between_sessions(k, msg)
                if self._holds(world_T_e, sent):
                    break
            else:
                raise RapidProgramError(f'the EGM session did not hold the robot at point {k} '
                                        f'after MoveL (egm_bridge kept an old reference)')
        elif not self._holds(world_T_e, sent - 1.0):
            raise RapidProgramError(f'the robot is not at point {k}')
        arrived = self._flange.clock()
        if self._camera is not None:
            world_T_c = world_T_e @ self._e_T_c
            if self._camera.wait_close(world_T_c, arrived, self._move_timeout) is None:
                raise RapidProgramError(f'the simulated camera did not follow MoveL to point '
                                        f'{k} within {self._move_timeout} s (sim/camera_pose)')
        # the bridge reports the pose the session started from
        if self._robot.wait_close(world_T_e, arrived, self._move_timeout) is None:
            T_r, _ = self._robot.get()
            got = 'none' if T_r is None else np.round(T_r[:3, 3], 5).tolist()
            raise RapidProgramError(f'no EGM feedback at point {k} within '
                                    f'{self._move_timeout} s (robot/pose at {got}, MoveL '
                                    f'target {np.round(world_T_e[:3, 3], 5).tolist()})')

    def _program(self):
        try:
            while self._wait_var('bSlvsGo', 'TRUE'):
                with self._cond:
                    k = int(float(self._vars['nSlvsPoint']))
                    self._vars['bSlvsGo'] = 'FALSE'
                    self._vars['bSlvsStored'] = 'FALSE'
                if not 1 <= k <= len(self._targets):
                    raise RapidProgramError(f'nSlvsPoint {k} outside 1 .. {len(self._targets)}')
                self._move_to_point(k)
                # EGMActPose / EGMRunPose \NoWaitCond: the session runs, the PC servos
                self.set('bSlvsAtPoint', 'TRUE')
                if not self._wait_var('bSlvsConverged', 'TRUE'):
                    return
                # EGMStop; pSlvsReached := CRobT(\Tool:=tSlvsTorch \WObj:=wobj0)
                self._egm_stop()
                T_e, _ = self._flange.get()
                with self._cond:
                    self._vars['pSlvsReached'] = self._literal(T_e @ self._e_T_t)
                    self._vars['bSlvsAtPoint'] = 'FALSE'
                    self._vars['bSlvsConverged'] = 'FALSE'
                    self._vars['bSlvsStored'] = 'TRUE'
                    self._cond.notify_all()
        except Exception as exc:  # reported to the PC side through `error` and wait_for
            self.error = exc
            with self._cond:
                self._cond.notify_all()

    def close(self):
        """Stop the program thread (bounded join)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(5.0)
        return not self._thread.is_alive()
