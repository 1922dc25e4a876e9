"""TCP calibration: the torch tool frame e_T_t from touch-up poses of the robot flange.

The method of the robot makers' "4-point TCP" routines (ABB: TCP, TCP & Z, TCP & Z, X):
a sharp reference tip is fixed in the cell and the robot is jogged until the torch's TCP
(the wire tip at its stick-out) touches it, from N >= 4 flange orientations; the
controller records the flange poses b_T_e_i (base frame, m). Then for every touch

    R_i t + p_i = q,

t = e_p_t (the TCP in the flange) and q = b_p_ref (the tip in the base) unknown: a linear
least-squares problem in (t, q), determined when the orientations differ about at least two
axes (rotations about one axis leave t's component along it free).

Orientation (optional): an 'z' pose puts the reference tip on the tool's +z axis, beyond
the TCP (the robot moved from a touch along the torch axis, away from the tip), and an
'x' pose on its +x axis: q = R_z (t + d z_t) + p_z for an unknown d > 0, so
z_t = normalise(R_z^T (q - p_z) - t). Without them the orientation is the nominal tool's
(common for welding torches: the torch axis comes from the torch's drawing, the TCP is
what bends); with 'z' only the nominal x is projected perpendicular to z.

Residuals per touch: |R_i t + p_i - q|, m. The RMS of the touches is the figure a user
checks (ABB reports the mean and max error); the touch whose removal leaves the best fit
of the others is dropped and named when it is off that fit by > `reject` x its RMS and
> 1 mm (a mis-jogged touch), and the test is repeated while more than 4 remain.

What limits it: the robot's absolute error at the touch poses (they span the tilts, a
few hundred mm of flange travel): ~0.2-0.3 mm of TCP position for 0.4 mm RMS. The z / x
directions from an elongator `d` away carry the difference of the absolute error between
two poses d apart over d: for d = 0.1 m and that robot 0.2-0.4 deg, no better than a
torch drawing; they are worth taking on a robot with absolute-accuracy calibration.
"""

from dataclasses import dataclass, field
import math

import numpy as np

from slvs_phase.calibrate.checks import DegenerateSetError
from slvs_phase.calibration import pose_from_dict, pose_to_dict
from slvs_phase.geometry import check_pose, make_pose

KINDS = ('point', 'z', 'x')


@dataclass
class Touch:
    """One recorded flange pose of a touch-up.

    Attributes
    ----------
    name : str
    b_T_e : ndarray (4, 4)
        Flange pose in the robot base frame as the controller reports it, m.
    kind : str
        'point' (the TCP on the tip), 'z' / 'x' (the tip on the tool's +z / +x axis).
    """

    name: str
    b_T_e: np.ndarray
    kind: str = 'point'

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f'touch {self.name!r}: kind must be one of {KINDS}, '
                             f'got {self.kind!r}')
        self.b_T_e = check_pose(self.b_T_e, f'touch {self.name!r} b_T_e')


@dataclass
class TcpResult:
    """What `calibrate_tcp` found.

    Attributes
    ----------
    e_T_t : ndarray (4, 4)
        The calibrated tool frame in the flange, m.
    b_p_ref : ndarray (3,)
        The reference tip in the robot base, m.
    residuals : dict
        Per 'point' touch name: |R_i t + p_i - q|, m.
    rms : float
        RMS of the residuals, m.
    orientation : str
        Where the rotation of e_T_t comes from: 'z, x', 'z (x from the nominal tool)' or
        'nominal tool'.
    conditioning : float
        Smallest over largest singular value of the stacked (R_i - R_mean): how well the
        touch orientations determine t (0: one axis only).
    messages : list of str
        Outliers and warnings, for the report.
    """

    e_T_t: np.ndarray
    b_p_ref: np.ndarray
    residuals: dict
    rms: float
    orientation: str
    conditioning: float
    messages: list = field(default_factory=list)

    def summary(self):
        """Plain-data figures for a report (m)."""
        return {'tcp_position_m': [float(v) for v in self.e_T_t[:3, 3]],
                'reference_point_m': [float(v) for v in self.b_p_ref],
                'rms_m': float(self.rms),
                'max_m': float(max(self.residuals.values())),
                'orientation': self.orientation,
                'conditioning': float(self.conditioning),
                'per_touch_m': {k: float(v) for k, v in self.residuals.items()},
                'messages': list(self.messages)}


