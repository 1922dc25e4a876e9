"""Rigid motion of the camera: exact integration of a constant body twist on SE(3).

A twist [vx, vy, vz, wx, wy, wz] is the camera velocity expressed in the camera optical
frame (m/s, rad/s): the velocity of the camera origin and the angular velocity, both in
camera coordinates (the visual-servoing convention; DESIGN.md, `cmd_vel`).
"""

import numpy as np


def _hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_exp(xi):
    """The 4 x 4 pose exp([xi]) of a twist xi = [v, w] (closed form, Rodrigues)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    v, w = xi[:3], xi[3:]
    th = float(np.linalg.norm(w))
    W = _hat(w)
    W2 = W @ W
    if th < 1e-8:
        R = np.eye(3) + W + 0.5 * W2
        V = np.eye(3) + 0.5 * W + W2 / 6.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th ** 2
        c = (th - np.sin(th)) / th ** 3
        R = np.eye(3) + a * W + b * W2
        V = np.eye(3) + b * W + c * W2
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ v
    return T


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
    u, _, vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = u @ vt
    return out
