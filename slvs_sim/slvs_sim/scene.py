"""The simulated scene: two coaxial pipes meeting at a butt joint with an I-groove gap.

Pipe frame (docs/CONVENTIONS.md): origin on the pipe axis at the seam centre (the middle
of the gap), z along the axis. The outer surface is the cylinder x^2 + y^2 = radius^2 for
gap / 2 <= |z| <= gap / 2 + length; the groove (|z| < gap / 2), the pipe interior seen
through it or through an open end, and everything behind the pipes return no light.

Optional roughness is a smooth random radial deviation h(s, z) of the outer surface
(s = radius * theta the arc length, theta = atan2(y, x)), a sum of random plane waves with a
Gaussian spectrum: RMS `roughness` (m) and correlation length `roughness_length` (m). It
moves the surface points (and so the true projector column) and tilts the normals.

Imperfect joints (issue 13; all off by default, then the scene is the ideal one above):

- ovality: each pipe's radius is radius * (1 + ovality / 2 * cos 2 (theta_j - angle_j)) in
  its own frame ((D_max - D_min) / D = ovality; pipe A: ovality_angle, B: ovality_angle_b);
- high-low and kink: pipe A (z < 0) and pipe B (z > 0) have their own axes. B's axis passes
  through +high_low / 2 * e(high_low_angle) at the seam plane and A's through -high_low / 2
  * e(high_low_angle), e(a) = (cos a, sin a, 0); B's axis is turned by +kink / 2 and A's by
  -kink / 2 about the pipe-frame axis e(kink_angle + pi / 2), so they meet the angle kink;
- the gap varies around the circumference: gap(theta) = gap + gap_variation
  * cos(theta - gap_angle); pipe A ends at z = -gap(theta) / 2 and B at +gap(theta) / 2
  (pipe-frame z, theta = atan2(y, x) of the pipe frame);
- tack welds: `tacks` beads evenly spaced from tack_angle, each tack_length of arc long,
  spanning the gap and tack_overlap beyond each edge, height tack_height (a cos^2 x cos^2
  bump on the reference cylinder): they bridge the gap.

The reference geometry (what the ground truth and the evaluation call "the pipe"): the
pipe frame itself. Its z axis is the bisector of the two pipe axes, through the midpoint of
their seam-plane points (A's and B's axes are placed symmetrically about it), i.e. the
axis a fit of the two pipes at the seam gives; the seam centre at the torch's
circumferential position theta is the axis point at the mid-gap z = (z_B_end(theta) +
z_A_end(theta)) / 2 = 0, the pipe-frame origin. So slvs_sim.ground_truth, which takes
c_T_pipe, is unchanged for imperfect joints. A least-squares line through both axes over
+-L of the seam differs from it by L / 2 * sin(kink / 2) (the kink's V), see
`best_fit_axis`: an extractor fitting the visible pipe sees that bias.

Surface albedo (multiplies the diffuse reflection and the ambient light; 1 by default):
albedo(theta, z) = exp(albedo_variation * f(s, z)) with f a unit-RMS random plane-wave field
of correlation length albedo_length (mill scale, rust; seed albedo_seed), times ink_albedo
inside each of `ink_marks` elliptical marks (ink_width wide, 3 x as long axially, within
60 mm of the seam, seeded).
"""

from dataclasses import dataclass, field
import math

import numpy as np
from slvs_phase.calibration import pose_from_dict, pose_to_dict, read_yaml
from slvs_phase.parameters import param

#: number of plane waves of the roughness field
_ROUGHNESS_WAVES = 48
#: grid step of the tabulated albedo field, m
ALBEDO_STEP = 0.0005

#: the scene keys of the imperfect-joint and albedo effects (all neutral at their defaults)
EFFECT_KEYS = ('ovality', 'ovality_angle', 'ovality_angle_b', 'high_low', 'high_low_angle',
               'kink', 'kink_angle', 'gap_variation', 'gap_angle', 'tacks', 'tack_angle',
               'tack_length', 'tack_height', 'tack_overlap', 'albedo_variation',
               'albedo_length', 'albedo_seed', 'ink_marks', 'ink_albedo', 'ink_width')
