"""Hand-eye calibration: e_T_c from robot flange poses b_T_e and board views.

The board is fixed in the cell; the robot visits M poses. Per view the board pose
c_T_target comes from the calibrated camera (cv2.solvePnP on the detected corners); then

1. e_T_c by cv2.calibrateHandEye (method TSAI, PARK or DANIILIDIS), b_T_target as the
   mean of b_T_e e_T_c c_T_target over the views;
2. a joint least-squares refinement (scipy.optimize.least_squares) of e_T_c and
   b_T_target over the corner reprojections of all views:
   pixel = project(K, dist, inv(e_T_c) inv(b_T_e) b_T_target X);
3. cv2.calibrateRobotWorldHandEye (SHAH) as a cross-check, and the world: with the board
   defining the world frame (or a given w_T_target), w_T_b = w_T_target inv(b_T_target).

Degenerate sets (too few poses, rotations about one axis only or too small) stop with
what to add.
"""

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from slvs_phase.calibrate.board import detect
from slvs_phase.calibrate.checks import blur_sigma_px, DegenerateSetError
from slvs_phase.calibrate.rig import pose_from_vec, project
from slvs_phase.geometry import make_pose

METHODS = {'tsai': cv2.CALIB_HAND_EYE_TSAI, 'park': cv2.CALIB_HAND_EYE_PARK,
           'daniilidis': cv2.CALIB_HAND_EYE_DANIILIDIS}


def _vec(T):
    return np.concatenate([cv2.Rodrigues(np.asarray(T)[:3, :3])[0].ravel(),
                           np.asarray(T)[:3, 3]])


def _inv(T):
    return np.linalg.inv(T)


@dataclass
class HandEyeView:
    """One robot pose and what the camera saw there."""

    name: str
    b_T_e: np.ndarray
    reason: str = ''
    ids: np.ndarray = None
    camera_px: np.ndarray = None
    c_T_target: np.ndarray = None

    @property
    def used(self):
        return self.reason == ''


@dataclass
class HandEyeResult:
    """e_T_c (refined), the initial one of the chosen method, b_T_target, w_T_b, residuals."""

    e_T_c: np.ndarray
    e_T_c_initial: np.ndarray
    b_T_target: np.ndarray
    w_T_b: np.ndarray
    w_T_b_shah: np.ndarray
    method: str
    views: list
    rms_px: float
    per_view: dict
    messages: list

    def summary(self):
        return {'method': self.method, 'reprojection_rms_px': float(self.rms_px),
                'views_used': sum(v.used for v in self.views),
                'skipped': {v.name: v.reason for v in self.views if not v.used},
                'per_view': self.per_view, 'messages': list(self.messages)}


