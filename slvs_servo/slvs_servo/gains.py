"""Servo gains: a constant and ViSP's adaptive gain behind one interface, lambda(|e|) (1/s).

A gain is a callable taking the error norm |e| (the infinity norm of e = s - s*, in the
mixed units [m, m, m, 1, 1], as ViSP's vpAdaptiveGain does) and returning lambda > 0.
"""

from dataclasses import dataclass
import math


@dataclass(frozen=True)
class ConstantGain:
    """lambda(|e|) = `value` (1/s)."""

    value: float

    def __post_init__(self):
        if not (math.isfinite(self.value) and self.value > 0.0):
            raise ValueError(f'the servo gain must be a positive number (1/s), got {self.value!r}')

    def __call__(self, error_norm):
        return self.value


@dataclass(frozen=True)
class AdaptiveGain:
    """ViSP's adaptive gain: large near convergence, smaller for large errors.

    lambda(|e|) = (l0 - linf) exp(-l0' |e| / (l0 - linf)) + linf

    so lambda(0) = l0, lambda(inf) = linf and d lambda / d|e| at 0 is -l0'.

    Attributes
    ----------
    at_zero : float
        l0, the gain at zero error, 1/s.
    at_infinity : float
        linf, the gain for very large errors, 1/s (0 < linf <= l0).
    slope_at_zero : float
        l0', minus the slope of lambda at zero error, 1/s per unit of |e| (>= 0).
    """

    at_zero: float
    at_infinity: float
    slope_at_zero: float

    def __post_init__(self):
        vals = (self.at_zero, self.at_infinity, self.slope_at_zero)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f'adaptive gain parameters must be finite, got {vals}')
        if not (0.0 < self.at_infinity <= self.at_zero):
            raise ValueError(f'adaptive gain: need 0 < gain at infinity ({self.at_infinity}) '
                             f'<= gain at zero ({self.at_zero}), 1/s')
        if self.slope_at_zero < 0.0:
            raise ValueError(f'adaptive gain: the slope at zero must be >= 0, got '
                             f'{self.slope_at_zero}')

    def __call__(self, error_norm):
        a = self.at_zero - self.at_infinity
        if a <= 0.0:
            return self.at_infinity
        return a * math.exp(-self.slope_at_zero * abs(float(error_norm)) / a) + self.at_infinity


def make_gain(gain=None, at_zero=None, at_infinity=None, slope_at_zero=None):
    """Build a ConstantGain(`gain`), or an AdaptiveGain when its three parameters are given.

    Raises ValueError on invalid or mixed parameters.
    """
    adaptive = (at_zero, at_infinity, slope_at_zero)
    if all(v is None for v in adaptive):
        if gain is None:
            raise ValueError('give either a constant gain or the three adaptive parameters')
        return ConstantGain(float(gain))
    if any(v is None for v in adaptive):
        raise ValueError('an adaptive gain needs at_zero, at_infinity and slope_at_zero')
    return AdaptiveGain(float(at_zero), float(at_infinity), float(slope_at_zero))
