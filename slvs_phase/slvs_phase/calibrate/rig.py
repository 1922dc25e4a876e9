"""Camera + projector calibration from views of a planar board under white and fringes.

Per view (`analyse_view`): the board's corners in the white frame (board.detect); checks
(board found, blur, saturation); the column and row sets decoded (slvs_phase.decode) and
each corner's projector (U_p, V_p) read by a local fit (calibrate.phase). Then
(`calibrate_rig`):

1. the camera by cv2.calibrateCamera over every view with the board, the projector as an
   inverse camera by cv2.calibrateCamera over the corners it lights (views with fewer
   than `min_lit_fraction` of their corners lit are skipped for the projector);
2. degenerate-set check (too few views, all parallel, one tilt axis) from the camera's
   board poses;
3. p_T_c by cv2.stereoCalibrate with both intrinsics fixed;
4. a joint least-squares refinement (scipy.optimize.least_squares) of both intrinsics,
   p_T_c and every board pose over all camera and projector corner reprojections;
5. outlier rejection: corners whose residual exceeds max(outlier_sigma RMS,
   outlier_floor_px) are dropped and step 4 re-run (at most `outlier_rounds` times).

Distortion: plumb_bob (k1, k2, p1, p2, k3), k3 held at 0 unless `free_k3`.
"""

from dataclasses import dataclass, field
import math

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from slvs_phase.calibrate.board import Board, detect, subpix_half_window
from slvs_phase.calibrate.checks import (blur_sigma_px, check_view_spread, coverage,
                                         DegenerateSetError, saturated_fraction)
from slvs_phase.calibrate.phase import board_windows, corner_projector_coords
from slvs_phase.calibration import Intrinsics, Rig
from slvs_phase.decode import decode, DecoderParams
from slvs_phase.geometry import make_pose
from slvs_phase.patterns import CalibrationSequence


@dataclass(frozen=True)
class RigOptions:
    """Thresholds of the rig calibration.

    Attributes
    ----------
    min_views : int
        Fewest good views for the camera and for the projector.
    min_corners : int
        Fewest corners for a view to count as "board found".
    max_blur_px : float
        Largest edge blur sigma (px) of a usable view.
    max_saturated : float
        Largest fraction of the board's bounding box at full scale in the white frame.
    min_lit_fraction : float
        Fewest fraction of a view's corners with projector coordinates for the view to
        serve the projector (else "partly outside the projector field").
    outlier_sigma, outlier_floor_px : float
        Corner rejection threshold max(outlier_sigma RMS, outlier_floor_px), px.
    outlier_rounds : int
    phase_window_squares : float
        Half size of the board-aligned window of each corner's phase fit, board squares
        (calibrate.phase.board_windows); >= 1 (within one square of a corner two of its
        quadrants are black and have no usable phase).
    phase_min_relative_modulation : float
        Pixels of a phase-fit window with a modulation below this fraction of the
        window's 95th percentile are left out (black squares, markers).
    phase_reject_sigma : float
        Robust round of the phase fit: pixels beyond this many RMS are dropped.
    projector_at_model_corner : bool
        In the joint refinement, read each corner's projector coordinates where the
        camera model puts the corner, not at the detected corner: (U_p, V_p) + G (x_model
        - x_detected) with G the phase fit's gradient (projector_grad), so the camera
        corners' detection noise (scaled by G: 1.25 in U_p, 2.5 in V_p) does not enter
        the projector residuals.
    free_k3 : bool
        Estimate k3 too (default: held at 0).
    min_tilt_deg : float
        The board normals must spread by at least this angle.
    """

    min_views: int = 8
    min_corners: int = 8
    max_blur_px: float = 2.5
    max_saturated: float = 0.002
    min_lit_fraction: float = 0.8
    outlier_sigma: float = 4.0
    outlier_floor_px: float = 0.3
    outlier_rounds: int = 3
    phase_window_squares: float = 1.25
    phase_min_relative_modulation: float = 0.7
    phase_reject_sigma: float = 5.0
    projector_at_model_corner: bool = True
    free_k3: bool = False
    min_tilt_deg: float = 10.0
    decoder: DecoderParams = DecoderParams(min_modulation_dn=3.0, min_modulation_rel=0.0)

    def __post_init__(self):
        if not (math.isfinite(self.phase_window_squares) and self.phase_window_squares >= 1):
            raise ValueError(f'phase_window_squares must be >= 1 board square, got '
                             f'{self.phase_window_squares!r}')
        if not (0.0 <= self.phase_min_relative_modulation < 1.0):
            raise ValueError(f'phase_min_relative_modulation must be in [0, 1), got '
                             f'{self.phase_min_relative_modulation!r}')