def analyse_view(name, white, b_T_e, board, camera, min_corners=8, max_blur_px=2.5):
    """Detect the board in a white frame and its pose from the calibrated camera."""
    v = HandEyeView(name, np.asarray(b_T_e, np.float64))
    det = detect(board, white, min_corners)
    if det is None:
        v.reason = 'board not found'
        return v
    b = blur_sigma_px(white, det.points, 4)
    if not (b <= max_blur_px):
        v.reason = f'blurred: edge sigma {b:.2f} px > {max_blur_px} px'
        return v
    obj = board.object_points(det.ids)
    ok, r, t = cv2.solvePnP(obj, det.points, camera.K, camera.dist,
                            flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        v.reason = 'no board pose (solvePnP failed)'
        return v
    r, t = cv2.solvePnPRefineLM(obj, det.points, camera.K, camera.dist, r, t)
    v.ids, v.camera_px = det.ids, det.points
    v.c_T_target = make_pose(cv2.Rodrigues(r)[0], t.ravel())
    return v


def check_motion(b_T_e_list, min_poses=6, min_angle_deg=10.0):
    """Stop with what to add when the robot motions cannot determine the hand-eye."""
    n = len(b_T_e_list)
    if n < min_poses:
        raise DegenerateSetError(f'only {n} good robot poses: add at least {min_poses - n} '
                                 f'more, rotated 15-30 deg about two different axes')
    rv = []
    for i in range(n):
        for j in range(i + 1, n):
            A = _inv(b_T_e_list[i]) @ b_T_e_list[j]
            rv.append(Rotation.from_matrix(A[:3, :3]).as_rotvec())
    rv = np.array(rv)
    ang = np.degrees(np.linalg.norm(rv, axis=1))
    if ang.max() < min_angle_deg:
        raise DegenerateSetError(f'the robot poses differ by at most {ang.max():.1f} deg of '
                                 f'rotation: rotate the flange 15-30 deg between poses')
    big = rv[ang >= 0.5 * min_angle_deg]
    axes = big / np.linalg.norm(big, axis=1)[:, None]
    s = np.linalg.svd(axes, compute_uv=False)
    if s.size < 2 or s[1] < 0.15 * s[0]:
        raise DegenerateSetError('all robot rotations are about (nearly) one axis: the '
                                 'hand-eye translation along it is not observable; add '
                                 'poses rotated about a second, perpendicular axis')


def calibrate_hand_eye(views, board, camera, method='tsai', w_T_target=None, min_poses=6,
                       progress=None):
    """e_T_c, b_T_target and w_T_b from analysed views (see the module docstring).

    Parameters
    ----------
    views : list of HandEyeView
    board : Board
    camera : slvs_phase.calibration.Intrinsics
        The calibrated camera.
    method : 'tsai', 'park' or 'daniilidis'
    w_T_target : (4, 4), optional
        The board's pose in the world frame (default: the board is the world).

    Raises
    ------
    DegenerateSetError, ValueError
    """
    say = progress or (lambda s: None)
    if method not in METHODS:
        raise ValueError(f'hand-eye method must be one of {", ".join(METHODS)}, got {method!r}')
    used = [v for v in views if v.used]
    check_motion([v.b_T_e for v in used], min_poses)
    Rg = [v.b_T_e[:3, :3] for v in used]
    tg = [v.b_T_e[:3, 3] for v in used]
    Rt = [v.c_T_target[:3, :3] for v in used]
    tt = [v.c_T_target[:3, 3] for v in used]
    R, t = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=METHODS[method])
    e_T_c0 = make_pose(R, t.ravel())
    # b_T_target: chordal mean of the per-view estimates
    ests = [v.b_T_e @ e_T_c0 @ v.c_T_target for v in used]
    Rm = Rotation.from_matrix([E[:3, :3] for E in ests]).mean().as_matrix()
    b_T_t0 = make_pose(Rm, np.mean([E[:3, 3] for E in ests], axis=0))
    say(f'hand-eye ({method}): initial e_T_c t = {1000 * e_T_c0[:3, 3]} mm')
    objs = [board.object_points(v.ids) for v in used]
    K, dist = camera.K, camera.dist

    def fun(x):
        e_T_c, b_T_t = pose_from_vec(x[:6]), pose_from_vec(x[6:])
        c_T_e = _inv(e_T_c)
        out = [(project(o, c_T_e @ _inv(v.b_T_e) @ b_T_t, K, dist) - v.camera_px).ravel()
               for v, o in zip(used, objs)]
        return np.concatenate(out)

    sol = least_squares(fun, np.concatenate([_vec(e_T_c0), _vec(b_T_t0)]), method='lm',
                        xtol=1e-12, ftol=1e-12)
    e_T_c, b_T_t = pose_from_vec(sol.x[:6]), pose_from_vec(sol.x[6:])
    r = np.hypot(*sol.fun.reshape(-1, 2).T)
    rms = float(np.sqrt(np.mean(r ** 2)))
    per_view = {}
    k = 0
    for v, o in zip(used, objs):
        rv = r[k:k + len(o)]
        k += len(o)
        # pose residual: the board where this view alone puts it vs the joint estimate
        D = _inv(b_T_t) @ v.b_T_e @ e_T_c @ v.c_T_target
        per_view[v.name] = {
            'rms_px': float(np.sqrt(np.mean(rv ** 2))), 'corners': int(len(o)),
            'board_offset_mm': float(1000 * np.linalg.norm(D[:3, 3])),
            'board_rotation_deg': float(np.degrees(np.linalg.norm(
                Rotation.from_matrix(D[:3, :3]).as_rotvec())))}
    say(f'hand-eye refined: reprojection RMS {rms:.3f} px over {len(used)} poses')
    # cross-check: robot-world / hand-eye (world = board)
    Rw = [v.c_T_target[:3, :3] for v in used]             # world2cam: c_T_target
    tw = [v.c_T_target[:3, 3].reshape(3, 1) for v in used]
    Rb = [_inv(v.b_T_e)[:3, :3] for v in used]
    tb = [_inv(v.b_T_e)[:3, 3].reshape(3, 1) for v in used]
    Rbw, tbw, _, _ = cv2.calibrateRobotWorldHandEye(Rw, tw, Rb, tb,
                                                    method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    w_T_b_shah = make_pose(Rbw, np.ravel(tbw))
    w_T_t = np.eye(4) if w_T_target is None else np.asarray(w_T_target, np.float64)
    w_T_b = w_T_t @ _inv(b_T_t)
    msgs = []
    d = b_T_t @ w_T_b_shah                                 # identity when both agree
    dmm = 1000 * float(np.linalg.norm(d[:3, 3]))
    if dmm > 5.0:
        msgs.append(f'robot-world cross-check differs by {dmm:.1f} mm: check the robot poses '
                    f'(units, flange vs TCP)')
    return HandEyeResult(e_T_c, e_T_c0, b_T_t, w_T_b, w_T_t @ w_T_b_shah, method, views, rms,
                         per_view, msgs)
