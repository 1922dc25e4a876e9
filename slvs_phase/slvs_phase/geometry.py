r"""Rigid-body geometry, the project's one home for it: SE(3) poses, SO(3) exp/log, quaternions.

Pure numpy (no rclpy, no messages), so every package may import it.

Conventions
-----------
- A pose is a float64 4 x 4 homogeneous matrix. `a_T_b` is the pose of frame b in frame a:
  it maps b coordinates to a coordinates, X_a = a_T_b @ X_b. Translations in metres.
- A rotation vector r (rad) is axis * angle with |r| in [0, pi].
- A twist xi = [v, w] = [vx, vy, vz, wx, wy, wz] (m/s, rad/s) of a frame is expressed in
  that frame: the velocity of its origin and its angular velocity, in its own axes.
- Quaternions are unit and, wherever this module returns one, have w >= 0 (of q and -q,
  which are the same rotation, the one with a non-negative scalar part), so that numbers
  compared or logged do not flip sign. Two orders are spelt out in the names:
  `quaternion` / `xyzw` is the ROS order [x, y, z, w] (geometry_msgs/Quaternion, scipy);
  `quaternion_wxyz` is ABB's order [w, x, y, z] (EGM's u0..u3, RAPID orient).
- A pose 7-vector is [x, y, z, qx, qy, qz, qw] (m, ROS quaternion order), the layout of a
  geometry_msgs/Pose and of the simulator's pose parameters.

Bad input raises ValueError with a sentence naming what was wrong (`what` names the
argument in the caller's terms).
"""

import math

import numpy as np

#: Below this rotation angle (rad) exp/log use their Taylor series (error < 1e-17).
_SMALL_ANGLE = 1e-4
_I3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def make_pose(rotation=None, translation=(0.0, 0.0, 0.0)):
    """A 4 x 4 pose from a 3 x 3 rotation matrix (None: identity) and a translation (3,), m."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = np.asarray(rotation, dtype=np.float64)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def _det3(R):
    return (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1])
            - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
            + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))


def check_rotation(R, what='rotation', atol=1e-6):
    """`R` as a float64 3 x 3 proper rotation (a copy); ValueError if it is not one.

    Proper: finite, R R^T = I within `atol` per element, det R > 0.
    """
    R = np.array(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f'{what} must be a finite 3 x 3 rotation matrix, got shape {R.shape}')
    if np.max(np.abs(R @ R.T - _I3)) > atol or _det3(R) <= 0.0:
        raise ValueError(f'{what} is not a rotation: its 3 x 3 block must be orthonormal with '
                         f'determinant +1')
    return R


def check_pose(T, what='pose', atol=1e-6):
    """`T` as a float64 4 x 4 rigid transform (a copy); ValueError if it is not one.

    Rigid: finite, rotation block orthonormal within `atol` with det +1, last row 0 0 0 1.
    """
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f'{what} must be a finite 4 x 4 rigid transform, got shape {T.shape}')
    if not np.all(np.isfinite(T)):
        raise ValueError(f'{what} must be a finite 4 x 4 rigid transform, got non-finite '
                         f'values')
    if np.max(np.abs(T[3] - _LAST_ROW)) > atol:
        raise ValueError(f'{what} must be a finite 4 x 4 rigid transform (last row 0 0 0 1), '
                         f'got last row {T[3].tolist()}')
    check_rotation(T[:3, :3], f'{what} (rotation block)', atol)
    return T


def invert_pose(T):
    """Inverse of a 4 x 4 rigid transform, (R, t) -> (R^T, -R^T t), without a general solve."""
    T = np.asarray(T, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def hat(w):
    """The 3 x 3 skew matrix [w]x of a 3-vector, with [w]x a = w x a."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def twist_transform(b_T_a):
    """The 6 x 6 b_V_a (adjoint) mapping a twist [v; w] of frame a (in a) to frame b (in b).

    For frames on one rigid body, with (R, t) = b_T_a: w_b = R w_a and
    v_b = R v_a + t x (R w_a) (the velocity of b's origin, which sits at -t from a's).
    """
    T = check_pose(b_T_a, 'b_T_a')
    R, t = T[:3, :3], T[:3, 3]
    V = np.zeros((6, 6))
    V[:3, :3] = R
    V[:3, 3:] = hat(t) @ R
    V[3:, 3:] = R
    return V


def rotation_exp(rotvec):
    """The rotation matrix (3, 3) of a rotation vector (3,), rad (Rodrigues' formula)."""
    x, y, z = np.asarray(rotvec, dtype=np.float64).reshape(3).tolist()
    th2 = x * x + y * y + z * z
    if th2 < _SMALL_ANGLE ** 2:
        # sin(th) / th and (1 - cos th) / th^2 by their series: no 0 / 0 at th = 0
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = 2.0 * math.sin(0.5 * th) ** 2 / th2  # (1 - cos th) / th^2 without cancellation
    # I + a [r]x + b [r]x^2, with [r]x^2 = r r^T - th^2 I, written out
    return np.array([
        [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)]])


def rotation_log(R):
    """The rotation vector (3,), rad, |r| <= pi, of a rotation matrix.

    Computed from the quaternion (w >= 0) as 2 atan2(|q_v|, w) q_v / |q_v|, which is
    accurate at every angle: near 0 (where the trace formula loses digits) and near pi
    (where the antisymmetric part of R vanishes).
    """
    x, y, z, w = matrix_to_quaternion(R).tolist()
    n = math.sqrt(x * x + y * y + z * z)
    if n < _SMALL_ANGLE:
        # 2 atan2(n, w) / n = (2 / w) (1 - n^2 / (3 w^2) + ...); w ~ 1 here
        k = (2.0 / w) * (1.0 - n * n / (3.0 * w * w))
    else:
        k = 2.0 * math.atan2(n, w) / n
    return np.array([k * x, k * y, k * z])


