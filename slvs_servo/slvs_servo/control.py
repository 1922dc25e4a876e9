"""The image-based servo law v_c = -lambda L_hat^+ (s - s*) and the per-goal servo loop.

Twists are (6,) float64 arrays [v_x, v_y, v_z, omega_x, omega_y, omega_z] (m/s, rad/s): the
camera velocity in the camera optical frame (what goes on `cmd_vel`). Features and errors
are as in `slvs_phase.features`.

Layers (as in ViSP, without its getters-after-compute state):
- `ControlLaw`: one evaluation of the law, with saturation and an acceleration limit;
  returns a `ControlOutput`.
- `StopCriteria` + `ServoSession`: the loop of one goal, fed with one feature set per
  iteration; each call returns a `ServoStep` (the twist to command, the state, the reason).
  The session never returns a non-zero twist for invalid features.
"""

from dataclasses import dataclass, field
import enum
import math
from typing import Callable, Optional

import numpy as np
from slvs_phase import features as F
from slvs_phase.parameters import check_fields, param

from slvs_servo.gains import AdaptiveGain, ConstantGain
from slvs_servo.interaction import (DegenerateFeaturesError, interaction_matrix,
                                    MAX_CONDITION, MIN_AXIS_COS_Y, MIN_SEAM_DEPTH,
                                    pseudo_inverse)

#: Welding-friendly speed limits: 20 mm/s and 5 deg/s.
DEFAULT_MAX_LINEAR_SPEED = 0.020
DEFAULT_MAX_ANGULAR_SPEED = math.radians(5.0)
#: The paper's convergence test: 0.01 mm on positions, 0.01 deg on the axis direction.
DEFAULT_POSITION_TOLERANCE = 1e-5
DEFAULT_ANGLE_TOLERANCE = math.radians(0.01)


class InteractionChoice(enum.Enum):
    """Where the interaction matrix of v_c = -lambda L_hat^+ (s - s*) is evaluated.

    CURRENT:       L_hat = L(s), re-evaluated at every iteration (Gauss-Newton-like).
    DESIRED:       L_hat = L(s*), constant over the goal.
    MEAN:          L_hat = (L(s) + L(s*)) / 2, the mean of the two matrices (ViSP's MEAN,
                   Malis' choice).
    MEAN_FEATURES: L_hat = L((s + s*) / 2), the matrix at the mean of the features.
    """

    CURRENT = 'current'
    DESIRED = 'desired'
    MEAN = 'mean'
    MEAN_FEATURES = 'mean_features'

    @classmethod
    def parse(cls, value):
        """An InteractionChoice from itself or its (case-insensitive) value string."""
        if isinstance(value, cls):
            return value
        try:
            return cls(str(value).strip().lower())
        except ValueError:
            raise ValueError(f'interaction matrix choice must be one of '
                             f'{[c.value for c in cls]}, got {value!r}') from None


def as_twist(twist, what='twist'):
    """`twist` as a finite (6,) float64 array; ValueError otherwise."""
    t = np.asarray(twist, dtype=np.float64)
    if t.shape != (6,) or not np.all(np.isfinite(t)):
        raise ValueError(f'{what}: expected 6 finite numbers [v (m/s), omega (rad/s)], got '
                         f'{np.asarray(twist).tolist()!r}')
    return t


def saturate_twist(twist, max_linear_speed, max_angular_speed):
    """Scale the whole twist so |v| <= max_linear_speed and |omega| <= max_angular_speed.

    One common factor keeps the direction of the 6-vector (the servo path stays the one
    the law asked for, only slower).

    Parameters
    ----------
    twist : (6,) array_like
        [v (m/s), omega (rad/s)].
    max_linear_speed, max_angular_speed : float
        Limits on the norms, m/s and rad/s (> 0; math.inf for none).

    Returns
    -------
    (ndarray (6,), float)
        The saturated twist and the scale factor applied (1.0 when not saturated).
    """
    t = as_twist(twist)
    if not (max_linear_speed > 0.0 and max_angular_speed > 0.0):
        raise ValueError(f'speed limits must be positive, got {max_linear_speed} m/s and '
                         f'{max_angular_speed} rad/s')
    scale = 1.0
    nv = float(np.linalg.norm(t[:3]))
    nw = float(np.linalg.norm(t[3:]))
    if nv > max_linear_speed:
        scale = max_linear_speed / nv
    if nw > max_angular_speed:
        scale = min(scale, max_angular_speed / nw)
    return t * scale, scale


