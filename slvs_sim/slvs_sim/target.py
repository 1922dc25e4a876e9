"""Planar calibration target scene: the rig's camera looking at a printed board.

The board (slvs_phase.calibrate.board.Board: ChArUco or checkerboard) is printed on a flat
sheet with a white margin, posed by c_T_target (board frame in the camera optical frame),
in front of a dark background. It is lit by the rig's projector (any pattern of
slvs_phase.patterns: a FlatPattern, or a fringe of a column or row set) and by ambient
light, and seen through the camera's optics with the noise and radiometry of the pipe
scenes (slvs_sim.render.Radiometry, Noise).

Per camera pixel (image (H, W), row = camera V, column = camera U):

1. geometry, once per pose (`TargetRenderer.geometry`): n x n sub-pixel rays (box filter
   of the pixel; undistorted once per rig with the camera's plumb_bob coefficients) meet
   the board plane; the printed reflectance is looked up per sub-ray (nearest texel: the
   square edges are exact) and averaged; each sub-ray's surface point is projected into
   the projector through its intrinsics and plumb_bob distortion, and the pixel's
   projector coordinate (U_p, V_p) is the reflectance-weighted mean over its sub-rays
   (what the phase of the integrated pixel reads). The pixel is lit when its points face
   the projector and fall inside the projector image; shading
   E = projector_dn cos(incidence) (optionally * (reference_distance / distance)^2).
2. frames (`TargetRenderer.frame`): S = gain * reflectance * (ambient_dn + E * v ** gamma)
   with v the pattern value at (U_p, V_p) (quantised to projector_bits); the lens blur (a
   Gaussian PSF of `blur_sigma_px`) applied; then the camera's read and shot noise, black
   level, rounding and clipping to the bit depth exactly as slvs_sim.render does.

Truth for tests: `TargetGeometry.U_p`, `V_p` and the board corners' exact camera and
projector pixels (`TargetRenderer.corner_truth`).
"""

from dataclasses import dataclass, field
import math

import cv2
import numpy as np
from slvs_phase.calibrate.board import Board
from slvs_phase.calibration import Rig
from slvs_phase.patterns import CalibrationSequence, FlatPattern, Pattern

from .render import _distort, Noise, Radiometry, standard_normal


@dataclass(frozen=True)
class TargetSurface:
    """The printed target's reflectance and extent.

    Attributes
    ----------
    white, black : float
        Reflectance of the paper and of the ink (fractions; multiplied by the
        radiometry's albedo).
    background : float
        Reflectance of what lies behind the sheet.
    margin_m : float
        White paper around the squares, m.
    texels_per_square : int
        Resolution of the printed texture (square edges exact at any value).
    """

    white: float = 0.9
    black: float = 0.06
    background: float = 0.03
    margin_m: float = 0.02
    texels_per_square: int = 60

    def __post_init__(self):
        for name in ('white', 'black', 'background'):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f'target surface: {name} reflectance must be in [0, 1], '
                                 f'got {v!r}')
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ValueError(f'target surface: margin_m must be >= 0 m, got {self.margin_m!r}')


@dataclass
class TargetGeometry:
    """What one pose of the target looks like, independent of the pattern (H, W) maps.

    Attributes
    ----------
    c_T_target : ndarray (4, 4)
    reflectance : ndarray float32
        Mean printed reflectance over the pixel (times the radiometry's albedo and gain).
    U_p, V_p : ndarray float64
        Projector column and row lighting the pixel (reflectance-weighted over the
        pixel), projector px; NaN where not lit.
    shading : ndarray float32
        Signal per unit pattern value before reflectance (DN), 0 where not lit.
    lit_mask, board_mask : ndarray bool
        The projector lights the pixel's points; the pixel sees the sheet.
    """

    c_T_target: np.ndarray
    reflectance: np.ndarray
    U_p: np.ndarray
    V_p: np.ndarray
    shading: np.ndarray
    lit_mask: np.ndarray
    board_mask: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def shape(self):
        return self.reflectance.shape


def _check_pose(T, name):
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) \
            or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise ValueError(f'{name} must be a finite 4 x 4 rigid transform')
    return T


