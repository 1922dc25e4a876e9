"""High-dynamic-range phase maps: the exposures of one pose fused per pixel.

Steel's specular highlight saturates a short exposure's neighbours-to-be-seen and leaves the
rest of the pipe dark in a long one; no single exposure covers the pipe. Each exposure set
is decoded on its own (slvs_phase.decode), then every pixel takes its projector column from
the set where it is valid (unsaturated, above the modulation threshold, order-consistent)
with the highest modulation B', the usual fusion rule of HDR fringe projection: the phase
noise is sigma_n sqrt(2 / N) / B', so the largest unsaturated B' gives the best phase.

Pure numpy; no rclpy.
"""

from dataclasses import dataclass

import numpy as np

from slvs_phase.decode import (
    LOW_MODULATION, ORDER_INCONSISTENT, PhaseResult, SATURATED, VALID)


@dataclass
class FusedPhase:
    """A fused phase map.

    Attributes
    ----------
    up : ndarray, (H, W) float32
        Projector column U_p, projector pixels; NaN where no exposure is valid.
    modulation : ndarray, (H, W) float32
        B' of the chosen exposure, DN of that exposure; NaN where none is valid.
    source : ndarray, (H, W) int8
        Index of the exposure each pixel came from, -1 where none is valid.
    counts : tuple of int
        Pixels taken from each exposure.
    """

    up: np.ndarray
    modulation: np.ndarray
    source: np.ndarray
    counts: tuple

    @property
    def valid(self):
        """(H, W) bool: True where some exposure gave the pixel."""
        return self.source >= 0

    @property
    def n_valid(self):
        """Pixels with a projector column."""
        return int(sum(self.counts))


def fuse(results):
    """Fuse decoded exposures of one pose (list of PhaseResult-like objects).

    Parameters
    ----------
    results : sequence
        Decoded maps of the same pose, each with `up` (H, W) float, `modulation` (H, W)
        and `valid` (H, W) bool; at least one, all of one shape.

    Returns
    -------
    FusedPhase

    Raises
    ------
    ValueError
        No results, or maps of different shapes.
    """
    results = list(results)
    if not results:
        raise ValueError('fuse needs at least one decoded exposure')
    shape = np.shape(results[0].up)
    for k, r in enumerate(results):
        if np.shape(r.up) != shape or np.shape(r.modulation) != shape:
            raise ValueError(f'exposure {k} is {np.shape(r.up)}, exposure 0 is {shape}: '
                             f'the exposures of one pose must have one image size')
    best = np.full(shape, -np.inf, np.float32)
    source = np.full(shape, -1, np.int8)
    for k, r in enumerate(results):
        mod = np.where(r.valid, np.nan_to_num(np.asarray(r.modulation, np.float32),
                                              nan=-np.inf), -np.inf)
        take = mod > best
        best[take] = mod[take]
        source[take] = k
    up = np.full(shape, np.nan, np.float32)
    counts = []
    for k, r in enumerate(results):
        sel = source == k
        up[sel] = np.asarray(r.up, np.float32)[sel]
        counts.append(int(np.count_nonzero(sel)))
    modulation = np.where(source >= 0, best, np.nan).astype(np.float32)
    return FusedPhase(up, modulation, source, tuple(counts))


def fused_result(results, modulation_scales=None):
    """The fused map of decoded exposures as a slvs_phase.decode.PhaseResult.

    `up` is that of `fuse`; `modulation` too, each pixel's B' multiplied by its exposure's
    entry of `modulation_scales` when given (exposure_ref / exposure_k puts every pixel in
    DN of the reference exposure, so the map has no steps where the source changes; the
    choice of the source stays on each exposure's own B'). A pixel no exposure gave keeps a
    reason
    from the exposures: SATURATED when it saturated in all of them, else the reason of the
    longest exposure where it did not saturate (`results` in ascending exposure order).
    `thresholds_dn` are those of the first exposure.

    Parameters
    ----------
    results : sequence of slvs_phase.decode.PhaseResult
        Decoded maps of one pose, ascending exposure.
    modulation_scales : sequence of float, optional
        One finite factor > 0 per result.

    Returns
    -------
    (PhaseResult, FusedPhase)
    """
    results = list(results)
    fused = fuse(results)
    modulation = fused.modulation
    if modulation_scales is not None:
        scales = [float(k) for k in modulation_scales]
        if len(scales) != len(results) or not all(np.isfinite(scales)) or \
                min(scales) <= 0:
            raise ValueError(f'modulation_scales needs one finite factor > 0 per exposure '
                             f'({len(results)}), got {modulation_scales!r}')
        lut = np.asarray(scales + [np.nan], np.float32)   # source -1 -> NaN
        modulation = (fused.modulation * lut[fused.source]).astype(np.float32)
    reason = np.full(fused.up.shape, SATURATED, np.uint8)
    for r in results:
        rr = np.asarray(r.reason)
        np.copyto(reason, rr, where=rr != SATURATED)
    reason[fused.valid] = VALID
    counts = np.bincount(reason.ravel(), minlength=max(map(int, (
        VALID, LOW_MODULATION, ORDER_INCONSISTENT, SATURATED))) + 1)
    result = PhaseResult(up=fused.up, modulation=modulation, reason=reason,
                         n_valid=int(counts[VALID]),
                         n_low_modulation=int(counts[LOW_MODULATION]),
                         n_order_inconsistent=int(counts[ORDER_INCONSISTENT]),
                         n_saturated=int(counts[SATURATED]),
                         thresholds_dn=tuple(getattr(results[0], 'thresholds_dn', ())))
    return result, fused
