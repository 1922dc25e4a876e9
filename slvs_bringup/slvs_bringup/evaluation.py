"""Evaluation maths: the paper's torch error measures, offline-programming error injection.

Measures (docs/CONVENTIONS.md): the distance between the torch axis (the TCP z axis as a
line) and the pipe axis (closest distance of the two lines, m) and the angle error
|angle(torch axis, pipe axis) - 90 deg| (rad). Also reported: the seam offset, the signed
distance along the pipe axis from the seam centre to the foot of the common
perpendicular (m), which the two line measures cannot see.

A simulation `Scenario` holds the true world (pipe pose, pipe radius, rig) that the
simulator renders, and the nominal one (what the offline program and the perception
believe). `inject_errors` draws a nominal world from a true one with errors of given
magnitudes in seeded random directions.
"""

from dataclasses import dataclass, field, replace
import math

import numpy as np
from slvs_phase.calibration import default_rig, pose_from_dict, pose_to_dict, Rig
from slvs_phase.geometry import make_pose, rotation_exp


def line_measures(p_torch, d_torch, p_pipe, d_pipe):
    """(distance m, angle error rad, seam offset m) between the torch and pipe axis lines.

    Parameters
    ----------
    p_torch, d_torch : (3,) arrays
        A point of the torch axis (the TCP) and its direction, world frame, m.
    p_pipe, d_pipe : (3,) arrays
        The seam centre on the pipe axis and the axis direction, world frame, m.
    """
    a = np.asarray(d_torch, float) / np.linalg.norm(d_torch)
    b = np.asarray(d_pipe, float) / np.linalg.norm(d_pipe)
    r = np.asarray(p_torch, float) - np.asarray(p_pipe, float)
    n = np.cross(a, b)
    sin_ab = np.linalg.norm(n)
    cos_ab = abs(float(a @ b))
    angle_error = abs(math.pi / 2 - math.atan2(sin_ab, cos_ab))
    if sin_ab < 1e-12:
        distance = float(np.linalg.norm(r - (r @ b) * b))
        return distance, angle_error, float(r @ b)
    distance = abs(float(r @ n)) / sin_ab
    # foot of the common perpendicular on the pipe axis: p_pipe + t b
    ab = float(a @ b)
    t = (float(r @ b) - ab * float(r @ a)) / (1.0 - ab * ab)
    return distance, angle_error, t


def torch_errors(world_T_t, world_T_pipe):
    """`line_measures` of a TCP pose against a pipe pose (both 4 x 4, world frame, m)."""
    Tt, Tp = np.asarray(world_T_t, float), np.asarray(world_T_pipe, float)
    return line_measures(Tt[:3, 3], Tt[:3, 2], Tp[:3, 3], Tp[:3, 2])


def error_stats(values):
    """{'mean', 'rmse', 'max'} of absolute values (same unit as the input)."""
    v = np.abs(np.asarray(values, dtype=np.float64))
    if v.size == 0:
        return {'mean': math.nan, 'rmse': math.nan, 'max': math.nan}
    return {'mean': float(v.mean()), 'rmse': float(np.sqrt(np.mean(v ** 2))),
            'max': float(v.max())}


def improvement(before, after):
    """Relative improvement 1 - after / before of two means (the paper's 73.5 %)."""
    return math.nan if before <= 0 else 1.0 - after / before


def random_vector(rng, length, perpendicular_to=None):
    """A vector of exactly `length` in a uniformly random direction.

    With `perpendicular_to`, the direction lies in the plane perpendicular to that vector.
    """
    v = rng.normal(size=3)
    if perpendicular_to is not None:
        n = np.asarray(perpendicular_to, float) / np.linalg.norm(perpendicular_to)
        v -= (v @ n) * n
    return v * (length / np.linalg.norm(v))


