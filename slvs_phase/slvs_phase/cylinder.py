"""Cylinder-axis geometry in the camera optical frame, shared by the axis and seam extractors.

The axis is the line (x_o + u y, y, z_o + w y) of docs/CONVENTIONS.md: point A = (x_o, 0, z_o)
on the plane y = 0, direction d = (u, 1, w). Camera rays are r = (u_c, v_c, 1) in normalised
coordinates, points on them Z r (Z the depth, m). Everything is float64, metres.
The feature vector itself (and the pipe pose for given features) is `slvs_phase.features`.

`render_phase_map` is the exact U_p map of an ideal cylinder (pinhole camera and projector,
no noise, pixel centres sampled): the reference for tests and benchmarks that do not need
the full simulator.
"""

from dataclasses import dataclass
import math

import numpy as np

from slvs_phase.features import axis_direction, features_from_point_direction


@dataclass(frozen=True)
class Axis:
    """A line (x_o + u y, y, z_o + w y) in the camera frame (m, m, -, -)."""

    x_o: float
    z_o: float
    u: float
    w: float

    @property
    def point(self):
        """(x_o, 0, z_o), m."""
        return np.array([self.x_o, 0.0, self.z_o])

    @property
    def direction(self):
        """Unit direction along (u, 1, w)."""
        return axis_direction((self.x_o, 0.0, self.z_o, self.u, self.w))

    def at_y(self, y):
        """Axis points at camera y (array-like, m): shape (..., 3)."""
        y = np.asarray(y, dtype=np.float64)
        return np.stack([self.x_o + self.u * y, y, self.z_o + self.w * y], axis=-1)

    def as_array(self):
        return np.array([self.x_o, self.z_o, self.u, self.w])

    @classmethod
    def from_array(cls, p):
        return cls(float(p[0]), float(p[1]), float(p[2]), float(p[3]))

    @classmethod
    def from_features(cls, s):
        """The axis of a feature vector s = [x_o, y_s, z_o, u, w] (y_s is dropped)."""
        return cls(float(s[0]), float(s[2]), float(s[3]), float(s[4]))

    @classmethod
    def from_point_direction(cls, P, d):
        """The axis through P (3,) along d (3,); ValueError when d is parallel to y = 0."""
        return cls.from_features(features_from_point_direction(P, d))


def axis_from_pose(c_T_pipe):
    """The pipe axis (pipe frame z axis) in the camera frame, and the seam centre S (3,)."""
    T = np.asarray(c_T_pipe, dtype=np.float64)
    return Axis.from_point_direction(T[:3, 3], T[:3, 2]), T[:3, 3].copy()


def generatrix_offsets(u, w, radius):
    """Offsets from the camera-facing generatrix line to the axis (exact, no division by u, w).

    The generatrix of minimal depth per camera row is x = u y + x_D, z = w y + z_D; the axis
    is x = u y + x_D + dx, z = w y + z_D + dz with

        dx = u w R / sqrt(1 + w^2),   dz = R sqrt(1 + w^2)

    (derivation in docs/feature_extraction.md). Returns (dx, dz), m.
    """
    s = math.sqrt(1.0 + w * w)
    return u * w * radius / s, radius * s


def ray_cylinder_depth(uc, vc, axis, radius, far=False):
    """Depth Z (m) where camera rays (uc, vc, 1) meet the cylinder; NaN where they miss.

    `uc`, `vc` broadcast together. The near intersection by default (`far` for the other).
    """
    A = axis.point
    d = axis.direction
    uc, vc = np.broadcast_arrays(np.asarray(uc, np.float64), np.asarray(vc, np.float64))
    # r x d and A x d: |(Z r - A) x d|^2 = R^2 is a Z^2 - 2 b Z + c = 0
    rxd0 = vc * d[2] - d[1]
    rxd1 = d[0] - uc * d[2]
    rxd2 = uc * d[1] - vc * d[0]
    Axd = np.cross(A, d)
    a = rxd0 * rxd0 + rxd1 * rxd1 + rxd2 * rxd2
    b = rxd0 * Axd[0] + rxd1 * Axd[1] + rxd2 * Axd[2]
    c = Axd @ Axd - radius * radius
    disc = b * b - a * c
    with np.errstate(invalid='ignore'):
        root = np.sqrt(disc)
    return (b + root) / a if far else c / (b + root)  # c / (b + root) = (b - root) / a


def render_phase_map(rig, c_T_pipe, radius=0.051, gap=0.002, length=0.5):
    """Exact U_p map (H, W float64, NaN where no lit pipe) of an ideal butt joint.

    Two coaxial cylinders of `radius` along the pipe frame z axis, |z| in [gap/2, gap/2 +
    length]; a pixel is valid when its ray meets the outer surface, the point faces the
    projector and lands inside the projector image. Pinhole models only (no distortion).
    """
    cam, proj = rig.camera, rig.projector
    T = np.asarray(c_T_pipe, dtype=np.float64)
    axis, S = axis_from_pose(T)
    uc = ((np.arange(cam.width) - cam.cx) / cam.fx)[None, :]
    vc = ((np.arange(cam.height) - cam.cy) / cam.fy)[:, None]
    Z = ray_cylinder_depth(uc, vc, axis, radius)
    P = np.stack(np.broadcast_arrays(uc * Z, vc * Z, Z), axis=-1)
    dz = T[:3, 2]
    along = (P - S) @ dz
    normal = P - S - along[..., None] * dz
    R_pc, t_pc = rig.p_T_c[:3, :3], rig.p_T_c[:3, 3]
    C_p = -R_pc.T @ t_pc  # projector centre in the camera frame
    with np.errstate(invalid='ignore'):
        lit = (np.einsum('hwk,hwk->hw', C_p - P, normal) > 0) \
            & (np.abs(along) >= gap / 2) & (np.abs(along) <= gap / 2 + length)
        Pp = P @ R_pc.T + t_pc
        Up = proj.fx * Pp[..., 0] / Pp[..., 2] + proj.cx
        Vp = proj.fy * Pp[..., 1] / Pp[..., 2] + proj.cy
        lit &= (Pp[..., 2] > 0) & (Up >= -0.5) & (Up <= proj.width - 0.5) \
            & (Vp >= -0.5) & (Vp <= proj.height - 0.5)
    return np.where(lit, Up, np.nan)