def expose(signal, radiometry, noise, rng):
    """Noisy, quantised camera image of a noise-free signal (DN, 8-bit scale, float32).

    The same exposure model as slvs_sim.render.Renderer.frame: shot noise of variance
    gain * S / electrons_per_dn and read noise added, black level, rounding, clipping.
    """
    rad = radiometry
    sig = np.array(signal, dtype=np.float32)
    scale = np.float32(rad.full_scale / 255.0)
    if noise is not None and (noise.read_noise_dn > 0 or noise.shot_factor > 0):
        if rng is None:
            rng = np.random.default_rng()
        var = np.maximum(sig, 0) * np.float32(rad.gain * noise.shot_factor)
        var += np.float32(noise.read_noise_dn ** 2)
        np.sqrt(var, out=var)
        var *= standard_normal(rng, sig.shape)
        sig += var
    sig += np.float32(rad.black_level_dn + 0.5 / scale)
    sig *= scale
    np.clip(sig, 0.0, rad.full_scale, out=sig)
    return np.floor(sig, out=sig).astype(rad.dtype)


class TargetRenderer:
    """Renders the calibration target through a `Rig` under any projector pattern.

    Parameters
    ----------
    rig : slvs_phase.calibration.Rig
        Camera and projector intrinsics (with distortion) and p_T_c.
    board : slvs_phase.calibrate.board.Board
    noise : Noise or None
        None: noise-free (still quantised).
    radiometry : Radiometry
    blur_sigma_px : float
        Standard deviation of the lens's Gaussian PSF, camera px (0: none).
    supersampling : int
        n x n sub-pixel rays per pixel (>= 1).
    surface : TargetSurface
    """

    def __init__(self, rig, board, noise=Noise(), radiometry=Radiometry(), blur_sigma_px=0.7,
                 supersampling=4, surface=TargetSurface()):
        if not isinstance(rig, Rig):
            raise TypeError(f'rig must be a slvs_phase.calibration.Rig, got {type(rig)}')
        if not isinstance(board, Board):
            raise TypeError(f'board must be a slvs_phase.calibrate.board.Board, '
                            f'got {type(board)}')
        if noise is not None and not isinstance(noise, Noise):
            raise TypeError(f'noise must be a slvs_sim.render.Noise or None, got {type(noise)}')
        if not isinstance(radiometry, Radiometry):
            raise TypeError(f'radiometry must be a slvs_sim.render.Radiometry, '
                            f'got {type(radiometry)}')
        if not (math.isfinite(blur_sigma_px) and 0 <= blur_sigma_px <= 20):
            raise ValueError(f'blur_sigma_px must be in [0, 20] px, got {blur_sigma_px!r}')
        if not (isinstance(supersampling, (int, np.integer)) and 1 <= supersampling <= 16):
            raise ValueError(f'supersampling must be an integer 1 .. 16, got {supersampling!r}')
        self.rig, self.board, self.noise, self.radiometry = rig, board, noise, radiometry
        self.blur_sigma_px, self.supersampling, self.surface = (
            float(blur_sigma_px), int(supersampling), surface)
        tex = board.texture(surface.texels_per_square).astype(np.float32) / 255.0
        self._texture = (surface.black + (surface.white - surface.black) * tex).ravel()
        self._tex_shape = tex.shape
        self._texel_m = board.square_m / surface.texels_per_square
        cam = rig.camera
        n = self.supersampling
        offs = (np.arange(n) + 0.5) / n - 0.5
        # sub-ray pixel coordinates, (n*n, H*W): sub-sample major so a view is processed
        # in n*n passes over the image
        U, V = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                           np.arange(cam.height, dtype=np.float64))
        rays = []
        for dv in offs:
            for du in offs:
                if cam.has_distortion:
                    # OpenCV's iterative inverse of the plumb_bob model (the fixed point of
                    # slvs_sim.render._undistort, 3x faster), converged to 1e-14
                    pts = np.stack([U.ravel() + du, V.ravel() + dv], axis=1).reshape(-1, 1, 2)
                    xy = cv2.undistortPoints(pts, cam.K, cam.dist, None, None, criteria=(
                        cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14))
                    xn, yn = xy[:, 0, 0], xy[:, 0, 1]
                else:
                    xn = (U.ravel() + du - cam.cx) / cam.fx
                    yn = (V.ravel() + dv - cam.cy) / cam.fy
                rays.append((xn.astype(np.float32), yn.astype(np.float32)))
        self._rays = rays

    @property
    def shape(self):
        """Image size (H, W)."""
        return self.rig.camera.height, self.rig.camera.width

    # -- geometry ----------------------------------------------------------------------

    def geometry(self, c_T_target):
        """Trace one pose of the target (board frame in the camera optical frame)."""
        T = _check_pose(c_T_target, 'c_T_target')
        rig, sf, rad = self.rig, self.surface, self.radiometry
        R, t = T[:3, :3], T[:3, 3]
        nrm = R[:, 2]                             # board z (into the board), camera frame
        if float(nrm @ t) <= 0:
            raise ValueError('the camera sees the back of the target (or its edge)')
        p_T_target = rig.p_T_c @ T
        pc = np.linalg.inv(p_T_target)[:3, 3]     # projector centre, board frame
        if pc[2] >= 0:
            raise ValueError('the projector is behind the target plane')
        Rp, tp = p_T_target[:3, :3], p_T_target[:3, 3]
        proj = rig.projector
        W_b, H_b = self.board.size_m
        m = sf.margin_m
        th, tw = self._tex_shape
        H, W = self.shape
        acc_r = np.zeros(H * W)
        acc_ru = np.zeros(H * W)
        acc_rv = np.zeros(H * W)
        acc_lit = np.zeros(H * W)
        acc_board = np.zeros(H * W)
        acc_shade = np.zeros(H * W)
        Rt = R.T
        nt = float(nrm @ t)
        for xn, yn in self._rays:
            xn = xn.astype(np.float64)
            yn = yn.astype(np.float64)
            denom = nrm[0] * xn + nrm[1] * yn + nrm[2]
            with np.errstate(divide='ignore', invalid='ignore'):
                lam = nt / denom
            front = denom > 1e-9
            X, Y, Z = lam * xn, lam * yn, lam
            # board-frame point
            bx = Rt[0, 0] * (X - t[0]) + Rt[0, 1] * (Y - t[1]) + Rt[0, 2] * (Z - t[2])
            by = Rt[1, 0] * (X - t[0]) + Rt[1, 1] * (Y - t[1]) + Rt[1, 2] * (Z - t[2])
            on_sheet = front & (bx >= -m) & (bx < W_b + m) & (by >= -m) & (by < H_b + m)
            on_sq = front & (bx >= 0) & (bx < W_b) & (by >= 0) & (by < H_b)
            refl = np.where(on_sheet, sf.white, sf.background)
            k = np.flatnonzero(on_sq)
            iu = np.clip((bx[k] / self._texel_m).astype(np.int64, copy=False), 0, tw - 1)
            iv = np.clip((by[k] / self._texel_m).astype(np.int64, copy=False), 0, th - 1)
            refl[k] = self._texture[iv * tw + iu]
            # projector
            Xp = Rp[0, 0] * bx + Rp[0, 1] * by + tp[0]
            Yp = Rp[1, 0] * bx + Rp[1, 1] * by + tp[1]
            Zp = Rp[2, 0] * bx + Rp[2, 1] * by + tp[2]
            with np.errstate(divide='ignore', invalid='ignore'):
                xp, yp = Xp / Zp, Yp / Zp
            if proj.has_distortion:
                xp, yp = _distort(xp, yp, proj.dist)
            Up = proj.fx * xp + proj.cx
            Vp = proj.fy * yp + proj.cy
            lit = front & (Zp > 0) & (Up >= -0.5) & (Up <= proj.width - 0.5) \
                & (Vp >= -0.5) & (Vp <= proj.height - 0.5)
            # incidence: board normal towards the viewer is -z (board frame)
            lx, ly, lz = pc[0] - bx, pc[1] - by, pc[2]
            dist = np.sqrt(lx * lx + ly * ly + lz * lz)
            cos_i = -lz / dist
            falloff = (rad.reference_distance / dist) ** 2 if rad.reference_distance > 0 \
                else 1.0
            shade = rad.projector_dn * np.clip(cos_i, 0.0, None) * falloff
            w = np.where(lit, refl, 0.0)
            acc_r += refl
            acc_ru += w * np.where(lit, Up, 0.0)
            acc_rv += w * np.where(lit, Vp, 0.0)
            acc_lit += w
            acc_board += on_sheet
            acc_shade += np.where(lit, shade * refl, 0.0)
        ns = len(self._rays)
        k = rad.gain * rad.albedo
        refl = (acc_r / ns).reshape(H, W)
        lit_w = acc_lit.reshape(H, W)
        lit_mask = (lit_w > 0).reshape(H, W)
        with np.errstate(divide='ignore', invalid='ignore'):
            Up = np.where(lit_mask, acc_ru.reshape(H, W) / lit_w, np.nan)
            Vp = np.where(lit_mask, acc_rv.reshape(H, W) / lit_w, np.nan)
            # shading per unit reflectance, averaged like the signal it multiplies
            shading = np.where(refl > 0, (acc_shade / ns).reshape(H, W) / refl, 0.0)
        return TargetGeometry(
            c_T_target=T.copy(), reflectance=(k * refl).astype(np.float32), U_p=Up, V_p=Vp,
            shading=shading.astype(np.float32), lit_mask=lit_mask,
            board_mask=(acc_board / ns >= 0.5).reshape(H, W))

    # -- frames ------------------------------------------------------------------------

    def _value(self, geom, pattern, pattern_set_amplitudes):
        """Emitted light 0 .. 1 of a pattern at every pixel, float32 (H, W)."""
        rad = self.radiometry
        if isinstance(pattern, FlatPattern):
            v = np.full(geom.shape, np.float32(pattern.level))
        elif isinstance(pattern, Pattern):
            A, B = pattern_set_amplitudes
            x = geom.U_p if pattern.direction == 'columns' else geom.V_p
            if rad.pixelated_projector:
                ext = self.rig.projector.width if pattern.direction == 'columns' \
                    else self.rig.projector.height
                x = np.clip(np.round(x), 0, ext - 1)
            x = np.nan_to_num(x, nan=0.0)
            v = (A + B * np.cos(2.0 * np.pi * x / pattern.period_px
                                - pattern.phase_shift)).astype(np.float32)
        else:
            raise TypeError(f'pattern must be a slvs_phase.patterns.Pattern or FlatPattern, '
                            f'got {type(pattern)}')
        if rad.projector_bits:
            q = np.float32((1 << rad.projector_bits) - 1)
            v = np.round(v * q) / q
        if rad.gamma != 1.0:
            v = np.power(np.clip(v, 0.0, 1.0), np.float32(rad.gamma))
        return v

    def signal(self, geom, pattern, amplitudes=(0.5, 0.5)):
        """Noise-free image under `pattern` after the lens blur, DN (8-bit scale), float32.

        `amplitudes` (A, B) are the fringe offset and amplitude (of the pattern's set).
        """
        if geom.shape != self.shape:
            raise ValueError(f'geometry of shape {geom.shape} does not belong to this '
                             f'renderer ({self.shape})')
        v = self._value(geom, pattern, amplitudes)
        sig = geom.reflectance * (np.float32(self.radiometry.ambient_dn) + geom.shading * v)
        if self.blur_sigma_px > 0:
            sig = cv2.GaussianBlur(sig, (0, 0), self.blur_sigma_px,
                                   borderType=cv2.BORDER_REPLICATE)
        return sig

    def frame(self, geom, pattern, rng=None, amplitudes=(0.5, 0.5)):
        """One camera image under `pattern`, (H, W) uint8 (8-bit) or uint16 (12-bit)."""
        return expose(self.signal(geom, pattern, amplitudes), self.radiometry, self.noise,
                      rng)

    def sequence_frames(self, geom, sequence, rng=None):
        """The frames of a calibration view, (sequence.count, H, W), in its order."""
        if not isinstance(sequence, CalibrationSequence):
            raise TypeError(f'sequence must be a slvs_phase.patterns.CalibrationSequence, '
                            f'got {type(sequence)}')
        H, W = self.shape
        out = np.empty((sequence.count, H, W), self.radiometry.dtype)
        amp = {'columns': (sequence.columns.amplitude_offset, sequence.columns.amplitude),
               'rows': (sequence.rows.amplitude_offset, sequence.rows.amplitude)}
        for k, p in enumerate(sequence.items()):
            a = amp[p.direction] if isinstance(p, Pattern) else (0.5, 0.5)
            out[k] = self.frame(geom, p, rng, a)
        return out

    # -- truth -------------------------------------------------------------------------

    def corner_truth(self, c_T_target):
        """Exact camera and projector pixels of every board corner.

        Returns
        -------
        camera_px, projector_px : ndarray (N, 2) float64
            In corner-id order; no visibility test.
        """
        T = _check_pose(c_T_target, 'c_T_target')
        obj = self.board.object_points()
        out = []
        for intr, M in ((self.rig.camera, T), (self.rig.projector, self.rig.p_T_c @ T)):
            X = obj @ M[:3, :3].T + M[:3, 3]
            x, y = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
            if intr.has_distortion:
                x, y = _distort(x, y, intr.dist)
            out.append(np.stack([intr.fx * x + intr.cx, intr.fy * y + intr.cy], axis=1))
        return out[0], out[1]