def perturb_pose(T, rng, position, angle, keep_z=False):
    """T with a translation error of `position` m and a rotation error of `angle` rad.

    Both errors point in random directions; the rotation is about the frame's own origin.

    With `keep_z` both errors are perpendicular to the frame's z axis: for the pipe frame a
    shift along or a turn about the pipe axis moves nothing that the torch measures (the
    seam position aside), so the whole error budget goes where it matters.
    """
    T = np.asarray(T, dtype=np.float64)
    z = T[:3, 2] if keep_z else None
    out = T.copy()
    axis = random_vector(rng, 1.0, perpendicular_to=(0.0, 0.0, 1.0) if keep_z else None)
    out[:3, :3] = T[:3, :3] @ rotation_exp(axis * angle)
    out[:3, 3] = T[:3, 3] + random_vector(rng, position, perpendicular_to=z)
    return out


def default_world_T_pipe():
    """Pose of the default pipe: axis along world +y through (0.6, 0, 0.4) m, pipe x up.

    The path point at angle 0 then has the torch pointing straight down (world -z).
    """
    R = np.column_stack([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return make_pose(R, (0.6, 0.0, 0.4))


@dataclass
class ErrorMagnitudes:
    """Offline-programming and calibration error magnitudes (SI: m, rad, relative)."""

    pipe_position: float = 1.0e-3
    pipe_angle: float = math.radians(1.0)
    pipe_radius: float = 0.5e-3
    hand_eye_position: float = 1.0e-3
    hand_eye_angle: float = math.radians(0.5)
    tool_position: float = 0.5e-3
    tool_angle: float = math.radians(0.3)
    focal_relative: float = 0.005
    principal_point_px: float = 2.0

    @classmethod
    def none(cls):
        return cls(*([0.0] * 9))

    def to_dict(self):
        return dict(self.__dict__)


@dataclass
class Scenario:
    """True and nominal worlds of one simulated run (poses 4 x 4, m)."""

    world_T_pipe_true: np.ndarray = field(default_factory=default_world_T_pipe)
    world_T_pipe_nominal: np.ndarray = field(default_factory=default_world_T_pipe)
    radius_true: float = 0.051
    radius_nominal: float = 0.051
    gap_width: float = 0.002
    rig_true: Rig = field(default_factory=default_rig)
    rig_nominal: Rig = field(default_factory=default_rig)
    seed: int = 0
    magnitudes: ErrorMagnitudes = field(default_factory=ErrorMagnitudes.none)

    def to_dict(self):
        return {'seed': self.seed, 'magnitudes': self.magnitudes.to_dict(),
                'world_T_pipe_true': pose_to_dict(self.world_T_pipe_true),
                'world_T_pipe_nominal': pose_to_dict(self.world_T_pipe_nominal),
                'radius_true': self.radius_true, 'radius_nominal': self.radius_nominal,
                'gap_width': self.gap_width,
                'rig_true': self.rig_true.to_dict(), 'rig_nominal': self.rig_nominal.to_dict()}

    @classmethod
    def from_dict(cls, d):
        return cls(pose_from_dict(d['world_T_pipe_true']),
                   pose_from_dict(d['world_T_pipe_nominal']),
                   float(d['radius_true']), float(d['radius_nominal']),
                   float(d.get('gap_width', 0.002)), Rig.from_dict(d['rig_true']),
                   Rig.from_dict(d['rig_nominal']), int(d.get('seed', 0)),
                   ErrorMagnitudes(**d.get('magnitudes', {})))


def inject_errors(nominal, magnitudes, seed):
    """The true world of a run: the nominal `Scenario` with errors of `magnitudes` added.

    The nominal pipe pose, radius and rig stay what the offline program and the perception
    use; the true ones (what the simulator renders) differ by exactly the given magnitudes
    in random directions drawn from `seed` (the pipe's perpendicular to its axis).
    Intrinsics errors scale the true focal lengths by (1 +- focal_relative) and shift the
    principal point by principal_point_px.
    """
    rng = np.random.default_rng(seed)
    m = magnitudes
    world_T_pipe = perturb_pose(nominal.world_T_pipe_nominal, rng, m.pipe_position,
                                m.pipe_angle, keep_z=True)
    radius = float(nominal.radius_nominal + m.pipe_radius * rng.choice([-1.0, 1.0]))
    rn = nominal.rig_nominal
    cam = rn.camera
    f_scale = float(1.0 + m.focal_relative * rng.choice([-1.0, 1.0]))
    dc = random_vector(rng, m.principal_point_px, perpendicular_to=(0, 0, 1))
    cam_true = replace(cam, fx=cam.fx * f_scale, fy=cam.fy * f_scale,
                       cx=float(cam.cx + dc[0]), cy=float(cam.cy + dc[1]), dist=cam.dist.copy())
    rig_true = replace(rn, camera=cam_true,
                       e_T_c=perturb_pose(rn.e_T_c, rng, m.hand_eye_position, m.hand_eye_angle),
                       e_T_t=perturb_pose(rn.e_T_t, rng, m.tool_position, m.tool_angle))
    return replace(nominal, world_T_pipe_true=world_T_pipe, radius_true=radius,
                   rig_true=rig_true, seed=int(seed), magnitudes=m)


def flange_target(world_T_pipe, pipe_T_t, e_T_t):
    """The flange pose world_T_e that puts the TCP at `pipe_T_t` of a pipe at world_T_pipe."""
    return np.asarray(world_T_pipe) @ np.asarray(pipe_T_t) @ np.linalg.inv(e_T_t)


def evaluate_points(scenario, olp_world_T_e, corrected_world_T_e):
    """Per-point measures of the offline program and the corrected path.

    Parameters
    ----------
    scenario : Scenario
        The true world is used: the torch is where the true tool puts it.
    olp_world_T_e, corrected_world_T_e : sequences of (4, 4) arrays
        Flange poses commanded by the offline program and reached after servoing (None for
        a point that has no corrected pose).

    Returns
    -------
    list of dict
        Per point: olp_distance, olp_angle, olp_seam, corrected_distance, corrected_angle,
        corrected_seam (m and rad; NaN when not corrected).
    """
    e_T_t = scenario.rig_true.e_T_t
    rows = []
    for T_olp, T_cor in zip(olp_world_T_e, corrected_world_T_e):
        d0, a0, s0 = torch_errors(np.asarray(T_olp) @ e_T_t, scenario.world_T_pipe_true)
        if T_cor is None:
            d1 = a1 = s1 = math.nan
        else:
            d1, a1, s1 = torch_errors(np.asarray(T_cor) @ e_T_t, scenario.world_T_pipe_true)
        rows.append({'olp_distance': d0, 'olp_angle': a0, 'olp_seam': s0,
                     'corrected_distance': d1, 'corrected_angle': a1, 'corrected_seam': s1})
    return rows


def summarize(rows):
    """Mean / RMSE / max of both measures (and |seam offset|) per method, the improvements.

    `out[method]` ('olp', 'corrected') holds 'distance' (m), 'angle' (rad) and 'seam' (m,
    of the absolute seam offsets), each an `error_stats` dict.
    """
    def col(k):
        return [r[k] for r in rows if math.isfinite(r[k])]
    out = {}
    for method in ('olp', 'corrected'):
        out[method] = {'distance': error_stats(col(f'{method}_distance')),
                       'angle': error_stats(col(f'{method}_angle')),
                       'seam': error_stats(col(f'{method}_seam'))}
    out['improvement'] = {
        'distance': improvement(out['olp']['distance']['mean'],
                                out['corrected']['distance']['mean']),
        'angle': improvement(out['olp']['angle']['mean'], out['corrected']['angle']['mean'])}
    out['points'] = len(rows)
    out['corrected_points'] = len(col('corrected_distance'))
    return out


#: the paper's mean improvements of its method over offline programming
PAPER_IMPROVEMENT = {'distance': 1.0 - 0.317 / 1.195, 'angle': 1.0 - 0.182 / 1.039}
