"""Exact triangulation of camera rays with projector column planes, for any rig pose.

A decoded pixel (U, V) with projector column U_p lies on the camera ray Z r,
r = (u_c, v_c, 1), and on the plane of projector column u_p = (U_p - c_xp) / f_xp, which in
projector coordinates is X_p - u_p Z_p = 0. With X_p = R X_c + t (R, t from p_T_c) and
R_i the rows of R:

    q = 1 / Z = -(R_0 . r - u_p R_2 . r) / (t_0 - u_p t_2)

For the parallel rig (R = I, t = (L, 0, 0)) this is q = (u_p - u_c) / L = Q / L, the
paper's Q; for a rotated projector it is still exact, so the per-row maximum of q is the
point of minimal depth in every rig. Inverse depth is the working quantity because it is
affine in U_p (homoscedastic noise in the parallel case) and finite off the surface.

Camera lens distortion is removed by resampling the phase map onto the ideal pinhole
grid (`undistort_phase_map`); projector distortion is not modelled (the rig must have
zero projector distortion coefficients).
"""

import math

import numpy as np

#: Largest camera or projector image side the extraction accepts, px. The geometry holds
#: per-column and per-row arrays and the kernels per-row buffers, so a size is checked
#: before anything of that size is allocated (a CameraInfo claiming 2^31 columns must not
#: allocate 16 GiB); 16384 px is beyond every sensor and projector this rig is built for.
MAX_IMAGE_SIDE = 16384
#: Largest focal length accepted, px (a 16384 px sensor behind a 1 m lens is below it).
MAX_FOCAL_PX = 1e7