@dataclass
class ViewData:
    """One analysed view.

    Attributes
    ----------
    name : str
    reason : str
        '' when the view serves the camera, else why it was skipped.
    projector_reason : str
        '' when the view serves the projector too, else why not.
    ids : ndarray (N,) int64, camera_px : (N, 2), projector_px : (N, 2) (NaN: unlit)
    projector_grad : ndarray (N, 2, 2)
        d(U_p, V_p) / d(camera x, y) of the phase maps at each corner (the local fit's
        gradient), projector px per camera px.
    blur_px, saturated : float
    """

    name: str
    reason: str = ''
    projector_reason: str = ''
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    camera_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    projector_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    projector_grad: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    blur_px: float = float('nan')
    saturated: float = 0.0

    @property
    def used(self):
        return self.reason == ''

    @property
    def used_by_projector(self):
        return self.used and self.projector_reason == ''


def analyse_view(name, frames, board, sequence, options=RigOptions()):
    """Detect, check and read the projector coordinates of one view's corners.

    Parameters
    ----------
    name : str
    frames : ndarray (sequence.count, H, W) uint8 / uint16
        The view's frames in the order of `sequence` (white, black, columns, rows).
    board : Board
    sequence : CalibrationSequence
    options : RigOptions

    Returns
    -------
    ViewData
    """
    if not isinstance(board, Board):
        raise TypeError(f'board must be a slvs_phase.calibrate.board.Board, got {type(board)}')
    if not isinstance(sequence, CalibrationSequence):
        raise TypeError('sequence must be a slvs_phase.patterns.CalibrationSequence')
    parts = sequence.split(frames)
    white = parts['white']
    full = 255 if white.dtype == np.uint8 else (4095 if white.max() <= 4095 else 65535)
    v = ViewData(name)
    det = detect(board, white, options.min_corners)
    if det is None:
        v.reason = 'board not found'
        return v
    v.ids, v.camera_px = det.ids, det.points
    half = subpix_half_window(board, det.square_px)
    v.blur_px = blur_sigma_px(white, det.points, half)
    v.saturated = saturated_fraction(white, det.points, full)
    if v.saturated > options.max_saturated:
        v.reason = (f'saturated: {100 * v.saturated:.1f} % of the board at full scale '
                    f'(lower the exposure or the projector brightness)')
        return v
    if not (v.blur_px <= options.max_blur_px):
        v.reason = (f'blurred: edge sigma {v.blur_px:.2f} px > {options.max_blur_px} px '
                    f'(refocus, or hold the robot still during the capture)')
        return v
    ru = decode(parts['columns'], sequence.columns, options.decoder)
    rv = decode(parts['rows'], sequence.rows, options.decoder)
    axes, bounds = board_windows(board, det.ids, det.points, options.phase_window_squares)
    pp, grads, reasons = corner_projector_coords(
        det.points, ru.up, rv.up, ru.modulation, rv.modulation, axes=axes, bounds=bounds,
        min_relative_modulation=options.phase_min_relative_modulation,
        reject_sigma=options.phase_reject_sigma, gradients=True)
    v.projector_px, v.projector_grad = pp, grads
    lit = np.all(np.isfinite(pp), axis=1)
    if lit.mean() < options.min_lit_fraction:
        v.projector_reason = (f'partly outside the projector field: {lit.sum()} of '
                              f'{lit.size} corners lit')
    return v


# -- model -----------------------------------------------------------------------------

def _n_dist(free_k3):
    return 5 if free_k3 else 4


def _intr_vec(K, dist, free_k3):
    d = np.zeros(5)
    d[:min(5, np.size(dist))] = np.ravel(dist)[:5]
    return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], d[:_n_dist(free_k3)]])


def _intr_unpack(x):
    K = np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]])
    d = np.zeros(5)
    d[:x.size - 4] = x[4:]
    return K, d


def _pose_vec(T):
    r, _ = cv2.Rodrigues(np.asarray(T)[:3, :3])
    return np.concatenate([r.ravel(), np.asarray(T)[:3, 3]])


def pose_from_vec(x):
    """4 x 4 pose from [rvec (3), t (3)] (Rodrigues, m)."""
    R, _ = cv2.Rodrigues(np.asarray(x[:3], np.float64).reshape(3, 1))
    return make_pose(R, x[3:6])