# -- simulated calibration sessions ------------------------------------------------------

#: where the simulated cell's board lies: board frame in the robot base / world,
#: [x, y, z, qx, qy, qz, qw] (m): 0.8 m in front of the base, 0.2 m up, its z axis down
#: (rotation xyz Euler 180, 0, 10 deg); the hand-eye captures of `calibrate simulate` and
#: sim_camera's `board_pose` default
SIM_W_T_BOARD = (0.8, 0.1, 0.2, math.cos(math.radians(5.0)), math.sin(math.radians(5.0)),
                 0.0, 0.0)


def flange_poses_for_views(c_T_targets, w_T_target, e_T_c):
    """The flange poses w_T_e that put the camera at each board pose c_T_target.

    w_T_e = w_T_target inv(c_T_target) inv(e_T_c) (the board fixed in the world / base).

    Parameters
    ----------
    c_T_targets : sequence of (4, 4)
        Board frame in the camera optical frame, m.
    w_T_target, e_T_c : (4, 4)
        Board in world, camera in flange, m.

    Returns
    -------
    list of (4, 4) ndarray
    """
    w_T_target = _check_pose(w_T_target, 'w_T_target')
    c_T_e = np.linalg.inv(_check_pose(e_T_c, 'e_T_c'))
    return [w_T_target @ np.linalg.inv(_check_pose(T, 'c_T_target')) @ c_T_e
            for T in c_T_targets]