def check_intrinsics(intrinsics, what):
    """Raise ValueError unless `intrinsics` has a usable size and finite, sane numbers.

    Size: integers in [2, MAX_IMAGE_SIDE] px; fx, fy finite in (0, MAX_FOCAL_PX] px;
    cx, cy finite within one image size of the image; distortion coefficients finite.
    Checks only scalars, so it allocates nothing of the claimed size.
    """
    w, h = intrinsics.width, intrinsics.height
    for name, v in (('width', w), ('height', h)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) \
                or not 2 <= v <= MAX_IMAGE_SIDE:
            raise ValueError(f'{what} image {name} must be an integer from 2 to '
                             f'{MAX_IMAGE_SIDE} px, got {v!r}')
    for name in ('fx', 'fy', 'cx', 'cy'):
        v = getattr(intrinsics, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not math.isfinite(v):
            raise ValueError(f'{what} {name} must be a finite number, got {v!r}')
    for name in ('fx', 'fy'):
        v = getattr(intrinsics, name)
        if not 0 < v <= MAX_FOCAL_PX:
            raise ValueError(f'{what} focal length {name} must be in (0, {MAX_FOCAL_PX:g}] px, '
                             f'got {v!r}')
    for name, size in (('cx', w), ('cy', h)):
        v = getattr(intrinsics, name)
        if not -size <= v <= 2 * size:
            raise ValueError(f'{what} principal point {name} = {v!r} px is more than one '
                             f'image size ({size} px) outside the image')
    dist = np.asarray(intrinsics.dist, dtype=np.float64)
    if dist.size > 16 or not np.all(np.isfinite(dist)):
        raise ValueError(f'{what} distortion coefficients must be at most 16 finite numbers')


class RigGeometry:
    """Per-rig constants for triangulating phase maps of one camera size.

    Parameters
    ----------
    rig : slvs_phase.calibration.Rig

    Raises
    ------
    ValueError
        An image size outside [2, MAX_IMAGE_SIDE] px or intrinsics that are not finite
        and sane (`check_intrinsics`; checked before anything is allocated), a p_T_c that
        is not a finite rigid transform, projector lens distortion (not modelled), or the
        camera centre in (or very near) a projector column plane of the image, where depth
        is undefined.
    """

    def __init__(self, rig):
        check_intrinsics(rig.camera, 'camera')
        check_intrinsics(rig.projector, 'projector')
        T = np.asarray(rig.p_T_c, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) \
                or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) \
                or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError('p_T_c must be a finite 4 x 4 rigid transform')
        if rig.projector.has_distortion:
            raise ValueError('projector lens distortion is not modelled by the feature '
                             'extractor; calibrate the projector as a pinhole (zero '
                             'distortion coefficients) or rectify its patterns')
        self.rig = rig
        cam, proj = rig.camera, rig.projector
        self.width, self.height = int(cam.width), int(cam.height)
        # plain floats and contiguous arrays: the numba kernels are compiled for these types
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
        self.u_col = (np.arange(self.width) - cam.cx) / cam.fx
        self.v_row = (np.arange(self.height) - cam.cy) / cam.fy
        R = np.ascontiguousarray(T[:3, :3])
        t = np.ascontiguousarray(T[:3, 3])
        self.R, self.t = R, t
        self.fxp, self.cxp = float(proj.fx), float(proj.cx)
        # the denominator t_0 - u_p t_2 must keep its sign over the projector's columns
        up_edges = (np.array([-0.5, proj.width - 0.5]) - proj.cx) / proj.fx
        den = t[0] - up_edges * t[2]
        if den[0] * den[1] <= 0 or np.min(np.abs(den)) < 1e-6:
            raise ValueError('the camera centre lies in a projector column plane: the rig '
                             'cannot triangulate (check p_T_c)')
        self.baseline_sign = float(np.sign(den[0]))
        self.parallel = bool(np.allclose(R, np.eye(3), atol=1e-12)
                             and abs(t[1]) < 1e-12 and abs(t[2]) < 1e-12)

    def inverse_depth(self, up, cols, rows):
        """1 / Z (1/m) for phase values `up` (projector px) at integer pixel `cols`, `rows`.

        `up`, `cols`, `rows` broadcast together; NaN in `up` stays NaN.
        """
        uc = self.u_col[cols]
        vc = self.v_row[rows]
        return self.inverse_depth_uv(up, uc, vc)

    def inverse_depth_uv(self, up, uc, vc):
        """1 / Z (1/m) at normalised camera coordinates (uc, vc) (any real values)."""
        up_n = (np.asarray(up, dtype=np.float64) - self.cxp) / self.fxp
        R, t = self.R, self.t
        if self.parallel:
            return (up_n - uc) / t[0]
        c0 = R[0, 0] * uc + R[0, 1] * vc + R[0, 2]
        c2 = R[2, 0] * uc + R[2, 1] * vc + R[2, 2]
        return (up_n * c2 - c0) / (t[0] - up_n * t[2])

    def phase_of_point(self, P):
        """Projector column U_p (px) that lights camera-frame points P (..., 3)."""
        Pp = np.asarray(P, dtype=np.float64) @ self.R.T + self.t
        return self.fxp * Pp[..., 0] / Pp[..., 2] + self.cxp

    def points(self, up, cols, rows):
        """Triangulate `up` at pixels (cols, rows) into camera-frame points, shape (..., 3), m."""
        uc = self.u_col[cols]
        vc = self.v_row[rows]
        Z = 1.0 / self.inverse_depth_uv(up, uc, vc)
        return np.stack(np.broadcast_arrays(uc * Z, vc * Z, Z), axis=-1)


def undistort_phase_map(up, intrinsics):
    """Resample a phase map onto the distortion-free pinhole grid of the same K.

    Bilinear; a sample touching an invalid (NaN) pixel stays invalid. Returns float32.
    """
    import cv2
    K = intrinsics.K
    mapx, mapy = cv2.initUndistortRectifyMap(K, intrinsics.dist, None, K,
                                             (intrinsics.width, intrinsics.height),
                                             cv2.CV_32FC1)
    return cv2.remap(np.asarray(up, dtype=np.float32), mapx, mapy, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float('nan'))