def project(obj, T, K, dist):
    """Pixels (N, 2) of board points obj (N, 3) seen with pose T (4, 4) through K, dist."""
    r, _ = cv2.Rodrigues(np.asarray(T)[:3, :3])
    p, _ = cv2.projectPoints(np.asarray(obj, np.float64).reshape(-1, 1, 3), r,
                             np.asarray(T)[:3, 3].astype(np.float64), K, dist)
    return p.reshape(-1, 2)


def _flags(free_k3, guess):
    f = 0
    if not free_k3:
        f |= cv2.CALIB_FIX_K3
    if guess:
        f |= cv2.CALIB_USE_INTRINSIC_GUESS
    return f


@dataclass
class RigCalibration:
    """The result of `calibrate_rig`.

    Attributes
    ----------
    rig : Rig
        Calibrated camera, projector and p_T_c (e_T_c, e_T_t from the nominal rig).
    views : list of ViewData
    c_T_target : dict name -> (4, 4)
        Board pose of every used view.
    camera_rms, projector_rms : float
        Reprojection RMS over the kept corners, px (camera, projector pixels).
    per_view : dict name -> dict
        camera_rms, projector_rms (px), corners kept / rejected per view.
    camera_coverage, projector_coverage : (counts (3, 3), missing regions)
    rejected : int
        Corners dropped as outliers.
    messages : list of str
    """

    rig: Rig
    views: list
    c_T_target: dict
    camera_rms: float
    projector_rms: float
    per_view: dict
    camera_coverage: tuple
    projector_coverage: tuple
    rejected: int
    messages: list

    def summary(self):
        """A YAML-able dict of the figures (no arrays)."""
        return {
            'camera_rms_px': float(self.camera_rms),
            'projector_rms_px': float(self.projector_rms),
            'views_used': sum(v.used for v in self.views),
            'views_used_by_projector': sum(v.used_by_projector for v in self.views),
            'corners_rejected': int(self.rejected),
            'skipped': {v.name: v.reason for v in self.views if not v.used},
            'projector_skipped': {v.name: v.projector_reason for v in self.views
                                  if v.used and not v.used_by_projector},
            'per_view': self.per_view,
            'camera_coverage_missing': list(self.camera_coverage[1]),
            'projector_coverage_missing': list(self.projector_coverage[1]),
            'messages': list(self.messages),
        }


