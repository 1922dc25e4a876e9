"""Exposure control from the last sequence's decode statistics, and the HDR exposure plan.

After each sequence the trigger driver knows, over the pixels that saw fringes, how many
saturated and how strong the modulation was. `ExposureController.update` turns that into
the next exposure: down when more than `max_saturated` of the lit pixels saturated, up when
the modulation's high percentile is below `target_modulation_dn`, by at most `max_step`
per sequence, inside [min_exposure, max_exposure]. An exposure that saturated becomes a
ceiling: later steps up go at most to the geometric mean of the current exposure and it
(bisection, so a surface whose highlight saturates before its flanks reach the target does
not make the controller hunt), and the ceiling rises by `CEILING_RELAX` per unsaturated
sequence, so a scene that darkens is followed. With `hdr_exposures` > 1 the plan is a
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
    max_saturated: float = 0.02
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


#: factor by which the saturation ceiling rises per sequence that did not saturate
CEILING_RELAX = 1.1


class ExposureController:
    """Bounded multiplicative exposure control (see the module docstring)."""

    def __init__(self, params=None, exposure=None):
        self.params = params or ExposureParams()
        #: exposure known to saturate, s (inf: none yet)
        self.ceiling = math.inf
        p = self.params
        start = math.sqrt(p.min_exposure * p.max_exposure) if exposure is None else exposure
        self.exposure = self._clip(float(start))

    def _clip(self, e):
        return min(max(e, self.params.min_exposure), self.params.max_exposure)

    def carry_over(self, other):
        """Continue from `other`'s exposure (clipped to these bounds) and saturation ceiling."""
        self.exposure = self._clip(other.exposure)
        self.ceiling = other.ceiling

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
                self.ceiling = old
            elif not math.isfinite(stats.modulation_p90_dn) or stats.modulation_p90_dn <= 0:
                factor, why = p.max_step, 'no valid modulation: brighter'
            else:
                factor = p.target_modulation_dn / stats.modulation_p90_dn
                factor = min(max(factor, 1.0 / p.max_step), p.max_step)
                why = (f'modulation p90 {stats.modulation_p90_dn:.1f} DN, target '
                       f'{p.target_modulation_dn:.1f} DN')
                if factor > 1.0 and old * factor > math.sqrt(old * self.ceiling):
                    factor = math.sqrt(self.ceiling / old)
                    why += f', held below {self.ceiling * 1e3:.3f} ms where it saturated'
                if 0.9 <= factor <= 1.1:        # dead band: no hunting around the target
                    factor = 1.0
                self.ceiling *= CEILING_RELAX
        self.exposure = self._clip(old * factor)
        changed = self.exposure != old
        bound = ''
        if self.exposure in (p.min_exposure, p.max_exposure) and factor != 1.0:
            bound = ' (at its bound)'
        msg = (f'exposure {old * 1e3:.3f} -> {self.exposure * 1e3:.3f} ms{bound}: {why}'
               if changed else f'exposure {old * 1e3:.3f} ms kept: {why}')
        return Adjustment(self.exposure, self.plan(), changed, msg)


#: an unsaturated pixel is lit when its finest-group B' reaches the larger of these two
#: (the decoder's default thresholds, slvs_phase.decode.DecoderParams min_modulation_dn and
#: min_modulation_rel, the latter of the 99th percentile of B')
LIT_MODULATION_DN = 4.0
LIT_MODULATION_REL = 0.05
#: the statistics look at about this many pixels (a regular subsample of larger frames)
STATS_PIXELS = 1 << 17


def _stride(shape, max_pixels):
    h, w = shape
    return max(1, int(math.ceil(math.sqrt(h * w / max_pixels))))


