r"""Pure core of the egm_bridge: camera twist -> EGM pose reference, with the safety limits.

No sockets, no rclpy: the UDP side is `slvs_servo.egm_link`, the node `nodes/egm_bridge`.

Frames and units (SI here; the wire's mm and deg live in `egm_link`):

- `base`: the frame EGM poses are expressed in (the robot base or work object of
  EGMActPose; `world` in the simulation).
- `tool`: the frame whose pose EGM commands and reports (the \Tool of EGMActPose; tool0,
  the flange, by default). `e_T_tool` places it in the flange frame `e`.
- `c`: the camera optical frame; `e_T_c` is the hand-eye transform.

A twist [vx, vy, vz, wx, wy, wz] on cmd_vel is the camera velocity in the camera optical
frame (m/s, rad/s): the velocity of the camera origin and the angular velocity, both in
camera coordinates. It is carried to the tool origin by the rigid-body twist transform
tool_V_c, rotated into `base` with the *fed-back* tool orientation, limited, and integrated
once per EGM cycle into the pose reference base_T_tool_ref. The speed sent beside it is
the reference's own rate of change, so pose and speed never disagree.

Safety, in the order applied each cycle:

1. staleness: no twist for longer than `command_timeout` -> zero speed at once (no
   deceleration ramp) and the reference holds where it is;
2. speed: the twist is scaled uniformly (its direction kept) until the tool's linear
   speed <= `max_linear_speed` and the angular speed <= `max_angular_speed`;
3. acceleration: the change of the twist since the last cycle is scaled uniformly so that
   it stays within `max_linear_acceleration` * dt and `max_angular_acceleration` * dt;
4. workspace: the reference position is clipped to a box of +-`workspace_half_extent`
   (base axes) around the anchor (the tool pose where servoing started) and its rotation
   from the anchor orientation to at most `max_rotation` (geodesic angle; this contains
   the +-10 deg cone of the tool axis).
"""

from dataclasses import dataclass, field
import math
import threading

import numpy as np
from slvs_phase.geometry import check_pose, matrix_to_quaternion_wxyz, orthonormalise
from slvs_phase.geometry import rotation_exp, rotation_log, twist_transform
from slvs_phase.parameters import param


