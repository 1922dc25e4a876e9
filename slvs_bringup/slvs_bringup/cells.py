"""The path optimiser's cells: how "move to point k" and "read the reached pose" happen.

- `RapidCell`: the PC side of the real-cell sequence with the RAPID program
  docs/rapid/SLVS_PathOpt.mod, through its PERS variables (nSlvsPoint, bSlvsGo,
  bSlvsAtPoint, bSlvsConverged, bSlvsStored, pSlvsReached) over any RapidLink
  (slvs_bringup.rapid_io.RwsRapidLink on a controller, the emulator
  slvs_sim.rapid_emulator.SimRapidController in simulation).
- `SimCameraCell` (variant a): no robot; sim/set_camera_pose places the simulated camera.

A cell has `move_to(k, world_T_e)`, `finish(k) -> world_T_e` (the reached flange pose in
world, m) and `close()`; k is 0-based. Failures raise `CellError` with what was waited for.
"""


import numpy as np
from slvs_bringup.rapid_io import parse_robtarget, RAPID_MODULE
from slvs_phase.ros.conversions import matrix_to_pose as matrix_to_pose_msg
from slvs_sim.pose_tracker import PoseTracker
from slvs_sim.rapid_emulator import RapidProgramError


class CellError(RuntimeError):
    """The robot cell did not do what was asked (timeout, bad state); the message says what."""


class RapidCell:
    """The PC side of the real-cell sequence, over a RapidLink (RWS or the emulator).

    Parameters
    ----------
    link : RapidLink
        `get`, `set`, `wait_for(var, value, timeout) -> bool` (see slvs_bringup.rapid_io);
        an `error` attribute, when not None, says the program stopped.
    e_T_t : (4, 4)
        The tool data tSlvsTorch (TCP in the flange, m).
    timeout : float
        Bound on each handshake step, s.
    """

    def __init__(self, link, e_T_t, timeout=60.0):
        self.link = link
        self.e_T_t = np.asarray(e_T_t, float)
        self.timeout = timeout

    def _wait(self, var, value, what):
        try:
            ok = self.link.wait_for(var, value, self.timeout)
        except RapidProgramError as exc:
            raise CellError(str(exc)) from exc
        err = getattr(self.link, 'error', None)
        if err is not None:
            raise CellError(f'RAPID program stopped: {err}')
        if not ok:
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
        """Tell the program the path is done (nSlvsPoint 0)."""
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
        self._pose = PoseTracker(node, 'sim/camera_pose')
        self._node = node
        self.timeout = timeout

    def move_to(self, k, world_T_e):
        """Place the camera at the point's pose and wait until sim/camera_pose shows it."""
        from geometry_msgs.msg import PoseStamped
        world_T_c = np.asarray(world_T_e) @ self.e_T_c
        msg = PoseStamped()
        msg.header.frame_id = 'world'
        msg.header.stamp = self._node.get_clock().now().to_msg()
        matrix_to_pose_msg(world_T_c, msg.pose)
        sent = self._pose.clock()
        self._pub.publish(msg)
        if self._pose.wait_close(world_T_c, sent, self.timeout) is None:
            raise CellError(f'the simulated camera did not reach point {k + 1} within '
                            f'{self.timeout} s (sim/camera_pose)')

    def finish(self, k):
        """The camera pose received after now, as the flange pose world_T_e."""
        T = self._pose.wait_for(after=self._pose.clock(), timeout=self.timeout)
        if T is None:
            raise CellError('no sim/camera_pose after the servo')
        return T @ np.linalg.inv(self.e_T_c)

    def close(self):
        """Nothing to release."""
