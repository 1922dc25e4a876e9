"""The numpy reference backend of `slvs_phase.decode`: float64 sums, exact atan2.

The definitions (the formulas are in `slvs_phase.decode`'s docstring) written as plainly as
numpy allows; the numba kernels (`slvs_phase.decode_kernels`) are tested against it. Both
backends offer the same three operations (`NumpyBackend` documents them): the modulation
of a subsample, a batch decode, and running sums for the streaming decoder. This module
imports only the layout module below it, never its callers.
"""

import numpy as np

from slvs_phase.decode_layout import Reason

_VALID = Reason.VALID
_LOW = Reason.LOW_MODULATION
_ORDER = Reason.ORDER_INCONSISTENT
_SATURATED = Reason.SATURATED


def unwrap_unit(phase, period_px, lo):
    """Projector column of a unit-period wrapped phase (rad), in [lo, lo + period_px)."""
    u = np.asarray(phase) * (period_px / (2.0 * np.pi))
    return u - period_px * np.floor((u - lo) / period_px)


def unwrap_step(up_coarse, phase, period_px):
    """Eq. 5: the column from a coarser estimate (px) and a wrapped phase (rad) of period T.

    Returns
    -------
    up : ndarray
        (k + phase / 2 pi) T with k = round(up_coarse / T - phase / 2 pi), pixels.
    mismatch : ndarray
        |up_coarse - up| / T, fringe periods (the order-consistency measure, <= 0.5).
    """
    t = np.asarray(phase) / (2.0 * np.pi)
    k = np.floor(up_coarse / period_px - t + 0.5)
    up = (k + t) * period_px
    return up, np.abs(up_coarse - up) / period_px


def _counts(reason):
    return np.bincount(reason.ravel(), minlength=len(Reason))


class NumpyBackend:
    """The reference implementation; `slvs_phase.decode.backend('numpy')` hands it out.

    The numba backend (`decode_kernels.NumbaBackend`) has the same methods and results
    (float32 instead of float64 inside, a polynomial atan2: within the tests' tolerances).
    """

    name = 'numpy'

    def subsample_modulation(self, frames, layout, strides, saturation):
        """B' of every group on frames[:, ::sy, ::sx], NaN where saturated in the group, DN.

        Parameters
        ----------
        frames : ndarray, (count, H, W) uint8 / uint16
        layout : PatternLayout
        strides : (int, int)
            Row and column stride (sy, sx).
        saturation : int
            Frames at or above this value are saturated, DN.

        Returns
        -------
        ndarray, (n_groups, ceil(H / sy), ceil(W / sx)) float
        """
        sy, sx = strides
        out = []
        for g in range(layout.n_groups):
            k0, k1 = layout.group_start[g], layout.group_start[g + 1]
            sub = frames[k0:k1, ::sy, ::sx].astype(np.float32)
            s = np.tensordot(layout.sin[k0:k1], sub, axes=1)
            c = np.tensordot(layout.cos[k0:k1], sub, axes=1)
            m = layout.norm[g] * np.hypot(s, c)
            m[(sub >= saturation).any(axis=0)] = np.nan
            out.append(m)
        return np.stack(out)

    def decode_batch(self, frames, layout, tol, saturation, thresholds):
        """Decode a whole sequence.

        Parameters
        ----------
        frames : ndarray, (count, H, W) uint8 / uint16
        layout : PatternLayout
        tol : float
            Order tolerance, fraction of the finer period.
        saturation : int
            Saturation level, DN.
        thresholds : sequence of float
            Effective modulation threshold of every group, DN.

        Returns
        -------
        up : ndarray, (H, W) float32
            Projector column, px; NaN where invalid.
        modulation : ndarray, (H, W) float32
            B' of the last group, DN; NaN where saturated.
        reason : ndarray, (H, W) uint8
        counts : ndarray, (4,) int
            Pixels per `Reason`.
        """
        _, h, w = frames.shape
        reason = np.zeros((h, w), np.uint8)
        up = None
        m = None
        for g in range(layout.n_groups):
            k0, k1 = layout.group_start[g], layout.group_start[g + 1]
            s = np.zeros((h, w))
            c = np.zeros((h, w))
            for k in range(k0, k1):
                f = frames[k].astype(np.float64)
                s += layout.sin[k] * f
                c += layout.cos[k] * f
            phase = np.arctan2(s, c)
            m = layout.norm[g] * np.hypot(s, c)
            reason[(reason == _VALID) & (m < thresholds[g])] = _LOW
            if g == 0:
                up = unwrap_unit(phase, layout.periods[0], layout.lo)
            else:
                up, mismatch = unwrap_step(up, phase, layout.periods[g])
                reason[(reason == _VALID) & ~(mismatch <= tol)] = _ORDER
        if layout.wrap > 0:
            up = up - layout.wrap * np.floor((up - layout.lo) / layout.wrap)
        saturated = (frames >= saturation).any(axis=0)
        reason[saturated] = _SATURATED
        up = up.astype(np.float32)
        up[reason != _VALID] = np.nan
        m = m.astype(np.float32)
        m[saturated] = np.nan
        return up, m, reason, _counts(reason)

    def streaming_sums(self, layout, shape):
        """Running sums of one streaming decoder (`NumpySums`), for frames of `shape`."""
        return NumpySums(layout, shape)