def limit_acceleration(twist, previous, dt, max_linear_acceleration, max_angular_acceleration):
    """Limit the change from `previous` to `twist` over `dt` seconds.

    The change is scaled by one factor so |dv| <= a_lin dt and |d omega| <= a_ang dt. The
    result lies on the segment from `previous` to `twist`, so if both respect the speed
    limits, so does the result.

    Returns
    -------
    (ndarray (6,), bool)
        The limited twist, and whether the limit was active.
    """
    t = as_twist(twist)
    p = as_twist(previous, 'previous twist')
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError(f'the time step for the acceleration limit must be positive, got {dt}')
    d = t - p
    scale = 1.0
    nv = float(np.linalg.norm(d[:3]))
    nw = float(np.linalg.norm(d[3:]))
    if nv > max_linear_acceleration * dt:
        scale = max_linear_acceleration * dt / nv
    if nw > max_angular_acceleration * dt:
        scale = min(scale, max_angular_acceleration * dt / nw)
    if scale >= 1.0:
        return t, False
    return p + scale * d, True


@dataclass(frozen=True)
class ControlOutput:
    """One evaluation of the control law.

    Attributes
    ----------
    twist : (6,) ndarray
        The command after saturation and acceleration limit, m/s and rad/s.
    raw_twist : (6,) ndarray
        -lambda L_hat^+ e before any limit.
    error : (5,) ndarray
        e = s - s*.
    gain : float
        lambda used, 1/s.
    L_hat : (5, 6) ndarray
        The interaction matrix used.
    saturation : float
        Scale applied by the speed limits (1.0: none).
    acceleration_limited : bool
    """

    twist: np.ndarray
    raw_twist: np.ndarray
    error: np.ndarray
    gain: float
    L_hat: np.ndarray
    saturation: float
    acceleration_limited: bool


@dataclass(frozen=True)
class ControlLaw:
    """v_c = -lambda(|e|) L_hat^+ (s - s*), then speed saturation, then acceleration limit.

    Attributes
    ----------
    interaction : InteractionChoice
        Where L_hat is evaluated (see the enum's formulas).
    gain : callable
        lambda(|e|_inf) in 1/s: ConstantGain or AdaptiveGain.
    max_linear_speed, max_angular_speed : float
        |v| and |omega| limits, m/s and rad/s (math.inf: none). Default 20 mm/s, 5 deg/s.
    max_linear_acceleration, max_angular_acceleration : float
        Limits on the change between successive commands, m/s^2 and rad/s^2 (math.inf:
        none).
    min_axis_cos_y, min_seam_depth, max_condition : float
        Degeneracy guards (see `slvs_servo.interaction`).
    """

    interaction: InteractionChoice = InteractionChoice.CURRENT
    gain: Callable[[float], float] = field(default_factory=lambda: ConstantGain(0.5))
    max_linear_speed: float = DEFAULT_MAX_LINEAR_SPEED
    max_angular_speed: float = DEFAULT_MAX_ANGULAR_SPEED
    max_linear_acceleration: float = math.inf
    max_angular_acceleration: float = math.inf
    min_axis_cos_y: float = MIN_AXIS_COS_Y
    min_seam_depth: float = MIN_SEAM_DEPTH
    max_condition: float = MAX_CONDITION

    def __post_init__(self):
        object.__setattr__(self, 'interaction', InteractionChoice.parse(self.interaction))
        if not callable(self.gain):
            raise TypeError(f'the gain must be callable lambda(|e|), got {self.gain!r}')
        for name in ('max_linear_speed', 'max_angular_speed', 'max_linear_acceleration',
                     'max_angular_acceleration'):
            v = getattr(self, name)
            if not (v > 0.0):
                raise ValueError(f'{name} must be positive (math.inf for no limit), got {v!r}')

    def interaction_for(self, s, s_star):
        """L_hat (5, 6) for the configured choice; raises DegenerateFeaturesError."""
        guards = (self.min_axis_cos_y, self.min_seam_depth)
        c = self.interaction
        if c is InteractionChoice.CURRENT:
            return interaction_matrix(s, *guards)
        if c is InteractionChoice.DESIRED:
            return interaction_matrix(s_star, *guards)
        if c is InteractionChoice.MEAN:
            return 0.5 * (interaction_matrix(s, *guards) + interaction_matrix(s_star, *guards))
        return interaction_matrix(0.5 * (np.asarray(s) + np.asarray(s_star)), *guards)

    def compute(self, s, s_star, previous=None, dt=None):
        """Evaluate the law.

        Parameters
        ----------
        s, s_star : (5,) array_like
            Current and desired features.
        previous : (6,) array_like, optional
            The previous command, for the acceleration limit (None: no limit).
        dt : float, optional
            Time since the previous command, s (None: no acceleration limit).

        Returns
        -------
        ControlOutput

        Raises
        ------
        ValueError
            On non-finite features; DegenerateFeaturesError (a ValueError) on degenerate
            configurations or a rank-deficient L_hat.
        """
        e = F.feature_error(s, s_star)
        L_hat = self.interaction_for(s, s_star)
        lam = float(self.gain(float(np.max(np.abs(e)))))
        if not (math.isfinite(lam) and lam > 0.0):
            raise ValueError(f'the gain returned {lam!r}; it must be a positive number (1/s)')
        raw = -lam * (pseudo_inverse(L_hat, self.max_condition) @ e)
        twist, scale = saturate_twist(raw, self.max_linear_speed, self.max_angular_speed)
        limited = False
        if previous is not None and dt is not None and (
                math.isfinite(self.max_linear_acceleration)
                or math.isfinite(self.max_angular_acceleration)):
            twist, limited = limit_acceleration(twist, previous, dt,
                                                self.max_linear_acceleration,
                                                self.max_angular_acceleration)
        return ControlOutput(twist, raw, e, lam, L_hat, scale, limited)


