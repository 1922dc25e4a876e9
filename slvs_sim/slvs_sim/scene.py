"""The simulated scene: two coaxial pipes meeting at a butt joint with an I-groove gap.

Pipe frame (docs/CONVENTIONS.md): origin on the pipe axis at the seam centre (the middle
of the gap), z along the axis. The outer surface is the cylinder x^2 + y^2 = radius^2 for
gap / 2 <= |z| <= gap / 2 + length; the groove (|z| < gap / 2), the pipe interior seen
through it or through an open end, and everything behind the pipes return no light.

Optional roughness is a smooth random radial deviation h(s, z) of the outer surface
(s = radius * theta the arc length, theta = atan2(y, x)), a sum of random plane waves with a
Gaussian spectrum: RMS `roughness` (m) and correlation length `roughness_length` (m). It
moves the surface points (and so the true projector column) and tilts the normals.
"""

from dataclasses import dataclass, field
import math

import numpy as np
from slvs_phase.calibration import pose_from_dict, pose_to_dict
from slvs_phase.parameters import param
import yaml

#: number of plane waves of the roughness field
_ROUGHNESS_WAVES = 48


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
        T = np.asarray(self.w_T_pipe, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) \
                or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) \
                or not np.allclose(T[3], (0, 0, 0, 1)):
            raise ValueError('pipe scene: w_T_pipe must be a 4 x 4 rigid transform')
        self.w_T_pipe = T
        self._waves = None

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
        return {'radius': float(self.radius), 'gap': float(self.gap),
                'length': float(self.length), 'roughness': float(self.roughness),
                'roughness_length': float(self.roughness_length),
                'roughness_seed': int(self.roughness_seed),
                'w_T_pipe': pose_to_dict(self.w_T_pipe)}

    @classmethod
    def from_dict(cls, d):
        """A scene from a mapping with the attribute names (all optional)."""
        if not isinstance(d, dict):
            raise ValueError(f'pipe scene: expected a mapping, got {d!r}')
        unknown = set(d) - {'radius', 'gap', 'length', 'roughness', 'roughness_length',
                            'roughness_seed', 'w_T_pipe'}
        if unknown:
            raise ValueError(f'pipe scene: unknown keys {sorted(unknown)}')
        kw = {k: float(v) for k, v in d.items()
              if k not in ('w_T_pipe', 'roughness_seed')}
        if 'roughness_seed' in d:
            kw['roughness_seed'] = int(d['roughness_seed'])
        if 'w_T_pipe' in d:
            kw['w_T_pipe'] = pose_from_dict(d['w_T_pipe'], 'w_T_pipe')
        return cls(**kw)


def load_scene(path):
    """Load a pipe scene YAML file (keys of `PipeScene.to_dict`); ValueError when wrong."""
    try:
        with open(path) as f:
            d = yaml.safe_load(f)
    except OSError as exc:
        raise ValueError(f'cannot read pipe scene {path}: {exc}') from exc
    except yaml.YAMLError as exc:
        raise ValueError(f'pipe scene {path} is not valid YAML: {exc}') from exc
    try:
        return PipeScene.from_dict(d or {})
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{path}: {exc}') from exc