def _unit(v, what):
    n = float(np.linalg.norm(v))
    if not n > 1e-9:
        raise DegenerateSetError(f'the {what} pose does not move the reference tip off the '
                                 f'TCP: jog 50-150 mm along the tool axis from a touch')
    return v / n


def _solve(points):
    """Least-squares (t, q) of R_i t + p_i = q over the 'point' touches."""
    A = np.zeros((3 * len(points), 6))
    b = np.zeros(3 * len(points))
    for i, t in enumerate(points):
        A[3 * i:3 * i + 3, :3] = t.b_T_e[:3, :3]
        A[3 * i:3 * i + 3, 3:] = -np.eye(3)
        b[3 * i:3 * i + 3] = -t.b_T_e[:3, 3]
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    return x[:3], x[3:]


def _residual(touch, tcp, q):
    """|R t + p - q| of one touch, m."""
    return float(np.linalg.norm(touch.b_T_e[:3, :3] @ tcp + touch.b_T_e[:3, 3] - q))


def check_orientations(rotations, min_angle_deg=20.0):
    """Stop with what to add when the touch orientations cannot determine the TCP.

    Returns the conditioning (smallest / largest singular value of the stacked
    R_i - R_mean, 0 .. 1).
    """
    R = np.asarray(rotations, dtype=np.float64)
    n = R.shape[0]
    if n < 4:
        raise DegenerateSetError(f'only {n} touches of the reference tip: add at least '
                                 f'{4 - n} more, the torch tilted 20-40 deg each way')
    spread = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            c = (np.trace(R[i].T @ R[j]) - 1.0) / 2.0
            spread = max(spread, math.degrees(math.acos(min(1.0, max(-1.0, c)))))
    if spread < min_angle_deg:
        raise DegenerateSetError(f'the touch orientations differ by at most {spread:.1f} deg:'
                                 f' tilt the torch {min_angle_deg:.0f}-40 deg between touches')
    D = (R - R.mean(axis=0)).reshape(-1, 3)
    s = np.linalg.svd(D, compute_uv=False)
    cond = float(s[-1] / s[0]) if s[0] > 0 else 0.0
    if cond < 0.05:
        raise DegenerateSetError('all touch orientations turn about (nearly) one axis: the '
                                 'TCP along that axis is not observable; add touches '
                                 'tilted about a second, perpendicular axis')
    return cond