def random_board_poses(board, n, seed=0, distance=(0.38, 0.5), tilt_deg=35.0,
                       spread=(0.08, 0.05)):
    """`n` board poses c_T_target spread over the view, tilted about both axes.

    Board centre at depth uniform in `distance` (m), lateral offsets uniform within
    +-spread (m, scaled with depth / 0.45), tilts uniform within +-tilt_deg about the
    camera x and y axes, roll within +-20 deg.
    """
    rng = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation
    cb = np.array([board.size_m[0] / 2, board.size_m[1] / 2, 0.0])
    out = []
    for _ in range(int(n)):
        ang = np.r_[rng.uniform(-tilt_deg, tilt_deg, 2), rng.uniform(-20, 20)]
        R = Rotation.from_euler('xyz', ang, degrees=True).as_matrix()
        z = rng.uniform(*distance)
        P = np.array([rng.uniform(-spread[0], spread[0]) * z / 0.45,
                      rng.uniform(-spread[1], spread[1]) * z / 0.45, z])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, P - R @ cb
        out.append(T)
    return out


def simulate_rig_views(renderer, sequence, poses, seed=0):
    """Yield the frames ((count, H, W)) of every board pose under the calibration sequence."""
    rng = np.random.default_rng(seed)
    for T in poses:
        yield renderer.sequence_frames(renderer.geometry(T), sequence, rng)


def simulate_hand_eye_views(renderer, e_T_c, b_T_target, poses, seed=0):
    """Yield (white frame (H, W), b_T_e) for every board pose c_T_target.

    The robot flange pose that puts the camera there: b_T_e = b_T_target inv(c_T_target)
    inv(e_T_c) (the board fixed in the base frame).
    """
    rng = np.random.default_rng(seed)
    white = FlatPattern('white', 1.0)
    for T in poses:
        b_T_e = b_T_target @ np.linalg.inv(T) @ np.linalg.inv(e_T_c)
        yield renderer.frame(renderer.geometry(T), white, rng), b_T_e
