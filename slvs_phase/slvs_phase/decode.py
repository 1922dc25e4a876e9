"""Phase decoding: wrapped phase, modulation and temporal unwrapping to the projector column.

For a group of N frames I_n = A + B cos(theta - 2 pi n / N) (see `slvs_phase.patterns`)
the sums S = sum I_n sin(2 pi n / N) and C = sum I_n cos(2 pi n / N) give the wrapped
phase theta = atan2(S, C) and the modulation B' = (2 / N) sqrt(S^2 + C^2) (DN of the input
frames). Group 0 has the unit period: its phase maps to the projector column U directly.
Each later group g of period T_g is unwrapped by the previous estimate U' (paper Eq. 5,
written with a rounding instead of its ceiling and -0.5):

    k = round(U' / T_g - theta_g / 2 pi),    U = (k + theta_g / 2 pi) T_g

and the pixel is marked order-inconsistent when |U' - U| > order_tolerance T_g, i.e. when
the coarser estimate disagrees with the finer fringe order it picked.

Arrays: frames (count, H, W) uint8 / uint16 in the pattern set's order (group by group,
step by step); maps (H, W) float32, U_p in projector pixels (pixel centres at integers,
column 0 on the left), NaN where invalid. Unit-period phases wrap at the projector column
-0.5 - (T_0 - width) / 2, i.e. in the middle of the columns the projector does not have.

Three implementations share these definitions: `decode` (one batch, fused numba kernel or
the pure-numpy reference), and `StreamingDecoder` (running sums, one frame at a time).

The modulation reference of the relative threshold is the 99th percentile of B' over a
regular subsample of about REFERENCE_SAMPLES pixels whose rows are SUBSAMPLE_ASPECT times
further apart than its columns (reading a row costs its whole cache lines). With the numba
backend the output arrays of a result are re-used by a later call once the caller holds
no reference to them any more (see `decode_kernels.OutputPool`); `PhaseResult.valid` is
computed from `reason` on first use.
"""

from dataclasses import dataclass, field
import functools
import math
import threading
from typing import Optional

import numpy as np

from slvs_phase.parameters import check_fields, param
from slvs_phase.patterns import PatternSet

#: `PhaseResult.reason` codes, in order of precedence for a pixel that fails several tests
#: (saturation overrides; otherwise the first failing test in group order wins).
VALID = 0
LOW_MODULATION = 1
ORDER_INCONSISTENT = 2
SATURATED = 3

#: percentile of the subsampled modulation that `min_modulation_rel` is relative to
REFERENCE_PERCENTILE = 99.0
#: the reference is estimated from about this many pixels (a regular subsample)
REFERENCE_SAMPLES = 16384
#: the subsample's row stride over its column stride: few rows, since reading a sampled
#: row costs its whole cache lines (64 px of mono8) whatever the column stride
SUBSAMPLE_ASPECT = 16

BACKENDS = ('auto', 'numba', 'numpy')


@dataclass(frozen=True)
class DecoderParams:
    """Thresholds of the decoder.

    Attributes
    ----------
    min_modulation_dn : float
        Absolute modulation threshold: a pixel whose B' is below it in any group is
        background (DN of the input frames, >= 0).
    min_modulation_rel : float
        Relative modulation threshold, fraction of the group's reference modulation (the
        99th percentile of B' over a regular subsample of the image's unsaturated
        pixels); in [0, 0.99]. The effective threshold of a group is the larger of the two.
    saturation_dn : int or None
        A pixel with any frame at or above this value is saturated (invalid). None: the
        maximum of the frames' dtype (255 for uint8, 65535 for uint16).
    order_tolerance : float
        Largest allowed |U' - U| between the coarser and the unwrapped estimate, fraction
        of the finer group's period; in [0.01, 0.5] (0.5 disables the check).
    backend : str
        'numba' (fused kernels), 'numpy' (reference) or 'auto' (numba when importable).

    The fields are the phase_decoder's parameters (`slvs_phase.parameters.param`: unit,
    range and description in their metadata).
    """

    min_modulation_dn: float = param(
        4.0, "absolute modulation threshold B' (of the frames); lower is background", 'DN',
        lo=0.0, hi=65535.0)
    min_modulation_rel: float = param(
        0.05, "relative modulation threshold, fraction of the 99th percentile B' of the "
        'image', lo=0.0, hi=0.99)
    saturation_dn: Optional[int] = param(
        None, 'a pixel with any frame >= this is saturated; 0: the dtype maximum (255 or '
        '65535); e.g. 4095 for a 12-bit camera in mono16', 'DN', lo=0, hi=65535,
        none_value=0, kind='int')
    order_tolerance: float = param(
        0.25, 'largest |coarse - unwrapped| column difference, fraction of the finer '
        'period; 0.5 disables the fringe-order check', lo=0.01, hi=0.5)
    backend: str = param('auto', 'decoder implementation: auto (numba if importable), '
                         'numba or numpy', choices=BACKENDS, read_only=True)

    def __post_init__(self):
        check_fields(self)
        if self.saturation_dn is not None and not (
                isinstance(self.saturation_dn, (int, np.integer))
                and not isinstance(self.saturation_dn, bool) and self.saturation_dn >= 1):
            raise ValueError(f'saturation_dn must be None or an integer >= 1 DN, '
                             f'got {self.saturation_dn!r}')


