"""Desired features s*: computed from the model (torch pose on the pipe + calibration).

The other way, teaching (store the current features as s*), is the servo_controller's
`servo/teach` service and needs no geometry.

Frames (docs/CONVENTIONS.md): `pipe` has its origin on the axis at the seam centre and its
z axis along the axis; `t` is the torch TCP frame (z along the torch, pointing out of it
towards the work); `e` the flange; `c` the camera optical frame. `e_T_c` (hand-eye) and
`e_T_t` (TCP) come from the rig calibration (slvs_phase.calibration.Rig). The
camera-projector pose p_T_c does not enter s*: it only matters to the extraction. The
nominal torch pose on the pipe is `slvs_phase.torch_pose.torch_pose_on_pipe`, the one the
preplanned paths use too.
"""

from slvs_phase.features import features_from_pose
from slvs_phase.geometry import check_pose, invert_pose


def camera_pose_for_torch_pose(pipe_T_t, e_T_t, e_T_c):
    """Where the camera sees the pipe when the torch is at `pipe_T_t`.

    c_T_pipe = e_T_c^-1 e_T_t pipe_T_t^-1 (all 4 x 4, m).
    """
    pipe_T_t = check_pose(pipe_T_t, 'pipe_T_t (desired torch pose on the pipe)')
    e_T_t = check_pose(e_T_t, 'e_T_t (torch TCP in the flange)')
    e_T_c = check_pose(e_T_c, 'e_T_c (hand-eye)')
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
