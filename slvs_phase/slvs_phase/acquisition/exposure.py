"""Exposure control from the last sequence's decode statistics, and the HDR exposure plan.

After each sequence the trigger driver knows, over the pixels that saw fringes, how many
saturated and how strong the modulation was. `ExposureController.update` turns that into
the next exposure: down when more than `max_saturated` of the lit pixels saturated, up when
the modulation's high percentile is below `target_modulation_dn`, by at most `max_step`
per sequence, inside [min_exposure, max_exposure]. With `hdr_exposures` > 1 the plan is a
bracket of exposures `hdr_ratio` apart around the controlled one (each decoded on its own
and fused by slvs_phase.hdr.fuse), for steel whose highlight and flanks no one exposure
covers. Exposure is a time in seconds (the camera's ExposureTime, or the projector's
pattern period in its pattern mode); a projector-intensity actuator can use the factor.

Pure: no rclpy, no device access; the node applies and logs `Adjustment.message`.
"""

from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class ExposureParams:
    """Bounds and targets of the exposure control (SI units; DN of the camera frames).

    Attributes
    ----------
    min_exposure, max_exposure : float
        Exposure range, s (0 < min <= max).
    target_modulation_dn : float
        Wanted 90th percentile of the valid pixels' modulation B', DN.
    max_saturated : float
        Largest tolerated fraction of lit pixels that saturate, in [0, 1).
    max_step : float
        Largest factor of change per sequence (> 1).
    hdr_exposures : int
        Exposures per pose: 1 (no HDR), 2 or 3.
    hdr_ratio : float
        Factor between neighbouring exposures of the HDR bracket (> 1).
    """

    min_exposure: float = 20e-6
    max_exposure: float = 0.1
    target_modulation_dn: float = 60.0
    max_saturated: float = 0.002
    max_step: float = 4.0
    hdr_exposures: int = 1
    hdr_ratio: float = 4.0

    def __post_init__(self):
        if not (math.isfinite(self.min_exposure) and 0 < self.min_exposure
                <= self.max_exposure < math.inf):
            raise ValueError(f'exposure range must be 0 < min_exposure <= max_exposure, '
                             f'got {self.min_exposure!r}, {self.max_exposure!r} s')
        if not (math.isfinite(self.target_modulation_dn) and self.target_modulation_dn > 0):
            raise ValueError(f'target_modulation_dn must be > 0 DN, '
                             f'got {self.target_modulation_dn!r}')
        if not (0.0 <= self.max_saturated < 1.0):
            raise ValueError(f'max_saturated must be in [0, 1), got {self.max_saturated!r}')
        if not (math.isfinite(self.max_step) and self.max_step > 1.0):
            raise ValueError(f'max_step must be a factor > 1, got {self.max_step!r}')
        if self.hdr_exposures not in (1, 2, 3):
            raise ValueError(f'hdr_exposures must be 1, 2 or 3, got {self.hdr_exposures!r}')
        if not (math.isfinite(self.hdr_ratio) and self.hdr_ratio > 1.0):
            raise ValueError(f'hdr_ratio must be a factor > 1, got {self.hdr_ratio!r}')


@dataclass(frozen=True)
class SequenceStats:
    """What one decoded sequence says about its exposure.

    Attributes
    ----------
    lit : int
        Pixels that saw fringes (valid + saturated + order-inconsistent).
    saturated : int
        Pixels saturated in some frame.
    modulation_p90_dn : float
        90th percentile of B' over the valid pixels, DN (NaN when none is valid).
    """

    lit: int
    saturated: int
    modulation_p90_dn: float

    @classmethod
    def from_result(cls, result):
        """Statistics of a decoded map (slvs_phase.decode.PhaseResult)."""
        valid = np.asarray(result.valid)
        mod = np.asarray(result.modulation)[valid]
        p90 = float(np.percentile(mod, 90)) if mod.size else math.nan
        lit = int(result.n_valid + result.n_saturated + result.n_order_inconsistent)
        return cls(lit, int(result.n_saturated), p90)


@dataclass(frozen=True)
class Adjustment:
    """The controller's answer: the next exposure plan and why."""

    exposure: float            # s, the controlled (middle) exposure
    plan: tuple                # s, every exposure to capture per pose, ascending
    changed: bool
    message: str


class ExposureController:
    """Bounded multiplicative exposure control (see the module docstring)."""

    def __init__(self, params=None, exposure=None):
        self.params = params or ExposureParams()
        p = self.params
        start = math.sqrt(p.min_exposure * p.max_exposure) if exposure is None else exposure
        self.exposure = self._clip(float(start))

    def _clip(self, e):
        return min(max(e, self.params.min_exposure), self.params.max_exposure)

    def plan(self):
        """Exposures per pose, s, ascending (one, or the HDR bracket clipped to the range)."""
        p = self.params
        k = (p.hdr_exposures - 1) / 2.0
        out = sorted({self._clip(self.exposure * p.hdr_ratio ** (i - k))
                      for i in range(p.hdr_exposures)})
        return tuple(out)

    def update(self, stats):
        """Next exposure from the last sequence's SequenceStats."""
        p = self.params
        old = self.exposure
        if stats.lit <= 0:
            factor, why = p.max_step, 'no lit pixels: brighter'
        else:
            sat = stats.saturated / stats.lit
            if sat > p.max_saturated:
                # saturated pixels grow fast with exposure: back off by the excess
                factor = max(1.0 / p.max_step, min(0.8, p.max_saturated / sat) ** 0.5)
                why = (f'{100 * sat:.2f} % of lit pixels saturated '
                       f'(> {100 * p.max_saturated:.2f} %)')
            elif not math.isfinite(stats.modulation_p90_dn) or stats.modulation_p90_dn <= 0:
                factor, why = p.max_step, 'no valid modulation: brighter'
            else:
                factor = p.target_modulation_dn / stats.modulation_p90_dn
                factor = min(max(factor, 1.0 / p.max_step), p.max_step)
                why = (f'modulation p90 {stats.modulation_p90_dn:.1f} DN, target '
                       f'{p.target_modulation_dn:.1f} DN')
                if 0.9 <= factor <= 1.1:        # dead band: no hunting around the target
                    factor = 1.0
        self.exposure = self._clip(old * factor)
        changed = self.exposure != old
        bound = ''
        if self.exposure in (p.min_exposure, p.max_exposure) and factor != 1.0:
            bound = ' (at its bound)'
        msg = (f'exposure {old * 1e3:.3f} -> {self.exposure * 1e3:.3f} ms{bound}: {why}'
               if changed else f'exposure {old * 1e3:.3f} ms kept: {why}')
        return Adjustment(self.exposure, self.plan(), changed, msg)