def calibrate_tcp(touches, nominal_e_T_t=None, reject=5.0, min_angle_deg=20.0):
    """e_T_t from touch-up poses (module docstring).

    Parameters
    ----------
    touches : sequence of Touch
        At least 4 'point' touches; at most one 'z' and one 'x'.
    nominal_e_T_t : ndarray (4, 4), optional
        The nominal tool: its rotation is kept where no 'z' / 'x' pose gives one
        (default identity).
    reject : float
        A 'point' touch off the fit of the others by more than `reject` x their RMS
        (and 1 mm) is dropped and named in the messages (module docstring).
    min_angle_deg : float
        Least spread of the touch orientations.

    Returns
    -------
    TcpResult

    Raises
    ------
    DegenerateSetError
        Too few touches or orientations that do not determine the TCP (says what to add).
    ValueError, TypeError
        Malformed touches.
    """
    touches = list(touches)
    for t in touches:
        if not isinstance(t, Touch):
            raise TypeError(f'touches must be Touch objects, got {type(t).__name__}')
    names = [t.name for t in touches]
    if len(set(names)) != len(names):
        raise ValueError('touch names must be unique')
    nominal = np.eye(4) if nominal_e_T_t is None \
        else check_pose(nominal_e_T_t, 'nominal_e_T_t')
    points = [t for t in touches if t.kind == 'point']
    extra = {k: [t for t in touches if t.kind == k] for k in ('z', 'x')}
    for k, lst in extra.items():
        if len(lst) > 1:
            raise ValueError(f'at most one {k!r} touch, got {len(lst)}')
    if not (math.isfinite(reject) and reject > 1.0):
        raise ValueError(f'reject must be a finite factor > 1, got {reject!r}')
    messages = []
    used = list(points)
    while True:
        cond = check_orientations([t.b_T_e[:3, :3] for t in used], min_angle_deg)
        tcp, q = _solve(used)
        res = {t.name: _residual(t, tcp, q) for t in used}
        if len(used) <= 4:
            break
        # leave-one-out: a mis-jogged touch pulls the joint fit (and so the residuals of
        # all touches) towards it; the fit without it is the one that fits the rest best
        best = None
        for t in used:
            others = [o for o in used if o is not t]
            fit = _solve(others)
            rms = math.sqrt(np.mean([_residual(o, *fit) ** 2 for o in others]))
            if best is None or rms < best[1]:
                best = (t, rms, _residual(t, *fit))
        worst, rms_rest, off = best
        if off > max(reject * rms_rest, 1e-3):
            messages.append(f'touch {worst.name} is {1e3 * off:.2f} mm off the fit of the '
                            f'others (their RMS {1e3 * rms_rest:.2f} mm): dropped, re-jog it')
            used = [t for t in used if t is not worst]
            continue
        break
    for t in points:
        if t.name not in res:
            res[t.name] = _residual(t, tcp, q)

    def axis_of(t, what):
        R, p = t.b_T_e[:3, :3], t.b_T_e[:3, 3]
        return _unit(R.T @ (q - p) - tcp, what)

    if extra['z']:
        z = axis_of(extra['z'][0], 'z')
        if extra['x']:
            x_raw = axis_of(extra['x'][0], 'x')
            orientation = 'z, x'
        else:
            x_raw = nominal[:3, 0]
            orientation = 'z (x from the nominal tool)'
        x_ax = x_raw - (x_raw @ z) * z
        if not np.linalg.norm(x_ax) > 0.1:
            raise DegenerateSetError('the x direction is (nearly) along the z axis: put the '
                                     'tip on the tool x axis, perpendicular to the torch')
        x_ax /= np.linalg.norm(x_ax)
        R_t = np.column_stack([x_ax, np.cross(z, x_ax), z])
    elif extra['x']:
        raise ValueError("an 'x' touch needs a 'z' touch too (x is made perpendicular to z)")
    else:
        R_t = nominal[:3, :3].copy()
        orientation = 'nominal tool'
    vals = np.array([res[t.name] for t in used])
    return TcpResult(make_pose(R_t, tcp), q, res, float(np.sqrt(np.mean(vals ** 2))),
                     orientation, cond, messages)


def touches_to_dict(touches):
    """Touches as plain data: {'touches': [{name, kind, b_T_e: {translation, rotation}}]}."""
    return {'touches': [{'name': t.name, 'kind': t.kind, 'b_T_e': pose_to_dict(t.b_T_e)}
                        for t in touches]}


def touches_from_dict(d):
    """Inverse of `touches_to_dict`; raises ValueError naming the bad entry."""
    if not isinstance(d, dict) or not isinstance(d.get('touches'), list):
        raise ValueError("a touch file holds a mapping with a 'touches' list")
    out = []
    for k, e in enumerate(d['touches']):
        if not isinstance(e, dict) or 'b_T_e' not in e:
            raise ValueError(f'touch {k + 1}: expected a mapping with name, kind and b_T_e '
                             f'(translation [m], rotation [qx, qy, qz, qw]), got {e!r}')
        name = str(e.get('name', f'touch_{k + 1}'))
        out.append(Touch(name, pose_from_dict(e['b_T_e'], f'touch {name!r} b_T_e'),
                         str(e.get('kind', 'point'))))
    return out
