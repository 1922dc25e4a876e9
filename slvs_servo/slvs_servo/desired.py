"""Desired features s*: computed from the model (torch pose on the pipe + calibration).

The other way, teaching (store the current features as s*), is the servo_controller's
`servo/teach` service and needs no geometry.

Frames (docs/CONVENTIONS.md): `pipe` has its origin on the axis at the seam centre and its
z axis along the axis; `t` is the torch TCP frame (z along the torch, pointing out of it
towards the work); `e` the flange; `c` the camera optical frame. `e_T_c` (hand-eye) and
`e_T_t` (TCP) come from the rig calibration (slvs_phase.calibration.Rig). The
camera-projector pose p_T_c does not enter s*: it only matters to the extraction.
"""

import math

import numpy as np

from slvs_servo.features import features_from_pose


def _check_pose(T, what):
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f'{what} must be a finite 4 x 4 pose, got shape {T.shape}')
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0 \
            or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f'{what} is not a rigid transform (rotation not orthonormal or last '
                         f'row not [0, 0, 0, 1])')
    return T


def invert_pose(T):
    """Inverse of a 4 x 4 rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def torch_pose_on_pipe(path_angle, tcp_to_axis=0.0, axial_offset=0.0):
    """The nominal torch pose pipe_T_t at a path point: torch radial, pointing at the axis.

    Parameters
    ----------
    path_angle : float
        Angle of the path point about the pipe z axis, rad (0: torch on the pipe +x side).
    tcp_to_axis : float
        Distance from the pipe axis to the TCP along the torch, m. 0 puts the TCP on the
        axis (the convention of the default rig, whose TCP is the stand-off point 0.45 m
        ahead of the flange, where the torch axis meets the pipe axis).
    axial_offset : float
        TCP position along the pipe axis from the seam centre, m (0: on the seam).

    Returns
    -------
    (4, 4) ndarray
        pipe_T_t: t_z = -(cos a, sin a, 0) (towards the axis), t_y = pipe z (so the pipe
        runs along the image columns for a camera parallel to the torch), t_x = t_y x t_z.
    """
    for name, v in (('path_angle', path_angle), ('tcp_to_axis', tcp_to_axis),
                    ('axial_offset', axial_offset)):
        if not math.isfinite(v):
            raise ValueError(f'{name} must be finite, got {v!r}')
    radial = np.array([math.cos(path_angle), math.sin(path_angle), 0.0])
    t_z = -radial
    t_y = np.array([0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, 0] = np.cross(t_y, t_z)
    T[:3, 1] = t_y
    T[:3, 2] = t_z
    T[:3, 3] = radial * tcp_to_axis + t_y * axial_offset
    return T


def camera_pose_for_torch_pose(pipe_T_t, e_T_t, e_T_c):
    """Where the camera sees the pipe when the torch is at `pipe_T_t`.

    c_T_pipe = e_T_c^-1 e_T_t pipe_T_t^-1 (all 4 x 4, m).
    """
    pipe_T_t = _check_pose(pipe_T_t, 'pipe_T_t (desired torch pose on the pipe)')
    e_T_t = _check_pose(e_T_t, 'e_T_t (torch TCP in the flange)')
    e_T_c = _check_pose(e_T_c, 'e_T_c (hand-eye)')
    return invert_pose(e_T_c) @ e_T_t @ invert_pose(pipe_T_t)


def desired_features(pipe_T_t, e_T_t, e_T_c):
    """Compute s* (5,) for the desired torch pose on the pipe.

    `pipe_T_t` is the desired TCP pose in the pipe frame, `e_T_t` the TCP in the flange and
    `e_T_c` the hand-eye. Raises ValueError when a pose is not rigid or the camera would
    see the axis across the image (u, w undefined).
    """
    return features_from_pose(camera_pose_for_torch_pose(pipe_T_t, e_T_t, e_T_c))


def desired_features_for_rig(rig, pipe_T_t):
    """`desired_features` with e_T_t and e_T_c taken from a slvs_phase.calibration.Rig."""
    return desired_features(pipe_T_t, rig.e_T_t, rig.e_T_c)
