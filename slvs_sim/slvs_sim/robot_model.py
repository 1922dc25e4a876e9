"""Where a real robot puts its flange when commanded to a pose: a pure error model.

An industrial robot reaches a commanded flange pose w_T_e_cmd with

- a pose-dependent absolute error (kinematic-model and elastic errors, ~0.3 .. 0.5 mm for
  a mid-size ABB arm without absolute-accuracy calibration): a smooth deterministic field of
  the commanded pose, e(p) = a sum of `_WAVES` random plane waves in the flange position
  p (wavelength ~ `absolute_error_length`), scaled to an RMS of `absolute_error` (m, per
  3D position) and `absolute_angle_error` (rad, rotation vector), seeded;
- a repeatability error: a random offset that differs each time the robot settles, here
  an Ornstein-Uhlenbeck process in time (correlation time `repeatability_time`, s), per axis
  standard deviation sigma = repeatability / 3.615 so that ISO 9283's pose repeatability
  RP = mean + 3 sd of the distance to the mean (3.615 sigma for an isotropic 3D Gaussian)
  equals `repeatability`;
- the EGM tracking lag (the reached pose trails the commanded one): modelled by the EGM
  emulator (slvs_sim.egm_controller, its `lag`); `egm_lag` here is the value a world
  gives it.

The robot's controller reports the commanded (model) pose; what the camera sees and where
the torch is are the reached pose `reached(w_T_e_cmd, t)`. Poses are 4 x 4, world frame, m.
"""

from dataclasses import asdict, dataclass
import math

import numpy as np
from scipy.spatial.transform import Rotation

#: plane waves of the absolute-error field
_WAVES = 24
#: RP / sigma of an isotropic 3D Gaussian (mean 1.596 sigma + 3 x sd 0.673 sigma)
RP_PER_SIGMA = 3.615


@dataclass(frozen=True)
class RobotErrors:
    """Error magnitudes of a robot (all 0: the robot reaches exactly what it is told).

    Attributes
    ----------
    repeatability : float
        ISO 9283 pose repeatability RP, m (ABB IRB 1600 / 2600: 0.02 .. 0.05 mm).
    repeatability_time : float
        Correlation time of the repeatability offset, s.
    absolute_error : float
        RMS over the workspace of the pose-dependent position error, m.
    absolute_angle_error : float
        RMS of the pose-dependent orientation error, rad.
    absolute_error_length : float
        Typical distance over which the absolute error changes, m.
    egm_lag : float
        EGM tracking lag, s (the emulator's `lag`; not applied by `RobotModel`).
    seed : int
        Seed of the absolute-error field and the repeatability process.
    """

    repeatability: float = 0.0
    repeatability_time: float = 1.0
    absolute_error: float = 0.0
    absolute_angle_error: float = 0.0
    absolute_error_length: float = 0.5
    egm_lag: float = 0.03
    seed: int = 0

    def __post_init__(self):
        for name in ('repeatability', 'absolute_error', 'absolute_angle_error', 'egm_lag'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f'robot errors: {name} must be a non-negative number, '
                                 f'got {v!r}')
        for name in ('repeatability_time', 'absolute_error_length'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'robot errors: {name} must be a positive number, got {v!r}')
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool):
            raise ValueError(f'robot errors: seed must be an integer, got {self.seed!r}')

    @property
    def exact(self):
        """True when the robot reaches every commanded pose exactly."""
        return self.repeatability == 0 and self.absolute_error == 0 \
            and self.absolute_angle_error == 0

    def to_dict(self):
        return asdict(self)

    @classmethod
    def from_dict(cls, d):
        if not isinstance(d, dict):
            raise ValueError(f'robot errors: expected a mapping, got {d!r}')
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f'robot errors: unknown keys {sorted(unknown)}')
        return cls(**{k: (int(v) if k == 'seed' else float(v)) for k, v in d.items()})


def _check_pose(T, what):
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) \
            or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise ValueError(f'{what} must be a finite 4 x 4 rigid transform')
    return T


class RobotModel:
    """The reached flange pose of a robot with `RobotErrors`.

    Parameters
    ----------
    errors : RobotErrors
    """

    def __init__(self, errors=RobotErrors()):
        if not isinstance(errors, RobotErrors):
            raise TypeError(f'errors must be a RobotErrors, got {type(errors)}')
        self.errors = errors
        rng = np.random.default_rng(errors.seed)
        k_scale = 2.0 * np.pi / errors.absolute_error_length / math.sqrt(3.0)
        self._k = rng.standard_normal((_WAVES, 3)) * k_scale
        self._phase = rng.uniform(0.0, 2.0 * np.pi, (_WAVES, 6))
        # each of the 6 components gets unit mean square: a_i cos(k.p + phase), sum a^2 / 2 = 1
        self._amp = rng.standard_normal((_WAVES, 6))
        self._amp *= math.sqrt(2.0) / np.sqrt((self._amp ** 2).sum(0))
        self._rng = np.random.default_rng(errors.seed + 1)
        self._offset = None
        self._t = None

    def absolute_error(self, w_T_e_cmd):
        """Pose-dependent error: (position error (3,) m, rotation vector (3,) rad)."""
        T = _check_pose(w_T_e_cmd, 'w_T_e_cmd')
        e = self.errors
        arg = self._k @ T[:3, 3]                              # (_WAVES,)
        f = (self._amp * np.cos(arg[:, None] + self._phase)).sum(0)
        # RMS of the 3D vector = absolute_error: each component carries 1 / sqrt(3) of it
        return (f[:3] * (e.absolute_error / math.sqrt(3.0)),
                f[3:] * (e.absolute_angle_error / math.sqrt(3.0)))

    def repeatability_offset(self, t):
        """The repeatability offset (3,) m at time t (s), an Ornstein-Uhlenbeck process."""
        e = self.errors
        sigma = e.repeatability / RP_PER_SIGMA
        if sigma == 0.0:
            return np.zeros(3)
        if self._offset is None:
            self._offset = self._rng.standard_normal(3) * sigma
        elif t > self._t:
            rho = math.exp(-(t - self._t) / e.repeatability_time)
            self._offset = rho * self._offset \
                + math.sqrt(1.0 - rho * rho) * sigma * self._rng.standard_normal(3)
        self._t = t if self._t is None else max(self._t, t)
        return self._offset.copy()

    def reached(self, w_T_e_cmd, t=None):
        """The flange pose reached for a commanded one, (4, 4).

        Parameters
        ----------
        w_T_e_cmd : ndarray (4, 4)
            Commanded (and reported) flange pose, world frame.
        t : float, optional
            Time, s; None leaves out the repeatability offset (the mean reached pose).
        """
        T = _check_pose(w_T_e_cmd, 'w_T_e_cmd')
        if self.errors.exact:
            return T.copy()
        dp, dr = self.absolute_error(T)
        if t is not None:
            dp = dp + self.repeatability_offset(float(t))
        out = T.copy()
        out[:3, :3] = Rotation.from_rotvec(dr).as_matrix() @ T[:3, :3]
        out[:3, 3] = T[:3, 3] + dp
        return out

    def command_for(self, w_T_e_reached, iterations=8):
        """The command whose mean reached pose is `w_T_e_reached` (fixed-point inversion)."""
        target = _check_pose(w_T_e_reached, 'w_T_e_reached')
        cmd = target.copy()
        for _ in range(iterations):
            got = self.reached(cmd)
            cmd[:3, 3] += target[:3, 3] - got[:3, 3]
            dR = target[:3, :3] @ got[:3, :3].T
            cmd[:3, :3] = dR @ cmd[:3, :3]
        return cmd
