"""The nominal torch pose on the pipe: the one definition shared by s* and the preplanned paths.

Frames (docs/CONVENTIONS.md): `pipe` has its origin on the axis at the seam centre and its
z axis along the axis; `t` is the torch TCP frame (z along the torch, pointing out of it
towards the work). Poses are float64 4 x 4 matrices, metres.
"""

import math

import numpy as np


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

    Raises
    ------
    ValueError
        If an argument is not finite.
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