@dataclass(frozen=True)
class ServoLawParams:
    """The servo_controller's law parameters, from which `law()` builds the ControlLaw.

    Defaults are the node's (they differ from ControlLaw's: the MEAN interaction matrix
    and finite acceleration limits). 0 for an acceleration limit means none.
    """

    interaction: str = param(
        'mean', 'where L is evaluated: current (L(s)), desired (L(s*)), mean ((L(s) + L(s*)) '
        '/ 2) or mean_features (L((s + s*) / 2))',
        choices=tuple(c.value for c in InteractionChoice))
    gain: float = param(0.5, 'constant gain lambda (used when adaptive_gain is false)', '1/s',
                        lo=1e-3, hi=100.0)
    adaptive_gain: bool = param(
        False, "ViSP's adaptive gain (l0 - linf) exp(-l0' |e| / (l0 - linf)) + linf instead "
        'of the constant gain')
    gain_at_zero: float = param(1.0, 'adaptive gain l0 at zero error', '1/s', lo=1e-3,
                                hi=100.0)
    gain_at_infinity: float = param(0.3, 'adaptive gain linf for large errors (<= '
                                    'gain_at_zero)', '1/s', lo=1e-3, hi=100.0)
    gain_slope_at_zero: float = param(5.0, "adaptive gain l0', minus its slope at zero error",
                                      lo=0.0, hi=1e4)
    max_linear_speed: float = param(DEFAULT_MAX_LINEAR_SPEED,
                                    '|v| limit (the whole twist is scaled)', 'm/s', lo=1e-5,
                                    hi=1.0)
    max_angular_speed: float = param(DEFAULT_MAX_ANGULAR_SPEED,
                                     '|omega| limit (the whole twist is scaled)', 'rad/s',
                                     lo=1e-5, hi=math.pi)
    max_linear_acceleration: float = param(
        0.1, 'limit on the change of v between commands (0: none)', 'm/s^2', lo=0.0,
        hi=100.0)
    max_angular_acceleration: float = param(
        0.5, 'limit on the change of omega between commands (0: none)', 'rad/s^2', lo=0.0,
        hi=100.0)

    def __post_init__(self):
        check_fields(self)
        if self.gain_at_infinity > self.gain_at_zero:
            raise ValueError(f'gain_at_infinity ({self.gain_at_infinity}) must not exceed '
                             f'gain_at_zero ({self.gain_at_zero})')

    def law(self):
        """The ControlLaw of these parameters."""
        if self.adaptive_gain:
            gain = AdaptiveGain(self.gain_at_zero, self.gain_at_infinity,
                                self.gain_slope_at_zero)
        else:
            gain = ConstantGain(self.gain)
        return ControlLaw(InteractionChoice.parse(self.interaction), gain,
                          self.max_linear_speed, self.max_angular_speed,
                          self.max_linear_acceleration or math.inf,
                          self.max_angular_acceleration or math.inf)