def calibrate_rig(views, board, nominal=None, options=RigOptions(), camera_size=None,
                  projector_size=None, progress=None):
    """Calibrate camera, projector and p_T_c from analysed views.

    Parameters
    ----------
    views : list of ViewData
        From `analyse_view`.
    board : Board
    nominal : Rig, optional
        Start values of the projector intrinsics (recommended: its principal point is far
        off-centre) and the e_T_c / e_T_t / frame names carried to the result. Its sizes
        are the image sizes unless given.
    camera_size, projector_size : (width, height), optional
    progress : callable(str), optional

    Raises
    ------
    DegenerateSetError
        Too few good views, all parallel, one tilt axis: the message says what to add.
    """
    say = progress or (lambda s: None)
    if nominal is None and (camera_size is None or projector_size is None):
        raise ValueError('calibrate_rig needs a nominal rig or both image sizes')
    cam_size = tuple(camera_size or (nominal.camera.width, nominal.camera.height))
    proj_size = tuple(projector_size or (nominal.projector.width, nominal.projector.height))
    used = [v for v in views if v.used]
    messages = []
    if len(used) < options.min_views:
        skipped = '; '.join(f'{v.name}: {v.reason}' for v in views if not v.used)
        raise DegenerateSetError(
            f'only {len(used)} of {len(views)} views are usable (need {options.min_views}): '
            f'capture {options.min_views - len(used)} more with the whole board sharp and '
            f'unsaturated, tilted 20-40 deg about both board axes'
            + (f' (skipped: {skipped})' if skipped else ''))
    fk3 = options.free_k3
    obj = [board.object_points(v.ids).astype(np.float32) for v in used]
    img = [v.camera_px.astype(np.float32) for v in used]
    rms_c, Kc, dc, rv, tv = cv2.calibrateCamera(obj, img, cam_size, None, None,
                                                flags=_flags(fk3, False))
    rots = [cv2.Rodrigues(r)[0] for r in rv]
    check_view_spread(rots, options.min_views, options.min_tilt_deg)
    say(f'camera: initial RMS {rms_c:.3f} px over {len(used)} views')
    c_T_t = {v.name: make_pose(R, t.ravel()) for v, R, t in zip(used, rots, tv)}

    pviews = [v for v in used if v.used_by_projector]
    if len(pviews) < options.min_views:
        raise DegenerateSetError(
            f'only {len(pviews)} views light enough of the board with the projector (need '
            f'{options.min_views}): place the board where the light of the projector covers it, '
            f'at the working distance')
    pobj, pimg, pcim = [], [], []
    for v in pviews:
        lit = np.all(np.isfinite(v.projector_px), axis=1)
        pobj.append(board.object_points(v.ids[lit]).astype(np.float32))
        pimg.append(v.projector_px[lit].astype(np.float32))
        pcim.append(v.camera_px[lit].astype(np.float32))
    guess = nominal is not None
    Kp0 = nominal.projector.K.copy() if guess else None
    dp0 = np.zeros(5)
    rms_p, Kp, dp, _, _ = cv2.calibrateCamera(pobj, pimg, proj_size, Kp0, dp0,
                                              flags=_flags(fk3, guess))
    check_view_spread([c_T_t[v.name][:3, :3] for v in pviews], options.min_views,
                      options.min_tilt_deg, 'projector views')
    say(f'projector: initial RMS {rms_p:.3f} px over {len(pviews)} views')
    st = cv2.stereoCalibrate(pobj, pcim, pimg, Kc, dc, Kp, dp, cam_size,
                             flags=cv2.CALIB_FIX_INTRINSIC)
    R, T = st[5], st[6]
    p_T_c = make_pose(R, np.ravel(T))
    say(f'stereo (intrinsics fixed): RMS {st[0]:.3f} px')

    # joint refinement with outlier rejection
    keep_c = {v.name: np.ones(v.ids.size, bool) for v in used}
    keep_p = {v.name: np.all(np.isfinite(v.projector_px), axis=1) if v.used_by_projector
              else np.zeros(v.ids.size, bool) for v in used}
    xc, xp = _intr_vec(Kc, dc, fk3), _intr_vec(Kp, dp, fk3)
    rejected = 0
    for rnd in range(options.outlier_rounds + 1):
        xc, xp, p_T_c, c_T_t, res = _refine(used, board, xc, xp, p_T_c, c_T_t, keep_c,
                                            keep_p, options.projector_at_model_corner)
        allr = np.concatenate([r for r, _ in res.values()] + [r for _, r in res.values()])
        rms = math.sqrt(np.mean(allr ** 2)) if allr.size else 0.0
        thr = max(options.outlier_sigma * rms, options.outlier_floor_px)
        new = 0
        for v in used:
            rc, rp = res[v.name]
            kc, kp = np.flatnonzero(keep_c[v.name]), np.flatnonzero(keep_p[v.name])
            bad_c, bad_p = kc[rc > thr], kp[rp > thr]
            keep_c[v.name][bad_c] = False
            keep_p[v.name][bad_p] = False
            new += bad_c.size + bad_p.size
        if new == 0 or rnd == options.outlier_rounds:
            break
        rejected += new
        say(f'refinement: {new} corner(s) beyond {thr:.3f} px dropped, re-fitting')
    Kc, dc = _intr_unpack(xc)
    Kp, dp = _intr_unpack(xp)
    per_view = {}
    all_c, all_p = [], []
    for v in used:
        rc, rp = res[v.name]
        all_c.append(rc)
        all_p.append(rp)
        per_view[v.name] = {
            'camera_rms_px': float(np.sqrt(np.mean(rc ** 2))) if rc.size else None,
            'projector_rms_px': float(np.sqrt(np.mean(rp ** 2))) if rp.size else None,
            'camera_corners': int(rc.size), 'projector_corners': int(rp.size),
            'camera_rejected': int((~keep_c[v.name]).sum()),
            'projector_rejected': int(np.isfinite(v.projector_px[:, 0]).sum()
                                      - rp.size) if v.used_by_projector else 0,
            'blur_px': float(v.blur_px)}
    all_c, all_p = np.concatenate(all_c), np.concatenate(all_p)
    camera_rms = float(np.sqrt(np.mean(all_c ** 2)))
    projector_rms = float(np.sqrt(np.mean(all_p ** 2))) if all_p.size else float('nan')
    cam_cov = coverage(np.concatenate([v.camera_px[keep_c[v.name]] for v in used]),
                       *cam_size)
    proj_cov = coverage(np.concatenate([v.projector_px[keep_p[v.name]] for v in used]),
                        *proj_size)
    for what, cov in (('camera image', cam_cov), ('projector image', proj_cov)):
        if cov[1]:
            messages.append(f'coverage: no corners in the {", ".join(cov[1])} '
                            f'region(s) of the {what}; add views with the board '
                            f'there for a better distortion estimate')
    camera = Intrinsics(cam_size[0], cam_size[1], Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2],
                        dc, nominal.camera.name if nominal else 'camera')
    projector = Intrinsics(proj_size[0], proj_size[1], Kp[0, 0], Kp[1, 1], Kp[0, 2],
                           Kp[1, 2], dp, nominal.projector.name if nominal else 'projector')
    if nominal is not None:
        rig = Rig(camera, projector, p_T_c, nominal.e_T_c.copy(), nominal.e_T_t.copy(),
                  nominal.camera_frame, nominal.projector_frame)
    else:
        rig = Rig(camera, projector, p_T_c)
    return RigCalibration(rig, views, c_T_t, camera_rms, projector_rms, per_view, cam_cov,
                          proj_cov, rejected, messages)