@dataclass
class PhaseResult:
    """A decoded phase map.

    Attributes
    ----------
    up : ndarray, (H, W) float32
        Projector column U_p, projector pixels; NaN where invalid.
    modulation : ndarray, (H, W) float32
        B' of the finest (last) group, DN; NaN where saturated.
    reason : ndarray, (H, W) uint8
        VALID, LOW_MODULATION, ORDER_INCONSISTENT or SATURATED per pixel.
    n_valid, n_low_modulation, n_order_inconsistent, n_saturated : int
        Pixel counts per reason.
    thresholds_dn : tuple of float
        Effective modulation threshold of every group, DN.
    valid : ndarray, (H, W) bool
        True where `up` is finite (reason VALID); a property, computed on first use.
    """

    up: np.ndarray
    modulation: np.ndarray
    reason: np.ndarray
    n_valid: int
    n_low_modulation: int
    n_order_inconsistent: int
    n_saturated: int
    thresholds_dn: tuple = ()
    _valid: Optional[np.ndarray] = field(default=None, init=False, repr=False, compare=False)

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: True where `up` is finite, i.e. reason VALID."""
        if self._valid is None:
            self._valid = self.reason == VALID
        return self._valid

    @property
    def n_pixels(self) -> int:
        """Number of pixels of the map."""
        return int(self.up.size)

    @property
    def valid_fraction(self) -> float:
        """Fraction of valid pixels, in [0, 1]."""
        return self.n_valid / max(self.n_pixels, 1)


class _Layout:
    """Per-frame weights and per-group constants of a pattern set, as the kernels use them."""

    def __init__(self, pattern_set):
        if not isinstance(pattern_set, PatternSet):
            raise TypeError(f'pattern_set must be a slvs_phase.patterns.PatternSet, '
                            f'got {type(pattern_set).__name__}')
        self.pattern_set = pattern_set
        shifts = np.array([p.phase_shift for p in pattern_set.patterns()])
        self.sin = np.sin(shifts).astype(np.float32)
        self.cos = np.cos(shifts).astype(np.float32)
        steps = [g.steps for g in pattern_set.groups]
        self.group_start = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
        self.group_of = np.repeat(np.arange(len(steps)), steps)
        self.periods = np.array([g.period_px for g in pattern_set.groups], np.float64)
        self.norm = np.array([2.0 / n for n in steps], np.float64)
        # unit-period phases land in [lo, lo + T_0): the wrap sits in the missing columns
        self.lo = -0.5 - 0.5 * (self.periods[0] - pattern_set.width)
        self.count = pattern_set.count
        self.n_groups = len(steps)
        # a set whose unit period is a whole multiple of every other period is periodic in
        # T_0: the final column is wrapped into [lo, lo + T_0) too, which removes the
        # ambiguity of the unit phase's wrap for columns at the projector's edges
        ratios = self.periods[0] / self.periods[1:]
        periodic = self.n_groups > 1 and np.allclose(ratios, np.round(ratios), rtol=0,
                                                     atol=1e-9 * ratios.max())
        self.wrap = float(self.periods[0]) if periodic else 0.0


@functools.lru_cache(maxsize=16)
def _cached_layout(pattern_set):
    return _Layout(pattern_set)


def _layout_of(pattern_set):
    """The (shared, not to be modified) _Layout of a pattern set: built once per set."""
    if not isinstance(pattern_set, PatternSet):
        raise TypeError(f'pattern_set must be a slvs_phase.patterns.PatternSet, '
                        f'got {type(pattern_set).__name__}')
    return _cached_layout(pattern_set)


def _saturation_value(params, dtype):
    if params.saturation_dn is not None:
        return int(params.saturation_dn)
    return int(np.iinfo(dtype).max)


def subsample_strides(height, width):
    """Row and column stride (sy, sx) of the subsample the modulation reference is taken on.

    About REFERENCE_SAMPLES pixels on a regular grid, rows SUBSAMPLE_ASPECT times further
    apart than columns (as far as the image size allows); every pixel of a small image.
    """
    s = math.sqrt(height * width / REFERENCE_SAMPLES)
    if s <= 1.0:
        return 1, 1
    sx = max(1, int(s / math.sqrt(SUBSAMPLE_ASPECT)))
    sy = max(1, min(int(s * s / sx), max(1, height // 16)))
    return sy, sx


def _reference(modulation_sample):
    """The REFERENCE_PERCENTILE of the finite values of a modulation sample (0 if none).

    In the sample's own float dtype (a float32 sample is not copied to float64 first).
    """
    m = np.asarray(modulation_sample).ravel()
    m = m[np.isfinite(m)]
    if m.size == 0:
        return 0.0
    # 'linear' is numpy's default; partition (O(n)) instead of a sort, in place
    k = (m.size - 1) * (REFERENCE_PERCENTILE / 100.0)
    lo = int(math.floor(k))
    hi = min(lo + 1, m.size - 1)
    m.partition((lo, hi) if hi > lo else lo)
    a, b = float(m[lo]), float(m[hi])
    return a + (b - a) * (k - lo)


def _threshold(params, reference):
    return max(float(params.min_modulation_dn), float(params.min_modulation_rel) * reference)


def _group_thresholds(frames, layout, params, saturation, kernels=None):
    """Effective threshold of every group from a strided subsample of the frames, DN.

    With `kernels` (the numba backend) the subsample's modulation is computed by one
    kernel: at 2560 x 2048, 0.7 ms on one thread with the percentiles, where numpy on the
    square-grid subsample of before took 1.9 ms.
    """
    if params.min_modulation_rel == 0.0:
        return tuple(float(params.min_modulation_dn) for _ in range(layout.n_groups))
    sy, sx = subsample_strides(frames.shape[1], frames.shape[2])
    if kernels is not None:
        m = kernels.subsample_modulation(frames, layout, (sy, sx), saturation)
        return tuple(_threshold(params, _reference(mg)) for mg in m)
    out = []
    for g in range(layout.n_groups):
        k0, k1 = layout.group_start[g], layout.group_start[g + 1]
        sub = frames[k0:k1, ::sy, ::sx].astype(np.float32)
        s = np.tensordot(layout.sin[k0:k1], sub, axes=1)
        c = np.tensordot(layout.cos[k0:k1], sub, axes=1)
        m = layout.norm[g] * np.hypot(s, c)
        m[(sub >= saturation).any(axis=0)] = np.nan
        out.append(_threshold(params, _reference(m)))
    return tuple(out)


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


def _check_frames(frames, layout):
    if not isinstance(frames, np.ndarray):
        frames = np.asarray(frames)
    if frames.dtype not in (np.uint8, np.uint16):
        raise TypeError(f'frames must be uint8 or uint16 (mono8 / mono16), got {frames.dtype}')
    if frames.ndim != 3:
        raise ValueError(f'frames must have shape (count, height, width), got {frames.shape}')
    if frames.shape[0] != layout.count:
        raise ValueError(f'the pattern set has {layout.count} frames, got {frames.shape[0]}')
    if frames.shape[1] < 1 or frames.shape[2] < 1:
        raise ValueError(f'frames are empty: {frames.shape[1]} x {frames.shape[2]} pixels')
    return frames


def _result(up, modulation, reason, counts, thresholds):
    return PhaseResult(up=up, modulation=modulation, reason=reason,
                       n_valid=int(counts[VALID]), n_low_modulation=int(counts[LOW_MODULATION]),
                       n_order_inconsistent=int(counts[ORDER_INCONSISTENT]),
                       n_saturated=int(counts[SATURATED]), thresholds_dn=tuple(thresholds))


def _decode_numpy(frames, layout, params, saturation, thresholds):
    """The reference implementation (float64 sums, exact atan2)."""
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
        reason[(reason == VALID) & (m < thresholds[g])] = LOW_MODULATION
        if g == 0:
            up = unwrap_unit(phase, layout.periods[0], layout.lo)
        else:
            up, mismatch = unwrap_step(up, phase, layout.periods[g])
            reason[(reason == VALID) & ~(mismatch <= params.order_tolerance)] = \
                ORDER_INCONSISTENT
    if layout.wrap > 0:
        up = up - layout.wrap * np.floor((up - layout.lo) / layout.wrap)
    saturated = (frames >= saturation).any(axis=0)
    reason[saturated] = SATURATED
    up = up.astype(np.float32)
    up[reason != VALID] = np.nan
    m = m.astype(np.float32)
    m[saturated] = np.nan
    return _result(up, m, reason, np.bincount(reason.ravel(), minlength=4), thresholds)


_kernels = None
_kernels_lock = threading.Lock()


def kernels_available():
    """True when the numba kernels can be imported (numba installed)."""
    return _load_kernels() is not None


def _load_kernels():
    global _kernels
    if _kernels is None:
        try:
            from slvs_phase import decode_kernels
        except ImportError:
            _kernels = False
        else:
            _kernels = decode_kernels
    return _kernels or None


def _use_kernels(params):
    if params.backend == 'numpy':
        return None
    k = _load_kernels()
    if k is None and params.backend == 'numba':
        raise ValueError('backend "numba" was asked for but numba cannot be imported')
    return k


def decode(frames, pattern_set, params=None):
    """Decode one complete fringe sequence into the projector-column map U_p.

    Parameters
    ----------
    frames : ndarray, (count, H, W) uint8 or uint16
        The exposures in the pattern set's order (group by group, step by step), DN.
    pattern_set : slvs_phase.patterns.PatternSet
        The projected set.
    params : DecoderParams, optional
        Thresholds and backend (default: `DecoderParams()`).

    Returns
    -------
    PhaseResult
        U_p (px, float32, NaN invalid), modulation of the finest group (DN), masks, counts.

    Raises
    ------
    TypeError
        Frames not uint8 / uint16, or `pattern_set` not a PatternSet.
    ValueError
        Frames not (count, H, W) with count equal to the pattern set's frame count.
    """
    params = DecoderParams() if params is None else params
    if not isinstance(params, DecoderParams):
        raise TypeError(f'params must be a DecoderParams, got {type(params).__name__}')
    layout = _layout_of(pattern_set)
    frames = _check_frames(frames, layout)
    saturation = _saturation_value(params, frames.dtype)
    k = _use_kernels(params)
    if k is not None:
        # one array layout for the kernels (a strided view would need compiles of its own)
        frames = np.ascontiguousarray(frames)
    thresholds = _group_thresholds(frames, layout, params, saturation, k)
    if k is None:
        return _decode_numpy(frames, layout, params, saturation, thresholds)
    up, m, reason, counts = k.decode_batch(frames, layout, params.order_tolerance, saturation,
                                           thresholds)
    return _result(up, m, reason, counts, thresholds)


class StreamingDecoder:
    """Decode one sequence frame by frame, into running sums, as the frames arrive.

    `add(index, frame)` folds a frame into the sums of its group; the last frame of a group
    also unwraps that group, so the map is ready right after the last frame. A sequence
    whose frames do not arrive as 0, 1, ..., count - 1, all of the same size and dtype, is
    broken: `add` raises ValueError, and so does `finish` until `reset()`.

    Parameters
    ----------
    pattern_set : PatternSet
    height, width : int
        Camera image size, pixels.
    params : DecoderParams, optional
    """

    def __init__(self, pattern_set, height, width, params=None):
        self._params = DecoderParams() if params is None else params
        if not isinstance(self._params, DecoderParams):
            raise TypeError(f'params must be a DecoderParams, got {type(self._params).__name__}')
        self._layout = _layout_of(pattern_set)
        if not (int(height) == height and int(width) == width and height >= 1 and width >= 1):
            raise ValueError(f'image size must be positive integers, got {width} x {height}')
        self.height, self.width = int(height), int(width)
        self._kernels = _use_kernels(self._params)
        self._strides = subsample_strides(self.height, self.width)
        self._s = self._c = self._up = self._reason = self._mod = None
        self._sat_group = self._sat_any = None
        self.reset()

    @property
    def pattern_set(self):
        """The pattern set this decoder expects."""
        return self._layout.pattern_set

    @property
    def params(self):
        """The DecoderParams in use."""
        return self._params

    @property
    def next_index(self):
        """Index of the frame expected next."""
        return self._next

    @property
    def complete(self):
        """True once every frame of the set arrived and the map is ready."""
        return self._result is not None

    @property
    def broken(self):
        """Why the current sequence is broken, or None."""
        return self._broken

    def reset(self):
        """Forget the current sequence (the buffers are kept for the next one)."""
        self._next = 0
        self._dtype = None
        self._saturation = None
        self._broken = None
        self._result = None
        self._thresholds = []
        self._counts = None

    def _fail(self, reason):
        self._broken = reason
        raise ValueError(reason)

    def add(self, index, frame):
        """Fold frame `index` of the sequence into the running sums.

        Parameters
        ----------
        index : int
            0-based frame index, must be `next_index`.
        frame : ndarray, (height, width) uint8 or uint16

        Raises
        ------
        ValueError
            The sequence is (now) broken: missing, duplicate or out-of-order index, wrong
            size or dtype; the message says which. Call `reset()` to start over.
        """
        if self._broken is not None:
            raise ValueError(f'the sequence is already broken ({self._broken}); '
                             f'reset() before adding frames')
        count = self._layout.count
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            self._fail(f'frame index must be an integer, got {index!r}')
        index = int(index)
        if index >= count or index < 0:
            self._fail(f'frame index {index} is outside the set of {count} frames')
        if index != self._next:
            if self._result is not None:
                self._fail(f'frame {index} arrived after the sequence was complete')
            if index < self._next:
                self._fail(f'frame {index} arrived again or out of order '
                           f'(frames 0..{self._next - 1} were already added)')
            missing = (f'frame {self._next}' if index == self._next + 1 else
                       f'frames {self._next}..{index - 1}')
            self._fail(f'{missing} missing or out of order (got frame {index})')
        if not isinstance(frame, np.ndarray) or frame.dtype not in (np.uint8, np.uint16):
            dt = getattr(frame, 'dtype', type(frame).__name__)
            self._fail(f'frame {index} must be a uint8 or uint16 array, got {dt}')
        if frame.shape != (self.height, self.width):
            self._fail(f'frame {index} has shape {frame.shape}, expected '
                       f'({self.height}, {self.width})')
        # one array layout for the kernels (a padded-row view would need its own compile)
        frame = np.ascontiguousarray(frame)
        if self._dtype is None:
            self._dtype = frame.dtype
            self._saturation = _saturation_value(self._params, frame.dtype)
            self._allocate()
        elif frame.dtype != self._dtype:
            self._fail(f'frame {index} is {frame.dtype} but the sequence started as '
                       f'{self._dtype}')
        self._accumulate(index, frame)
        self._next = index + 1
        if self._next == count:
            self._result = _result(self._up, self._mod, self._reason, self._counts,
                                   self._thresholds)
            # the result owns these arrays now; the next sequence gets others (from the
            # output pool: those of a result nobody holds any more)
            self._up = self._mod = self._reason = None

    def finish(self):
        """The decoded map of the complete sequence.

        Raises
        ------
        ValueError
            The sequence is broken or incomplete.
        """
        if self._broken is not None:
            raise ValueError(f'the sequence is broken: {self._broken}')
        if self._result is None:
            raise ValueError(f'the sequence is incomplete: {self._next} of '
                             f'{self._layout.count} frames arrived')
        return self._result

    # -- internals ---------------------------------------------------------------------

    def _allocate(self):
        shape = (self.height, self.width)
        k = self._kernels
        if k is not None:
            # offsets apart modulo 4 KiB: see decode_kernels.aligned_empty
            if self._s is None or self._s.dtype != np.float32:
                self._s = k.aligned_empty(shape, np.float32, k._OFFSET_S)
                self._c = k.aligned_empty(shape, np.float32, k._OFFSET_C)
            if self._up is None:
                self._up = k.OUTPUT_POOL.take(shape, np.float32, k._OFFSET_UP)
                self._reason = k.OUTPUT_POOL.take(shape, np.uint8, k._OFFSET_REASON)
                self._mod = k.OUTPUT_POOL.take(shape, np.float32, k._OFFSET_MOD)
        else:
            if self._s is None or self._s.dtype != np.float64:
                self._s = np.empty(shape)
                self._c = np.empty(shape)
            if self._up is None:
                self._up = np.empty(shape)
                self._reason = np.zeros(shape, np.uint8)
                self._mod = np.empty(shape, np.float32)
        if self._kernels is None:
            self._sat_group = np.empty(shape, bool)
            self._sat_any = np.zeros(shape, bool)

    def _accumulate(self, index, frame):
        lay = self._layout
        g = int(lay.group_of[index])
        k0, k1 = lay.group_start[g], lay.group_start[g + 1]
        s, c = lay.sin[index], lay.cos[index]
        first, last_of_group = index == k0, index == k1 - 1
        if self._kernels is not None:
            if not last_of_group:
                self._kernels.accumulate(frame, s, c, self._saturation, first, self._s, self._c)
                return
            thr = self._group_threshold_kernel(frame, s, c, g)
            last = g == lay.n_groups - 1
            counts = self._kernels.complete_group(
                frame, s, c, self._saturation, self._s, self._c, g, last, lay.norm[g],
                lay.periods[g], lay.lo, thr, self._params.order_tolerance, lay.wrap,
                self._up, self._reason, self._mod)
            self._thresholds.append(thr)
            if last:
                self._counts = counts
            return
        f = frame.astype(np.float64)
        saturated = frame >= self._saturation
        if first:
            np.multiply(f, s, out=self._s)
            np.multiply(f, c, out=self._c)
            self._sat_group[...] = saturated
        else:
            self._s += s * f
            self._c += c * f
            self._sat_group |= saturated
        self._sat_any |= saturated
        if last_of_group:
            self._complete_numpy(g)

    def _group_threshold_kernel(self, frame, s, c, g):
        """Threshold of the group being completed, from a subsample of the float32 sums."""
        p = self._params
        if p.min_modulation_rel == 0.0:
            return float(p.min_modulation_dn)
        sub = np.s_[::self._strides[0], ::self._strides[1]]
        f = frame[sub]
        sv = self._s[sub] + f.astype(np.float32) * s
        cv = self._c[sub] + f.astype(np.float32) * c
        m = np.float32(self._layout.norm[g]) * np.hypot(sv, cv)
        m[f >= self._saturation] = np.nan
        return _threshold(p, _reference(m))

    def _complete_numpy(self, g):
        lay = self._layout
        sub = np.s_[::self._strides[0], ::self._strides[1]]
        phase = np.arctan2(self._s, self._c)
        m = lay.norm[g] * np.hypot(self._s, self._c)
        sample = m[sub].copy()
        sample[self._sat_group[sub]] = np.nan
        thr = _threshold(self._params, _reference(sample))
        self._thresholds.append(thr)
        reason = self._reason
        if g == 0:
            reason[...] = VALID
        reason[(reason == VALID) & (m < thr)] = LOW_MODULATION
        if g == 0:
            self._up[...] = unwrap_unit(phase, lay.periods[0], lay.lo)
        else:
            self._up[...], mismatch = unwrap_step(self._up, phase, lay.periods[g])
            reason[(reason == VALID) & ~(mismatch <= self._params.order_tolerance)] = \
                ORDER_INCONSISTENT
        if g == lay.n_groups - 1:
            if lay.wrap > 0:
                self._up -= lay.wrap * np.floor((self._up - lay.lo) / lay.wrap)
            reason[self._sat_any] = SATURATED
            up = self._up.astype(np.float32)
            up[reason != VALID] = np.nan
            self._up = up
            self._mod[...] = m
            self._mod[self._sat_any] = np.nan
            self._counts = np.bincount(reason.ravel(), minlength=4)