@dataclass(frozen=True)
class StopCriteria:
    """When a goal ends.

    Attributes
    ----------
    position_tolerance : float
        Converged when max(|e_x|, |e_y|, |e_z|) < this, m (default 0.01 mm) ...
    angle_tolerance : float
        ... and the angle between the current and desired axis < this, rad (0.01 deg).
    max_iterations : int
        Abort after this many commanded moves without convergence.
    divergence_iterations : int
        Abort when the normalised error (see `normalised_error`) grew on this many
        consecutive iterations and ...
    divergence_ratio : float
        ... exceeds this factor times the smallest normalised error of the goal.
    max_lost : int
        Abort after this many consecutive invalid feature sets.
    """

    position_tolerance: float = param(
        DEFAULT_POSITION_TOLERANCE, 'converged when max(|e_x|, |e_y|, |e_z|) is below (goal '
        'may override)', 'm', lo=1e-9, hi=0.1)
    angle_tolerance: float = param(
        DEFAULT_ANGLE_TOLERANCE, 'converged when the axis direction error is below (goal may '
        'override)', 'rad', lo=1e-9, hi=0.5)
    max_iterations: int = param(200, 'abort after this many moves (goal may override)', lo=1,
                                hi=1000000)
    divergence_iterations: int = param(
        5, 'abort when the error grew on this many consecutive iterations ...', lo=1,
        hi=1000)
    divergence_ratio: float = param(1.5, '... and exceeds this factor times its minimum',
                                    lo=1.0, hi=1e6)
    max_lost: int = param(3, 'abort after this many consecutive invalid, stale or missing '
                          'feature sets', lo=1, hi=1000, name='max_lost_features')

    def __post_init__(self):
        if not (self.position_tolerance > 0.0 and self.angle_tolerance > 0.0):
            raise ValueError(f'tolerances must be positive, got {self.position_tolerance} m '
                             f'and {self.angle_tolerance} rad')
        for name in ('max_iterations', 'divergence_iterations', 'max_lost'):
            if int(getattr(self, name)) < 1:
                raise ValueError(f'{name} must be at least 1, got {getattr(self, name)!r}')
        if not (self.divergence_ratio >= 1.0):
            raise ValueError(f'divergence_ratio must be >= 1, got {self.divergence_ratio!r}')

    def normalised_error(self, s, s_star):
        """Return max(position error / tolerance, angle error / tolerance).

        Below 1 is converged; one number to watch for divergence across mixed units.
        """
        return max(F.position_error(s, s_star) / self.position_tolerance,
                   F.angle_error(s, s_star) / self.angle_tolerance)

    def converged(self, s, s_star):
        return (F.position_error(s, s_star) < self.position_tolerance
                and F.angle_error(s, s_star) < self.angle_tolerance)


class SessionState(enum.Enum):
    """State of a ServoSession after a step (mirrors slvs_msgs/ServoStatus)."""

    WAITING = 'waiting'      # no valid features yet, or the last set was invalid
    MOVING = 'moving'        # a twist was commanded
    CONVERGED = 'converged'  # within tolerance; zero twist
    ABORTED = 'aborted'      # stopped with a reason; zero twist


@dataclass(frozen=True)
class ServoStep:
    """The outcome of one ServoSession.update.

    Attributes
    ----------
    twist : (6,) ndarray
        What to command now (zero unless `state` is MOVING).
    state : SessionState
    iteration : int
        Moves commanded so far in this goal (this one included).
    error : (5,) ndarray or None
        s - s* of the last valid features (None before any).
    position_error, angle_error : float
        m and rad (nan before any valid features).
    reason : str
        Why the session aborted or waits; empty otherwise.
    output : ControlOutput or None
        The law's evaluation when a twist was computed.
    """

    twist: np.ndarray
    state: SessionState
    iteration: int
    error: Optional[np.ndarray]
    position_error: float
    angle_error: float
    reason: str = ''
    output: Optional[ControlOutput] = None

    @property
    def done(self):
        return self.state in (SessionState.CONVERGED, SessionState.ABORTED)