def _refine(used, board, xc, xp, p_T_c, c_T_t, keep_c, keep_p, at_model_corner):
    """Joint least squares over both intrinsics, p_T_c and the board poses.

    With `at_model_corner` the projector observation of a corner is the phase maps' value
    at the camera model's image of the corner (first order: projector_px + projector_grad
    (model - detected)), so its residuals depend on the camera intrinsics too.
    """
    nI = xc.size
    objs = {v.name: board.object_points(v.ids) for v in used}
    x0 = np.concatenate([xc, xp, _pose_vec(p_T_c)] + [_pose_vec(c_T_t[v.name]) for v in used])
    base = 2 * nI + 6
    # residual layout and sparsity
    rows = []
    n = 0
    for i, v in enumerate(used):
        nc, npj = int(keep_c[v.name].sum()), int(keep_p[v.name].sum())
        rows.append((n, nc, n + 2 * nc, npj))
        n += 2 * nc + 2 * npj
    S = lil_matrix((n, x0.size), dtype=np.int8)
    for i, (a, nc, b, npj) in enumerate(rows):
        pv = slice(base + 6 * i, base + 6 * i + 6)
        S[a:a + 2 * nc, 0:nI] = 1
        S[a:a + 2 * nc, pv] = 1
        S[b:b + 2 * npj, nI:2 * nI] = 1
        if at_model_corner:
            S[b:b + 2 * npj, 0:nI] = 1
        S[b:b + 2 * npj, 2 * nI:2 * nI + 6] = 1
        S[b:b + 2 * npj, pv] = 1

    def fun(x):
        Kc, dc = _intr_unpack(x[:nI])
        Kp, dp = _intr_unpack(x[nI:2 * nI])
        pTc = pose_from_vec(x[2 * nI:2 * nI + 6])
        out = np.empty(n)
        for i, v in enumerate(used):
            a, nc, b, npj = rows[i]
            T = pose_from_vec(x[base + 6 * i:base + 6 * i + 6])
            o = objs[v.name]
            kc, kp = keep_c[v.name], keep_p[v.name]
            if nc:
                out[a:a + 2 * nc] = (project(o[kc], T, Kc, dc) - v.camera_px[kc]).ravel()
            if npj:
                obs = v.projector_px[kp]
                if at_model_corner:
                    shift = project(o[kp], T, Kc, dc) - v.camera_px[kp]
                    obs = obs + np.einsum('nij,nj->ni', v.projector_grad[kp], shift)
                out[b:b + 2 * npj] = (project(o[kp], pTc @ T, Kp, dp) - obs).ravel()
        return out

    # tolerances 1e-8: at 1e-10 the finite-difference steps creep on to max_nfev for a
    # relative cost change of 1e-7 and focal changes of 1e-8 (5 times the time; simulated)
    sol = least_squares(fun, x0, jac_sparsity=S, method='trf', x_scale='jac', xtol=1e-8,
                        ftol=1e-8, gtol=1e-8, max_nfev=60)
    x = sol.x
    r = sol.fun
    res = {}
    for i, v in enumerate(used):
        a, nc, b, npj = rows[i]
        rc = np.hypot(*r[a:a + 2 * nc].reshape(-1, 2).T) if nc else np.zeros(0)
        rp = np.hypot(*r[b:b + 2 * npj].reshape(-1, 2).T) if npj else np.zeros(0)
        res[v.name] = (rc, rp)
    c_T_t = {v.name: pose_from_vec(x[base + 6 * i:base + 6 * i + 6])
             for i, v in enumerate(used)}
    return x[:nI], x[nI:2 * nI], pose_from_vec(x[2 * nI:2 * nI + 6]), c_T_t, res