@dataclass(frozen=True)
class EgmLimits:
    """Safety limits of the bridge (SI). See the module docstring for how each applies.

    Attributes
    ----------
    command_timeout : float
        A twist older than this (s) counts as stale: zero speed, hold.
    max_linear_speed, max_angular_speed : float
        Tool linear (m/s) and angular (rad/s) speed bounds.
    max_linear_acceleration, max_angular_acceleration : float
        Bounds on the change of the commanded twist (m/s^2, rad/s^2).
    workspace_half_extent : tuple of 3 float
        Half sizes of the workspace box along the base axes, m, centred on the anchor.
    max_rotation : float
        Largest rotation from the anchor orientation, rad.

    The fields are egm_bridge parameters (`slvs_phase.parameters.param`: the ranges a
    node accepts; this class itself only requires positive finite values).
    """

    command_timeout: float = param(0.1, 'a twist older than this is stale: zero speed and '
                                   'hold', 's', lo=0.004, hi=2.0)
    max_linear_speed: float = param(0.05, 'tool linear speed limit', 'm/s', lo=1e-4, hi=0.5)
    max_angular_speed: float = param(math.radians(10.0), 'tool angular speed limit', 'rad/s',
                                     lo=1e-4, hi=2.0)
    max_linear_acceleration: float = param(
        0.5, 'limit on the change of the commanded linear velocity', 'm/s^2', lo=1e-3,
        hi=20.0)
    max_angular_acceleration: float = param(
        math.radians(100.0), 'limit on the change of the commanded angular velocity',
        'rad/s^2', lo=1e-3, hi=50.0)
    workspace_half_extent: tuple = param(
        (0.05, 0.05, 0.05), 'half sizes of the workspace box (base axes) around the pose '
        'where servoing started', 'm', lo=0.0, hi=10.0, length=3)
    max_rotation: float = param(math.radians(10.0), 'largest rotation from the orientation '
                                'where servoing started', 'rad', lo=0.0, hi=math.pi)

    def __post_init__(self):
        for name in ('command_timeout', 'max_linear_speed', 'max_angular_speed',
                     'max_linear_acceleration', 'max_angular_acceleration', 'max_rotation'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be a positive finite number, got {value!r}')
        box = np.asarray(self.workspace_half_extent, dtype=np.float64).reshape(-1)
        if box.shape != (3,) or not np.all(np.isfinite(box)) or np.any(box < 0):
            raise ValueError('workspace_half_extent must be 3 non-negative finite numbers (m), '
                             f'got {self.workspace_half_extent!r}')
        object.__setattr__(self, 'workspace_half_extent', tuple(float(b) for b in box))


@dataclass
class EgmCommand:
    """One cycle's reference for the controller (base frame, SI).

    Attributes
    ----------
    base_T_tool : ndarray, shape (4, 4)
        Pose reference of the EGM tool.
    linear_velocity, angular_velocity : ndarray, shape (3,)
        Its rate of change: m/s and rad/s in base axes (the speedRef).
    stale : bool
        The twist had timed out (or none ever arrived): zero speed, holding.
    reasons : tuple of str
        Which limits acted this cycle: 'speed', 'acceleration', 'workspace', 'orientation'.
    """

    base_T_tool: np.ndarray
    linear_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    stale: bool = True
    reasons: tuple = ()

    @property
    def clipped(self):
        """True when a speed, acceleration, workspace or orientation limit acted."""
        return bool(self.reasons)

    def to_wire(self):
        """The reference in EGM units: (position mm (3,), quaternion [w, x, y, z], speed (6,)).

        The speed is [vx, vy, vz] in mm/s then [wx, wy, wz] in deg/s (speedRef.cartesians).
        """
        speed = np.concatenate([self.linear_velocity * 1000.0,
                                np.degrees(self.angular_velocity)])
        return (self.base_T_tool[:3, 3] * 1000.0,
                matrix_to_quaternion_wxyz(self.base_T_tool[:3, :3]), speed)


class EgmBridgeCore:
    """Twist-to-pose-reference integrator with the bridge's safety limits.

    Thread use: `set_twist` may be called from any thread (the ROS executor); `anchor`,
    `release` and `step` from the UDP thread. The twist is exchanged under a lock.

    Parameters
    ----------
    e_T_c : array_like, shape (4, 4)
        Hand-eye: camera optical frame in the flange frame.
    e_T_tool : array_like, shape (4, 4), optional
        The EGM tool frame in the flange frame (identity: tool0).
    limits : EgmLimits, optional
        Safety limits (defaults as documented there).
    max_dt : float
        Longest integration step, s: a longer gap between packets integrates only this.
    """

    def __init__(self, e_T_c, e_T_tool=None, limits=None, max_dt=0.1):
        e_T_c = check_pose(e_T_c, 'e_T_c')
        e_T_tool = np.eye(4) if e_T_tool is None else check_pose(e_T_tool, 'e_T_tool')
        self.limits = EgmLimits() if limits is None else limits
        if not isinstance(self.limits, EgmLimits):
            raise TypeError(f'limits must be an EgmLimits, got {type(limits).__name__}')
        self.e_T_tool = e_T_tool
        self.tool_T_c = np.linalg.inv(e_T_tool) @ e_T_c
        self.tool_V_c = twist_transform(self.tool_T_c)
        self.max_dt = float(max_dt)
        self._lock = threading.Lock()
        self._twist = None
        self._twist_time = -math.inf
        self._anchor = None
        self._ref = None
        self._v = np.zeros(3)
        self._w = np.zeros(3)

    # -- command input (any thread) ------------------------------------------------------
    def set_twist(self, twist6, now):
        """Store the latest camera twist [vx, vy, vz, wx, wy, wz] (m/s, rad/s), got at `now` s.

        Raises
        ------
        ValueError
            If the twist is not 6 finite numbers.
        """
        xi = np.asarray(twist6, dtype=np.float64).reshape(-1)
        if xi.shape != (6,) or not np.all(np.isfinite(xi)):
            raise ValueError('a twist must be 6 finite numbers [vx, vy, vz, wx, wy, wz] '
                             f'(m/s, rad/s), got {list(np.atleast_1d(twist6))!r}')
        with self._lock:
            self._twist = xi
            self._twist_time = float(now)

    def twist_age(self, now):
        """Seconds since the last twist (inf if none arrived)."""
        with self._lock:
            return float(now) - self._twist_time

    # -- reference state (UDP thread) ----------------------------------------------------
    @property
    def anchored(self):
        """True while a reference exists (servoing is possible)."""
        return self._ref is not None

    @property
    def anchor_pose(self):
        """The tool pose servoing started from (4 x 4), or None."""
        return None if self._anchor is None else self._anchor.copy()

    @property
    def reference(self):
        """The current pose reference of the tool as a 4 x 4 matrix, or None."""
        return None if self._ref is None else self._ref.copy()

    def anchor(self, base_T_tool):
        """Start servoing from `base_T_tool`: reference, workspace box and cone centre there."""
        T = check_pose(base_T_tool, 'base_T_tool')
        self._anchor = T.copy()
        self._ref = T.copy()
        self._v = np.zeros(3)
        self._w = np.zeros(3)

    def release(self):
        """Forget the reference (the EGM session ended); the next session re-anchors."""
        self._anchor = None
        self._ref = None
        self._v = np.zeros(3)
        self._w = np.zeros(3)

    def tracking_error(self, base_T_tool_fb):
        """(distance m, angle rad) from the reference to a fed-back pose; (0, 0) unanchored."""
        if self._ref is None:
            return 0.0, 0.0
        fb = np.asarray(base_T_tool_fb, dtype=np.float64)
        d = float(np.linalg.norm(fb[:3, 3] - self._ref[:3, 3]))
        return d, float(np.linalg.norm(rotation_log(fb[:3, :3] @ self._ref[:3, :3].T)))

    def map_twist(self, twist6, base_R_tool):
        """Camera twist -> tool twist in base axes: (v (3,), w (3,)), m/s and rad/s."""
        xi = self.tool_V_c @ np.asarray(twist6, dtype=np.float64)
        R = np.asarray(base_R_tool, dtype=np.float64)
        return R @ xi[:3], R @ xi[3:]

    def step(self, base_T_tool_fb, dt, now):
        """Advance the reference by one EGM cycle.

        Parameters
        ----------
        base_T_tool_fb : array_like, shape (4, 4)
            The fed-back tool pose (its orientation maps the twist into base).
        dt : float
            Time since the previous cycle, s (<= 0: no integration, e.g. a late packet).
        now : float
            Current time on the clock of `set_twist`, s (for the staleness check).

        Returns
        -------
        EgmCommand
            The reference to send. Unanchored cores anchor at the feedback first.
        """
        fb = np.asarray(base_T_tool_fb, dtype=np.float64)
        if fb.shape != (4, 4) or not np.isfinite(fb).all():
            raise ValueError('base_T_tool_fb must be a finite 4 x 4 pose')
        if self._ref is None:
            self.anchor(fb)
        lim = self.limits
        with self._lock:
            twist, age = self._twist, float(now) - self._twist_time
        if twist is None or age > lim.command_timeout:
            self._v = np.zeros(3)
            self._w = np.zeros(3)
            return EgmCommand(self._ref.copy(), stale=True)
        dt = min(float(dt), self.max_dt)
        reasons = []
        v, w = self.map_twist(twist, fb[:3, :3])
        vn, wn = np.linalg.norm(v), np.linalg.norm(w)
        scale = min(1.0, lim.max_linear_speed / vn if vn > 0 else 1.0,
                    lim.max_angular_speed / wn if wn > 0 else 1.0)
        if scale < 1.0:
            v, w = v * scale, w * scale
            reasons.append('speed')
        if dt <= 0.0:
            return EgmCommand(self._ref.copy(), self._v.copy(), self._w.copy(), False,
                              tuple(reasons))
        dv, dw = v - self._v, w - self._w
        dvn, dwn = np.linalg.norm(dv), np.linalg.norm(dw)
        a_scale = min(1.0, lim.max_linear_acceleration * dt / dvn if dvn > 0 else 1.0,
                      lim.max_angular_acceleration * dt / dwn if dwn > 0 else 1.0)
        if a_scale < 1.0:
            v, w = self._v + a_scale * dv, self._w + a_scale * dw
            reasons.append('acceleration')
        p_old, R_old = self._ref[:3, 3].copy(), self._ref[:3, :3].copy()
        p_new = p_old + v * dt
        R_new = rotation_exp(w * dt) @ R_old
        box = np.asarray(lim.workspace_half_extent)
        centre = self._anchor[:3, 3]
        p_clip = np.clip(p_new, centre - box, centre + box)
        if np.any(p_clip != p_new):
            reasons.append('workspace')
        R_a = self._anchor[:3, :3]
        r = rotation_log(R_new @ R_a.T)
        angle = np.linalg.norm(r)
        if angle > lim.max_rotation:
            R_new = rotation_exp(r * (lim.max_rotation / angle)) @ R_a
            reasons.append('orientation')
        R_new = orthonormalise(R_new)
        self._ref[:3, 3] = p_clip
        self._ref[:3, :3] = R_new
        self._v = (p_clip - p_old) / dt
        self._w = rotation_log(R_new @ R_old.T) / dt
        return EgmCommand(self._ref.copy(), self._v.copy(), self._w.copy(), False,
                          tuple(reasons))