class ServoSession:
    """The servo loop of one goal: feed one feature set per iteration, command the result.

    Parameters
    ----------
    s_star : (5,) array_like
        Desired features.
    law : ControlLaw
    criteria : StopCriteria
    """

    def __init__(self, s_star, law=None, criteria=None):
        self.law = law if law is not None else ControlLaw()
        self.criteria = criteria if criteria is not None else StopCriteria()
        self.s_star = F.as_features(s_star, 'desired features')
        self.iteration = 0
        self.history = []          # normalised error of every valid feature set
        self._lost = 0
        self._growing = 0
        self._last_twist = np.zeros(6)
        self._last = None

    @property
    def last(self):
        """The last ServoStep (None before the first update)."""
        return self._last

    def abort(self, reason):
        """End the goal from outside (cancel, timeout): returns an ABORTED step, zero twist."""
        self._last = self._step(SessionState.ABORTED, reason)
        return self._last

    def update(self, s, valid=True, reason='', dt=None):
        """One iteration.

        Parameters
        ----------
        s : (5,) array_like or None
            Measured features; None or non-finite values count as invalid.
        valid : bool
            The measurement's validity flag; False never moves.
        reason : str
            Why the measurement is invalid (for the abort message).
        dt : float, optional
            Time since the previous command, s, for the acceleration limit.

        Returns
        -------
        ServoStep
        """
        if self._last is not None and self._last.done:
            return self._last
        s_arr = None
        if valid and s is not None:
            try:
                s_arr = F.as_features(s, 'measured features')
            except (TypeError, ValueError) as exc:
                reason = str(exc)
        if s_arr is None:
            return self._lost_step(reason or 'features flagged invalid')
        self._lost = 0
        crit = self.criteria
        err = crit.normalised_error(s_arr, self.s_star)
        best = min(self.history) if self.history else math.inf
        self._growing = self._growing + 1 if self.history and err > self.history[-1] else 0
        self.history.append(err)
        e = s_arr - self.s_star
        pe, ae = F.position_error(s_arr, self.s_star), F.angle_error(s_arr, self.s_star)
        if crit.converged(s_arr, self.s_star):
            return self._finish(SessionState.CONVERGED, '', e, pe, ae)
        if self.iteration >= crit.max_iterations:
            return self._finish(SessionState.ABORTED,
                                f'not converged after {self.iteration} iterations '
                                f'(position error {pe * 1e3:.4f} mm, angle error '
                                f'{math.degrees(ae):.4f} deg)', e, pe, ae)
        if self._growing >= crit.divergence_iterations and err > crit.divergence_ratio * best:
            return self._finish(SessionState.ABORTED,
                                f'diverging: the error grew on {self._growing} consecutive '
                                f'iterations to {err / best:.2f} times its minimum', e, pe, ae)
        try:
            out = self.law.compute(s_arr, self.s_star, self._last_twist, dt)
        except DegenerateFeaturesError as exc:
            return self._finish(SessionState.ABORTED, f'degenerate configuration: {exc}',
                                e, pe, ae)
        self.iteration += 1
        self._last_twist = out.twist
        self._last = ServoStep(out.twist, SessionState.MOVING, self.iteration, e, pe, ae,
                               '', out)
        return self._last

    def _lost_step(self, reason):
        self._lost += 1
        self._last_twist = np.zeros(6)
        if self._lost >= self.criteria.max_lost:
            self._last = self._step(SessionState.ABORTED,
                                    f'features lost ({self._lost} invalid feature sets in a '
                                    f'row; last: {reason})')
        else:
            self._last = self._step(SessionState.WAITING, reason)
        return self._last

    def _finish(self, state, reason, e, pe, ae):
        self._last_twist = np.zeros(6)
        self._last = ServoStep(np.zeros(6), state, self.iteration, e, pe, ae, reason)
        return self._last

    def _step(self, state, reason):
        prev = self._last
        if prev is not None:
            return ServoStep(np.zeros(6), state, self.iteration, prev.error,
                             prev.position_error, prev.angle_error, reason)
        return ServoStep(np.zeros(6), state, self.iteration, None, math.nan, math.nan, reason)
