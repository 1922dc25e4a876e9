"""Rigid motion of the camera: exact integration of a constant body twist on SE(3).

A twist [vx, vy, vz, wx, wy, wz] is the camera velocity expressed in the camera optical
frame (m/s, rad/s): the velocity of the camera origin and the angular velocity, both in
camera coordinates (the visual-servoing convention; DESIGN.md, `cmd_vel`).
"""

import numpy as np
from slvs_phase.geometry import orthonormalise, se3_exp


def integrate_twist(w_T_c, twist6, dt):
    """Move the camera for `dt` seconds at a constant camera-frame twist.

    Parameters
    ----------
    w_T_c : ndarray, shape (4, 4)
        Camera pose in the world.
    twist6 : array_like, shape (6,)
        [vx, vy, vz, wx, wy, wz], camera optical frame, m/s and rad/s.
    dt : float
        Duration, s (>= 0).

    Returns
    -------
    ndarray, shape (4, 4)
        The new camera pose w_T_c exp([twist] dt), re-orthonormalised.
    """
    T = np.asarray(w_T_c, dtype=np.float64)
    xi = np.asarray(twist6, dtype=np.float64).reshape(-1)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError('w_T_c must be a finite 4 x 4 pose')
    if xi.shape != (6,) or not np.all(np.isfinite(xi)):
        raise ValueError(f'a twist must be 6 finite numbers [vx, vy, vz, wx, wy, wz], '
                         f'got {twist6!r}')
    if not (np.isfinite(dt) and dt >= 0):
        raise ValueError(f'dt must be a non-negative number of seconds, got {dt!r}')
    out = T @ se3_exp(xi * dt)
    out[:3, :3] = orthonormalise(out[:3, :3])
    return out


class TwistIntegrator:
    """The camera pose under a stream of twist commands, each valid for a timeout.

    A command holds from its arrival until the next one or until `timeout` seconds pass,
    whichever is first; then the camera stops. The motion is integrated exactly over those
    intervals, so the result does not depend on how often `advance` is called (the node's
    fixed rate only sets how often the pose is published). Times are seconds on one clock
    (e.g. time.monotonic()). Not thread-safe: the caller holds a lock.

    Parameters
    ----------
    w_T_c : ndarray, shape (4, 4)
        Initial camera pose in the world.
    timeout : float
        Command lifetime, s (> 0).
    now : float
        The current time, s.
    """

    def __init__(self, w_T_c, timeout=0.1, now=0.0):
        self.timeout = timeout
        self._pose = integrate_twist(w_T_c, np.zeros(6), 0.0)
        self._twist = np.zeros(6)
        self._until = now
        self._t = now

    @property
    def timeout(self):
        return self._timeout

    @timeout.setter
    def timeout(self, value):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f'the command timeout must be a positive number of seconds, '
                             f'got {value!r}')
        self._timeout = float(value)

    @property
    def pose(self):
        """The camera pose w_T_c at the last `advance`, (4, 4) (a copy)."""
        return self._pose.copy()

    def moving(self, now):
        """True while a non-zero command is in force at time `now`."""
        return now < self._until and bool(np.any(self._twist))

    def advance(self, now):
        """Integrate up to `now` (earlier times are ignored); returns the pose."""
        if now > self._t:
            end = min(now, self._until)
            if end > self._t and np.any(self._twist):
                self._pose = integrate_twist(self._pose, self._twist, end - self._t)
            self._t = now
        return self.pose

    def command(self, twist6, now):
        """A new twist [vx, vy, vz, wx, wy, wz] (camera frame, m/s, rad/s) from `now` on."""
        xi = np.asarray(twist6, dtype=np.float64).reshape(-1)
        if xi.shape != (6,) or not np.all(np.isfinite(xi)):
            raise ValueError(f'a twist must be 6 finite numbers [vx, vy, vz, wx, wy, wz], '
                             f'got {twist6!r}')
        self.advance(now)
        self._twist = xi
        self._until = max(now, self._t) + self._timeout

    def stop(self, now):
        """Drop the current command."""
        self.advance(now)
        self._twist = np.zeros(6)
        self._until = self._t

    def set_pose(self, w_T_c, now):
        """Place the camera (stops any command)."""
        self.stop(now)
        self._pose = integrate_twist(w_T_c, np.zeros(6), 0.0)