def rotation_angle(R):
    """The geodesic angle of a rotation matrix, rad, in [0, pi]."""
    return float(np.linalg.norm(rotation_log(R)))


def se3_exp(xi):
    """The 4 x 4 pose exp([xi]) of a body twist xi = [v, w] (6,) (closed form).

    exp([xi]) is the motion after unit time at a constant twist expressed in the moving
    frame: a frame at w_T_c moves to w_T_c @ se3_exp(xi * dt).
    """
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    if xi.shape != (6,):
        raise ValueError(f'a twist must be 6 numbers [vx, vy, vz, wx, wy, wz], got shape '
                         f'{xi.shape}')
    v, w = xi[:3], xi[3:]
    th2 = float(w @ w)
    W = hat(w)
    W2 = W @ W
    if th2 < _SMALL_ANGLE ** 2:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
        c = 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = 2.0 * math.sin(0.5 * th) ** 2 / th2  # (1 - cos th) / th^2 without cancellation
        c = (th - math.sin(th)) / (th2 * th)  # its cancellation meets W^2 ~ th^2: harmless
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * W + b * W2
    T[:3, 3] = (np.eye(3) + b * W + c * W2) @ v
    return T


def orthonormalise(R):
    """The rotation nearest to R in the Frobenius norm, for drift removal; (3, 3) float64.

    Near a rotation (max |R^T R - I| < 1e-3 and det R > 0, the drift of integrated
    rotations) Newton's polar iteration R <- R (3 I - R^T R) / 2, whose error squares each
    step, until R^T R = I to 1e-15; otherwise the SVD, U V^T with det +1.
    """
    R = np.array(R, dtype=np.float64)
    for _ in range(6):
        E = R.T @ R - _I3
        err = float(np.max(np.abs(E)))
        if err <= 1e-15:
            return R
        if err > 1e-3 or _det3(R) <= 0.0:
            break
        R = R - 0.5 * (R @ E)
    else:
        return R
    u, _, vt = np.linalg.svd(R)
    if _det3(u @ vt) < 0.0:
        u[:, -1] = -u[:, -1]
    return u @ vt


def quaternion_to_matrix(q_xyzw):
    """The rotation matrix (3, 3) of a quaternion [x, y, z, w] (ROS order; normalised here).

    Raises ValueError when the quaternion is not 4 finite numbers of non-zero norm.
    """
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(-1)
    n = math.sqrt(float(q @ q)) if q.shape == (4,) else 0.0
    if not (math.isfinite(n) and n >= 1e-9):
        raise ValueError(f'a quaternion must be 4 finite numbers [x, y, z, w] of non-zero '
                         f'norm, got {np.atleast_1d(q_xyzw).tolist()!r}')
    x, y, z, w = (v / n for v in q.tolist())
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(R):
    """The unit quaternion [x, y, z, w] (ROS order, w >= 0) of a rotation matrix.

    Shepperd's method: the component of largest magnitude is taken from the diagonal (the
    largest of trace, R_00, R_11, R_22) and the others from off-diagonal sums, so no
    square root of a tiny number is divided by.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=np.float64)[
        :3, :3].tolist()
    tr = r00 + r11 + r22
    if tr >= r00 and tr >= r11 and tr >= r22:
        s = 2.0 * math.sqrt(max(tr + 1.0, 0.0))
        q = [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, s / 4]
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        q = [s / 4, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s]
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        q = [(r01 + r10) / s, s / 4, (r12 + r21) / s, (r02 - r20) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        q = [(r02 + r20) / s, (r12 + r21) / s, s / 4, (r10 - r01) / s]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0:
        n = -n
    return np.array([q[0] / n, q[1] / n, q[2] / n, q[3] / n])


def quaternion_wxyz_to_matrix(q_wxyz):
    """The rotation matrix of a quaternion in ABB's order [w, x, y, z] (EGM u0..u3)."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
    if q.shape != (4,):
        raise ValueError(f'a quaternion must be 4 numbers [w, x, y, z], got shape {q.shape}')
    return quaternion_to_matrix(q[[1, 2, 3, 0]])


def matrix_to_quaternion_wxyz(R):
    """The unit quaternion [w, x, y, z] (ABB's order, w >= 0) of a rotation matrix."""
    return matrix_to_quaternion(R)[[3, 0, 1, 2]]


def pose_from_vector(values, what='pose'):
    """A 4 x 4 pose from a 7-vector [x, y, z, qx, qy, qz, qw] (m, quaternion normalised here).

    Raises
    ------
    ValueError
        If `values` is not 7 finite numbers with a non-zero quaternion.
    """
    try:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        v = np.full(0, np.nan)
    if v.shape != (7,) or not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) < 1e-9:
        raise ValueError(f'{what} must be 7 finite numbers [x, y, z, qx, qy, qz, qw] '
                         f'(m, non-zero quaternion); got {list(np.atleast_1d(values))!r}')
    return make_pose(quaternion_to_matrix(v[3:]), v[:3])


def pose_to_vector(T):
    """The 7-vector [x, y, z, qx, qy, qz, qw] (m, qw >= 0) of a 4 x 4 pose, float64 (7,)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], matrix_to_quaternion(T[:3, :3])])
