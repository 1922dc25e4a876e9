"""Simulated TCP touch-ups: the flange poses a robot reports when an operator jogs its TCP.

The operator jogs until the torch's real TCP (the true e_T_t on the reached flange) touches
a fixed reference tip, judging contact by eye to `jog_sigma` (m, per axis, Gaussian); the
controller reports the commanded (model) flange pose, which differs from the reached one
by the robot's pose-dependent absolute error (`slvs_sim.robot_model.RobotModel`): so the
recorded poses carry the errors a real touch-up has. The orientations: the torch tilted by
`tilt` (rad) from `b_R_t0` about evenly spread horizontal axes, each touch also spun about
the torch axis. Then a 'z' pose (the tip `elongation` m along the torch's +z from the TCP,
same orientation as the last touch) and an 'x' pose (the tip on its +x axis).
"""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from slvs_phase.calibrate.tcp import Touch
from slvs_phase.geometry import check_pose, invert_pose, make_pose


def simulate_touches(e_T_t, robot, b_p_ref, b_R_t0=None, n_points=6, tilt=math.radians(30.0),
                     elongation=0.1, jog_sigma=5e-5, seed=0):
    """Touch-up flange poses of the true tool `e_T_t` on the tip at `b_p_ref`.

    Parameters
    ----------
    e_T_t : ndarray (4, 4)
        The true tool, m.
    robot : slvs_sim.robot_model.RobotModel
        Where the robot puts its flange for a command (its absolute error).
    b_p_ref : array_like (3,)
        The reference tip in the base frame, m.
    b_R_t0 : ndarray (3, 3), optional
        Torch orientation of the touches before tilting (default: pointing down, -z of
        the base).
    n_points : int
        'point' touches (>= 4 for a calibration).
    tilt : float
        Tilt of the torch from b_R_t0, rad.
    elongation : float
        Distance of the tip from the TCP along the tool axis in the 'z' and 'x' poses, m.
    jog_sigma : float
        Operator's contact judgement, m per axis.
    seed : int

    Returns
    -------
    list of slvs_phase.calibrate.tcp.Touch
        n_points 'point' touches, then 'z' and 'x'.
    """
    e_T_t = check_pose(e_T_t, 'e_T_t')
    q = np.asarray(b_p_ref, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(q)):
        raise ValueError(f'b_p_ref must be a finite point, got {b_p_ref!r}')
    if not (isinstance(n_points, int) and n_points >= 1):
        raise ValueError(f'n_points must be an integer >= 1, got {n_points!r}')
    for name, v in (('tilt', tilt), ('elongation', elongation), ('jog_sigma', jog_sigma)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f'{name} must be finite and >= 0, got {v!r}')
    R0 = np.diag([1.0, -1.0, -1.0]) if b_R_t0 is None else np.asarray(b_R_t0, np.float64)
    rng = np.random.default_rng(seed)
    t_T_e = invert_pose(e_T_t)

    def report(b_T_t):
        reached = b_T_t @ t_T_e
        return robot.command_for(reached)

    touches = []
    R = R0
    for i in range(n_points):
        a = 2.0 * math.pi * i / n_points
        axis = np.array([math.cos(a), math.sin(a), 0.0])
        spin = rng.uniform(-math.pi / 2, math.pi / 2)
        R = Rotation.from_rotvec(tilt * axis).as_matrix() @ R0 \
            @ Rotation.from_rotvec([0.0, 0.0, spin]).as_matrix()
        p = q + rng.normal(0.0, jog_sigma, 3)
        touches.append(Touch(f'touch_{i + 1}', report(make_pose(R, p)), 'point'))
    for kind, col in (('z', 2), ('x', 0)):
        # the tip sits `elongation` along the tool's +axis from the TCP
        p = q - elongation * R[:, col] + rng.normal(0.0, jog_sigma, 3)
        touches.append(Touch(f'elongator_{kind}', report(make_pose(R, p)), kind))
    return touches