def member_statistics(images, patterns, saturation_dn=None, max_pixels=STATS_PIXELS):
    """Saturation mask and finest-group modulation of one captured sequence (subsampled).

    Parameters
    ----------
    images : sequence of ndarray
        The sequence's frames in projection order, each (H, W) uint8 / uint16.
    patterns : sequence of slvs_phase.patterns.Pattern
        The pattern of each frame (`group`, `phase_shift`).
    saturation_dn : int, optional
        A pixel at or above it in any frame is saturated, DN; None: the dtype's maximum.
    max_pixels : int
        Frames larger than this are read on a regular subsample of about that many pixels.

    Returns
    -------
    saturated : ndarray, (h, w) bool
        Saturated in some frame of the sequence.
    modulation : ndarray, (h, w) float32
        B' = (2 / N) |sum_n I_n exp(-i delta_n)| of the finest (last) group, DN.

    Raises
    ------
    ValueError
        No frames, frames and patterns of different lengths, or frames of unlike shapes.
    """
    images = list(images)
    patterns = list(patterns)
    if not images or len(images) != len(patterns):
        raise ValueError(f'member_statistics needs one pattern per frame, got '
                         f'{len(images)} frames and {len(patterns)} patterns')
    shape = np.shape(images[0])
    if len(shape) != 2 or any(np.shape(im) != shape for im in images):
        raise ValueError('the frames of one sequence must all be 2-D and of one shape')
    s = _stride(shape, max_pixels)
    sat_level = (int(np.iinfo(np.asarray(images[0]).dtype).max) if saturation_dn is None
                 else int(saturation_dn))
    finest = max(p.group for p in patterns)
    saturated = None
    c = sn = None
    n = 0
    for im, p in zip(images, patterns):
        sub = np.asarray(im)[::s, ::s]
        hit = sub >= sat_level
        saturated = hit if saturated is None else (saturated | hit)
        if p.group == finest:
            f = sub.astype(np.float32)
            if c is None:
                c, sn = np.zeros_like(f), np.zeros_like(f)
            c += f * np.float32(math.cos(p.phase_shift))
            sn += f * np.float32(math.sin(p.phase_shift))
            n += 1
    modulation = (2.0 / n) * np.hypot(c, sn)
    return saturated, modulation.astype(np.float32)


def capture_statistics(members, min_modulation_dn=LIT_MODULATION_DN,
                       min_modulation_rel=LIT_MODULATION_REL):
    """The SequenceStats of one capture: one sequence, or the exposures of an HDR bracket.

    For a bracket the numbers describe what fusion (slvs_phase.hdr.fuse) can make of it:
    a pixel is saturated when it saturated in every exposure, and its modulation is the
    highest unsaturated one, so the controller keeps the fused map, not one member, in
    range.

    Parameters
    ----------
    members : sequence of (saturated, modulation)
        `member_statistics` of each exposure, of one shape.
    min_modulation_dn, min_modulation_rel : float
        An unsaturated pixel counts as lit (and valid) when its B' reaches
        max(min_modulation_dn, min_modulation_rel x the 99th percentile of B'), DN.

    Returns
    -------
    SequenceStats
    """
    members = list(members)
    if not members:
        raise ValueError('capture_statistics needs at least one exposure')
    all_saturated = None
    best = None
    for saturated, modulation in members:
        if all_saturated is not None and np.shape(saturated) != np.shape(all_saturated):
            raise ValueError('the exposures of one capture must have one image size')
        mod = np.where(saturated, -np.inf, modulation)
        best = mod if best is None else np.maximum(best, mod)
        all_saturated = saturated if all_saturated is None else (all_saturated & saturated)
    finite = best[np.isfinite(best)]
    ref = float(np.percentile(finite, 99)) if finite.size else 0.0
    valid = best >= max(min_modulation_dn, min_modulation_rel * ref)
    n_sat = int(np.count_nonzero(all_saturated))
    lit = int(np.count_nonzero(valid)) + n_sat
    p90 = float(np.percentile(best[valid], 90)) if valid.any() else math.nan
    return SequenceStats(lit, n_sat, p90)


class ExposurePlanner:
    """What the trigger driver captures per pose and how it learns from it.

    Parameters
    ----------
    params : ExposureParams
    control : bool
        Adjust the exposure after every capture (`ExposureController.update`).
    initial : float
        Starting exposure, s; also the fixed exposure of an HDR bracket without control.
    saturation_dn : int, optional
        Saturation level of the frames, DN; None: their dtype's maximum.

    With control off and one exposure per capture the planner leaves the camera's
    exposure alone (`plan()` is `(None,)`): captures are exactly what they were without it.
    """

    def __init__(self, params, control=False, initial=0.008, saturation_dn=None):
        self.params = params
        self.control = bool(control)
        self.controller = ExposureController(params, initial)
        self.saturation_dn = saturation_dn

    @property
    def active(self):
        """True when the planner sets exposures (control on, or an HDR bracket)."""
        return self.control or self.params.hdr_exposures > 1

    def plan(self):
        """Exposure of every sequence of the next capture, s, ascending; (None,): leave."""
        return self.controller.plan() if self.active else (None,)

    def observe(self, members):
        """Learn from a complete capture; the Adjustment (None when control is off).

        Parameters
        ----------
        members : sequence of (images, patterns)
            Every exposure's frames, (H, W) arrays in projection order, and their patterns.
        """
        if not self.control:
            return None
        stats = capture_statistics(
            member_statistics(images, patterns, self.saturation_dn)
            for images, patterns in members)
        return self.controller.update(stats)