_INT_KEYS = ('roughness_seed', 'tacks', 'albedo_seed', 'ink_marks')


@dataclass
class PipeScene:
    """Two coaxial pipes at a butt joint, posed in the world.

    Attributes
    ----------
    radius : float
        Outer radius of both pipes, m (default 0.051, a 102 mm pipe).
    gap : float
        Width of the I-groove between the two pipe ends, m (default 0.002; 0 allowed).
    length : float
        Length of each pipe, m, measured from its end at the groove.
    roughness : float
        RMS radial deviation of the surface, m (0: a perfect cylinder).
    roughness_length : float
        Correlation length of the roughness along the surface, m.
    roughness_seed : int
        Seed of the roughness field (the field is part of the scene, not of the noise).
    w_T_pipe : ndarray, shape (4, 4)
        Pose of the pipe frame in the world.
    ovality, ovality_angle, ovality_angle_b : float
        (D_max - D_min) / D of each pipe (0 .. 0.05) and the angle of pipe A's and pipe B's
        major axis in its own frame, rad.
    high_low, high_low_angle : float
        Offset between the two pipe axes at the seam plane, m, and its direction, rad.
    kink, kink_angle : float
        Angle between the two pipe axes, rad, and the direction pipe B's axis tilts to, rad.
    gap_variation, gap_angle : float
        Amplitude of the gap's variation around the circumference, m (< gap), and the angle
        of the widest gap, rad.
    tacks : int
        Number of tack welds bridging the gap (0: none).
    tack_angle, tack_length, tack_height, tack_overlap : float
        Angle of the first tack, rad; arc length, height and overlap beyond each gap edge
        of every tack, m.
    albedo_variation, albedo_length : float
        RMS of the log albedo of the mill-scale / rust field and its correlation length, m.
    albedo_seed : int
        Seed of the albedo field and the ink marks.
    ink_marks : int
        Number of marking-ink spots; ink_albedo their albedo factor, ink_width their
        width, m.
    """

    radius: float = param(0.051, 'pipe outer radius', 'm', lo=0.005, hi=1.0, read_only=True)
    gap: float = param(0.002, 'I-groove gap', 'm', lo=0.0, hi=0.05, read_only=True)
    length: float = param(0.5, 'length of each pipe', 'm', lo=0.01, hi=10.0, read_only=True)
    roughness: float = param(0.0, 'RMS radial surface deviation', 'm', lo=0.0, hi=1e-3,
                             read_only=True)
    roughness_length: float = param(0.002, 'roughness correlation length', 'm', lo=1e-5,
                                    hi=1.0, read_only=True)
    roughness_seed: int = param(0, 'seed of the roughness field', lo=0, hi=2**32 - 1,
                                read_only=True)
    w_T_pipe: np.ndarray = field(default_factory=lambda: np.eye(4))
    ovality: float = 0.0
    ovality_angle: float = 0.0
    ovality_angle_b: float = 0.0
    high_low: float = 0.0
    high_low_angle: float = 0.0
    kink: float = 0.0
    kink_angle: float = 0.0
    gap_variation: float = 0.0
    gap_angle: float = 0.0
    tacks: int = 0
    tack_angle: float = 0.0
    tack_length: float = 0.006
    tack_height: float = 0.001
    tack_overlap: float = 0.001
    albedo_variation: float = 0.0
    albedo_length: float = 0.01
    albedo_seed: int = 0
    ink_marks: int = 0
    ink_albedo: float = 0.3
    ink_width: float = 0.004

    def __post_init__(self):
        for name in ('radius', 'length', 'roughness_length'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
                raise ValueError(f'pipe scene: {name} must be a positive number of metres, '
                                 f'got {v!r}')
        for name in ('gap', 'roughness'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0):
                raise ValueError(f'pipe scene: {name} must be a non-negative number of '
                                 f'metres, got {v!r}')
        if self.roughness > 0.1 * self.radius:
            raise ValueError(f'pipe scene: roughness {self.roughness} m is not small against '
                             f'the radius {self.radius} m (the model is first order)')
        for name in ('ovality_angle', 'ovality_angle_b', 'high_low_angle', 'kink_angle',
                     'gap_angle', 'tack_angle'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
                raise ValueError(f'pipe scene: {name} must be a finite angle (rad), got {v!r}')
        for name, hi in (('ovality', 0.05), ('high_low', 0.01), ('kink', math.radians(5.0)),
                         ('gap_variation', 0.05), ('tack_length', 1.0), ('tack_height', 0.01),
                         ('tack_overlap', 0.01), ('albedo_variation', 3.0),
                         ('ink_albedo', 1.0), ('ink_width', 0.1)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)
                    and 0.0 <= v <= hi):
                raise ValueError(f'pipe scene: {name} must be a number in [0, {hi:g}], '
                                 f'got {v!r}')
        if not self.albedo_length > 0:
            raise ValueError(f'pipe scene: albedo_length must be > 0 m, '
                             f'got {self.albedo_length!r}')
        if self.gap_variation > 0 and self.gap_variation >= self.gap:
            raise ValueError(f'pipe scene: gap_variation {self.gap_variation} m must be '
                             f'smaller than the gap {self.gap} m')
        for name in ('tacks', 'ink_marks', 'albedo_seed', 'roughness_seed'):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ValueError(f'pipe scene: {name} must be a non-negative integer, '
                                 f'got {v!r}')
        T = np.asarray(self.w_T_pipe, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) \
                or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) \
                or not np.allclose(T[3], (0, 0, 0, 1)):
            raise ValueError('pipe scene: w_T_pipe must be a 4 x 4 rigid transform')
        self.w_T_pipe = T
        self._waves = None
        self._albedo_table = None
        self._albedo_grid = None

    # -- roughness -------------------------------------------------------------------------

    def _wave_table(self):
        """Wave vectors (k_s, k_z) (rad/m), phases and amplitude of the roughness field."""
        if self._waves is None:
            rng = np.random.default_rng(self.roughness_seed)
            # Gaussian correlation exp(-r^2 / (2 l^2)) has a Gaussian spectrum of std 1/l.
            k = rng.standard_normal((_ROUGHNESS_WAVES, 2)) / self.roughness_length
            # integer waves around the circumference so that the field is periodic in theta
            k[:, 0] = np.round(k[:, 0] * self.radius) / self.radius
            phase = rng.uniform(0.0, 2.0 * np.pi, _ROUGHNESS_WAVES)
            amp = self.roughness * math.sqrt(2.0 / _ROUGHNESS_WAVES)
            self._waves = (k, phase, amp)
        return self._waves

    def surface_deviation(self, theta, z):
        """Radial deviation h and its gradient at surface points (pipe frame).

        Parameters
        ----------
        theta, z : ndarray, same shape
            Angle about the axis, rad (atan2(y, x)), and axial coordinate, m.

        Returns
        -------
        h, dh_ds, dh_dz : ndarray, like theta
            Deviation (m, outwards positive) and its derivatives along the arc length
            s = radius * theta and along z (dimensionless). Zeros without roughness.
        """
        theta = np.asarray(theta, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        if self.roughness == 0.0:
            zero = np.zeros(np.broadcast(theta, z).shape)
            return zero, zero.copy(), zero.copy()
        k, phase, amp = self._wave_table()
        s = self.radius * theta
        h = np.zeros(np.broadcast(theta, z).shape)
        dh_ds = np.zeros_like(h)
        dh_dz = np.zeros_like(h)
        for (ks, kz), ph in zip(k, phase):
            arg = ks * s + kz * z + ph
            h += np.cos(arg)
            sn = np.sin(arg)
            dh_ds -= ks * sn
            dh_dz -= kz * sn
        return amp * h, amp * dh_ds, amp * dh_dz

    # -- file format -----------------------------------------------------------------------

    def to_dict(self):
        out = {'radius': float(self.radius), 'gap': float(self.gap),
               'length': float(self.length), 'roughness': float(self.roughness),
               'roughness_length': float(self.roughness_length),
               'roughness_seed': int(self.roughness_seed),
               'w_T_pipe': pose_to_dict(self.w_T_pipe)}
        for name in EFFECT_KEYS:
            v = getattr(self, name)
            out[name] = int(v) if name in _INT_KEYS else float(v)
        return out

    @classmethod
    def from_dict(cls, d):
        """A scene from a mapping with the attribute names (all optional)."""
        if not isinstance(d, dict):
            raise ValueError(f'pipe scene: expected a mapping, got {d!r}')
        unknown = set(d) - {'radius', 'gap', 'length', 'roughness', 'roughness_length',
                            'roughness_seed', 'w_T_pipe'} - set(EFFECT_KEYS)
        if unknown:
            raise ValueError(f'pipe scene: unknown keys {sorted(unknown)}')
        kw = {k: float(v) for k, v in d.items()
              if k not in ('w_T_pipe',) + _INT_KEYS}
        for k in _INT_KEYS:
            if k in d:
                kw[k] = int(d[k])
        if 'w_T_pipe' in d:
            kw['w_T_pipe'] = pose_from_dict(d['w_T_pipe'], 'w_T_pipe')
        return cls(**kw)

    # -- imperfect joints ------------------------------------------------------------------

    @property
    def ideal_geometry(self):
        """True when the surface is the two coaxial cylinders (roughness aside)."""
        return (self.ovality == 0.0 and self.high_low == 0.0 and self.kink == 0.0
                and self.gap_variation == 0.0 and self.tacks == 0)

    def pipe_T_part(self, side):
        """Pose of pipe A's (side -1) or pipe B's (side +1) own frame in the pipe frame.

        The part frame has its z axis along that pipe's axis and its origin on that axis
        in the pipe frame's seam plane neighbourhood (at -+ high_low / 2 e(high_low_angle)).
        """
        if side not in (-1, 1):
            raise ValueError(f'side must be -1 (pipe A, z < 0) or +1 (pipe B), got {side!r}')
        a = self.kink_angle + 0.5 * math.pi
        axis = np.array([math.cos(a), math.sin(a), 0.0])
        ang = side * 0.5 * self.kink
        K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                      [-axis[1], axis[0], 0.0]])
        R = np.eye(3) + math.sin(ang) * K + (1.0 - math.cos(ang)) * (K @ K)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = side * 0.5 * self.high_low * np.array(
            [math.cos(self.high_low_angle), math.sin(self.high_low_angle), 0.0])
        return T

    def gap_at(self, theta):
        """Gap width at angle theta (rad, pipe frame), m."""
        theta = np.asarray(theta, dtype=np.float64)
        if self.gap_variation == 0.0:
            return np.full(theta.shape, self.gap)
        return self.gap + self.gap_variation * np.cos(theta - self.gap_angle)

    def seam_centre(self, theta):
        """The seam centre for a torch at angle theta: the axis point at the mid-gap.

        Returns the pipe-frame point (3,), m: (0, 0, (z_B_end + z_A_end) / 2) = the origin,
        since both pipe ends sit symmetrically at -+ gap(theta) / 2 (see the module
        docstring for why this is "the" seam centre of an imperfect joint).
        """
        if not np.isfinite(theta):
            raise ValueError(f'theta must be a finite angle (rad), got {theta!r}')
        return np.zeros(3)

    def ovality_deviation(self, side, theta_part):
        """Radial deviation of pipe A (-1) / B (+1) from the mean radius at its own angle.

        Returns (h, dh_dtheta) in m and m/rad.
        """
        ang = self.ovality_angle if side < 0 else self.ovality_angle_b
        amp = 0.5 * self.ovality * self.radius
        arg = 2.0 * (np.asarray(theta_part, dtype=np.float64) - ang)
        return amp * np.cos(arg), -2.0 * amp * np.sin(arg)

    def tack_centres(self):
        """Angles of the tack welds, rad (evenly spaced from tack_angle)."""
        return self.tack_angle + 2.0 * np.pi * np.arange(self.tacks) / max(self.tacks, 1)

    def tack_bump(self, theta, z):
        """Height of the tack beads above the reference cylinder and its gradient.

        Returns (h, dh_ds, dh_dz, on_tack): m, -, -, bool; on_tack is True where a bead
        covers the point (h > 0).
        """
        theta = np.asarray(theta, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        h = np.zeros(np.broadcast(theta, z).shape)
        hs, hz = np.zeros_like(h), np.zeros_like(h)
        half_z = 0.5 * (self.gap + self.gap_variation) + self.tack_overlap
        half_s = 0.5 * self.tack_length
        for c in self.tack_centres():
            s = self.radius * (np.mod(theta - c + np.pi, 2.0 * np.pi) - np.pi)
            inside = (np.abs(s) < half_s) & (np.abs(z) < half_z)
            if not inside.any():
                continue
            a = 0.5 * np.pi * s / half_s
            b = 0.5 * np.pi * z / half_z
            ca, cb = np.cos(a), np.cos(b)
            val = self.tack_height * ca * ca * cb * cb
            h = np.where(inside, val, h)
            hs = np.where(inside, -self.tack_height * cb * cb * 2.0 * ca * np.sin(a)
                          * (0.5 * np.pi / half_s), hs)
            hz = np.where(inside, -self.tack_height * ca * ca * 2.0 * cb * np.sin(b)
                          * (0.5 * np.pi / half_z), hz)
        return h, hs, hz, h > 0.0

    def axes(self):
        """The two pipe axes in the pipe frame: ((point_A, dir_A), (point_B, dir_B))."""
        out = []
        for side in (-1, 1):
            T = self.pipe_T_part(side)
            out.append((T[:3, 3].copy(), T[:3, 2].copy()))
        return tuple(out)

    def best_fit_axis(self, half_span):
        """Least-squares line through both axes sampled over +-half_span of the seam.

        Returns (point, direction) in the pipe frame: the point is the line's point
        nearest the origin. Differs from the pipe frame's z axis (the reference, module
        docstring): the kink's V moves it sideways by half_span / 2 * sin(kink / 2), the
        high-low tilts it by 3 high_low / (4 half_span) rad (0.7 deg for 0.5 mm over
        +-30 mm): what a fit of the visible pipe near the seam sees.
        """
        if not half_span > 0:
            raise ValueError(f'half_span must be > 0 m, got {half_span!r}')
        t = np.linspace(0.0, half_span, 201)
        (pa, da), (pb, db) = self.axes()
        pts = np.vstack([pa - np.outer(t, da), pb + np.outer(t, db)])
        c = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - c)
        d = vt[0] * np.sign(vt[0][2])
        return c - (c @ d) * d, d

    # -- albedo ----------------------------------------------------------------------------

    @property
    def uniform_albedo(self):
        """True when the albedo is 1 everywhere."""
        return self.albedo_variation == 0.0 and self.ink_marks == 0

    def _albedo_waves(self):
        if self._albedo_table is None:
            rng = np.random.default_rng(self.albedo_seed + 7919)
            k = rng.standard_normal((_ROUGHNESS_WAVES, 2)) / self.albedo_length
            k[:, 0] = np.round(k[:, 0] * self.radius) / self.radius
            phase = rng.uniform(0.0, 2.0 * np.pi, _ROUGHNESS_WAVES)
            marks = np.column_stack([rng.uniform(-np.pi, np.pi, self.ink_marks),
                                     rng.uniform(-0.06, 0.06, self.ink_marks)])
            self._albedo_table = (k, phase, marks)
        return self._albedo_table

    def _albedo_field(self, theta, z):
        """exp(albedo_variation * f), f tabulated on a 0.5 mm grid, bilinear in between.

        The table covers 0.15 m on each side of the seam; beyond, the field is constant
        along z.
        """
        tab = self._albedo_grid
        step = ALBEDO_STEP
        if tab is None:
            k, phase, _ = self._albedo_waves()
            n_s = int(math.ceil(2.0 * math.pi * self.radius / step))
            z_max = min(0.5 * self.gap + self.length, 0.15)    # constant beyond 0.15 m
            n_z = int(math.ceil(2.0 * z_max / step)) + 2
            s = np.arange(n_s + 1) * (2.0 * math.pi * self.radius / n_s)
            zz = -z_max + np.arange(n_z) * step
            # sum_w cos(ks s + ph + kz z) = C_s C_z^T - S_s S_z^T: two matrix products
            a_s = s[:, None] * k[None, :, 0] + phase[None]          # (n_s + 1, waves)
            a_z = zz[:, None] * k[None, :, 1]                       # (n_z, waves)
            f = np.cos(a_s) @ np.cos(a_z).T - np.sin(a_s) @ np.sin(a_z).T
            f *= math.sqrt(2.0 / _ROUGHNESS_WAVES)
            tab = (np.exp(self.albedo_variation * f), n_s, z_max)
            self._albedo_grid = tab
        grid, n_s, z_max = tab
        u = np.mod(theta, 2.0 * np.pi) * (n_s / (2.0 * np.pi))
        v = np.clip((z + z_max) / step, 0.0, grid.shape[1] - 1.000001)
        i = np.minimum(u.astype(np.int64), n_s - 1)
        j = v.astype(np.int64)
        fu, fv = u - i, v - j
        return (grid[i, j] * (1 - fu) * (1 - fv) + grid[i + 1, j] * fu * (1 - fv)
                + grid[i, j + 1] * (1 - fu) * fv + grid[i + 1, j + 1] * fu * fv)

    def albedo(self, theta, z):
        """Albedo factor at surface points (theta rad, z m, pipe frame), float64."""
        theta = np.asarray(theta, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        out = np.ones(np.broadcast(theta, z).shape)
        if self.uniform_albedo:
            return out
        k, phase, marks = self._albedo_waves()
        if self.albedo_variation > 0.0:
            out *= self._albedo_field(theta, z)
        theta, z = np.broadcast_arrays(theta, z)
        for th0, z0 in marks:
            # a mark is an ellipse 1.5 ink_width long along z: test only the points in
            # its z band (the same formula on fewer points)
            near = np.flatnonzero(np.abs(z - z0) < 1.5 * self.ink_width)
            if near.size == 0:
                continue
            th, zn = theta.reshape(-1)[near], z.reshape(-1)[near]
            ds = self.radius * (np.mod(th - th0 + np.pi, 2.0 * np.pi) - np.pi)
            r2 = (ds / (0.5 * self.ink_width)) ** 2 + ((zn - z0) / (1.5 * self.ink_width)) ** 2
            flat = out.reshape(-1)
            flat[near] = np.where(r2 < 1.0, flat[near] * self.ink_albedo, flat[near])
        return out


def load_scene(path):
    """Load a pipe scene YAML file; ValueError when wrong.

    The keys are those of `PipeScene.to_dict`, at the top level or in a world file's
    `scene` section.
    """
    d = read_yaml(path, 'pipe scene')
    if isinstance(d, dict) and isinstance(d.get('scene'), dict):
        d = d['scene']          # a world file (slvs_sim.world): its scene section
    try:
        return PipeScene.from_dict(d or {})
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{path}: {exc}') from exc