class NumpySums:
    """Running float64 sums of a sequence streamed frame by frame (the reference).

    The protocol, shared with `decode_kernels.NumbaSums`: `add` every frame that is not the
    last of its group, `complete_group` the last one of each group (in order, from frame 0
    on), then `take_outputs` once after the last group. The buffers are kept for the next
    sequence; the outputs are handed over (the next sequence gets new arrays).

    Parameters
    ----------
    layout : PatternLayout
    shape : (int, int)
        Image (H, W), pixels.
    """

    def __init__(self, layout, shape):
        self._layout = layout
        self._shape = tuple(shape)
        self._s = np.empty(self._shape)
        self._c = np.empty(self._shape)
        self._sat_group = np.empty(self._shape, bool)
        self._sat_any = np.empty(self._shape, bool)
        self._up = self._reason = self._mod = self._counts = None

    def add(self, index, frame, saturation):
        """Fold frame `index` (not the last of its group) into the sums of its group."""
        lay = self._layout
        g = int(lay.group_of[index])
        f = frame.astype(np.float64)
        saturated = frame >= saturation
        s, c = lay.sin[index], lay.cos[index]
        if index == lay.group_start[g]:
            np.multiply(f, s, out=self._s)
            np.multiply(f, c, out=self._c)
            self._sat_group[...] = saturated
        else:
            self._s += s * f
            self._c += c * f
            self._sat_group |= saturated
        if index == 0:
            self._sat_any[...] = saturated
        else:
            self._sat_any |= saturated

    def complete_group(self, index, frame, saturation, strides, threshold_of, tol):
        """Fold in the last frame of a group and unwrap the group (outputs after the last).

        Parameters
        ----------
        index : int
            The frame's index (the last of its group).
        frame : ndarray, (H, W) uint8 / uint16
        saturation : int
            Saturation level, DN.
        strides : (int, int)
            The modulation subsample's (sy, sx).
        threshold_of : callable
            From the group's subsample modulation (ndarray float, DN, NaN saturated) to the
            group's threshold, DN.
        tol : float
            Order tolerance, fraction of the finer period.

        Returns
        -------
        float
            The group's threshold, DN.
        """
        self.add(index, frame, saturation)
        lay = self._layout
        g = int(lay.group_of[index])
        if self._up is None:
            self._up = np.empty(self._shape)
            self._reason = np.zeros(self._shape, np.uint8)
            self._mod = np.empty(self._shape, np.float32)
        sub = np.s_[::strides[0], ::strides[1]]
        phase = np.arctan2(self._s, self._c)
        m = lay.norm[g] * np.hypot(self._s, self._c)
        sample = m[sub].copy()
        sample[self._sat_group[sub]] = np.nan
        thr = threshold_of(sample)
        reason = self._reason
        if g == 0:
            reason[...] = _VALID
        reason[(reason == _VALID) & (m < thr)] = _LOW
        if g == 0:
            self._up[...] = unwrap_unit(phase, lay.periods[0], lay.lo)
        else:
            self._up[...], mismatch = unwrap_step(self._up, phase, lay.periods[g])
            reason[(reason == _VALID) & ~(mismatch <= tol)] = _ORDER
        if g == lay.n_groups - 1:
            if lay.wrap > 0:
                self._up -= lay.wrap * np.floor((self._up - lay.lo) / lay.wrap)
            reason[self._sat_any] = _SATURATED
            up = self._up.astype(np.float32)
            up[reason != _VALID] = np.nan
            self._up = up
            self._mod[...] = m
            self._mod[self._sat_any] = np.nan
            self._counts = _counts(reason)
        return thr

    def take_outputs(self):
        """(up float32, modulation float32, reason uint8, counts (4,)) of the sequence.

        The arrays are the caller's now: the next sequence writes into new ones.
        """
        out = (self._up, self._mod, self._reason, self._counts)
        self._up = self._reason = self._mod = self._counts = None
        return out
