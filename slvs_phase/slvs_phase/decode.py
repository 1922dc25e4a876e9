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

Two backends implement these definitions, chosen once per decoder by `backend()`: the numpy
reference (`slvs_phase.decode_numpy`, float64) and the numba kernels
(`slvs_phase.decode_kernels`, float32, fused, parallel). `decode` decodes a whole sequence
at once, `StreamingDecoder` folds the frames into running sums as they arrive. Reason
codes and the pattern layout live in `slvs_phase.decode_layout`, below both backends.

The modulation reference of the relative threshold is the 99th percentile of B' over a
regular subsample of about REFERENCE_SAMPLES pixels whose rows are SUBSAMPLE_ASPECT times
further apart than its columns (reading a row costs its whole cache lines). With the numba
backend the output arrays of a result are re-used by a later call once the caller holds
no reference to them any more (`decode_kernels.OutputPool`); `PhaseResult.valid` is
computed from `reason` on first use.
"""

from dataclasses import dataclass, field
import functools
import math
from typing import Optional

import numpy as np

from slvs_phase.decode_layout import layout_of, Reason
from slvs_phase.decode_numpy import NumpyBackend
from slvs_phase.parameters import check_fields, param

#: `PhaseResult.reason` codes (see `Reason`), here for the decoder's users
VALID = Reason.VALID
LOW_MODULATION = Reason.LOW_MODULATION
ORDER_INCONSISTENT = Reason.ORDER_INCONSISTENT
SATURATED = Reason.SATURATED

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


def _group_thresholds(frames, layout, params, saturation, backend):
    """Effective threshold of every group from a strided subsample of the frames, DN.

    With the numba backend the subsample's modulation is one serial kernel: at 2560 x 2048,
    0.7 ms with the percentiles, where numpy on the square-grid subsample of before took
    1.9 ms.
    """
    if params.min_modulation_rel == 0.0:
        return tuple(float(params.min_modulation_dn) for _ in range(layout.n_groups))
    strides = subsample_strides(frames.shape[1], frames.shape[2])
    m = backend.subsample_modulation(frames, layout, strides, saturation)
    return tuple(_threshold(params, _reference(mg)) for mg in m)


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


@functools.lru_cache(maxsize=None)
def backend(name='auto'):
    """The decoder backend called `name`: 'numpy', 'numba' or 'auto' (numba if importable).

    One object per backend and process (this cached factory is the only state the module
    keeps): the numba backend owns the pool of output arrays that decodes re-use. Both have
    the methods of `slvs_phase.decode_numpy.NumpyBackend`; `.name` says which one it is.

    Raises
    ------
    ValueError
        An unknown name, or 'numba' when numba cannot be imported.
    """
    if name not in BACKENDS:
        raise ValueError(f'backend must be one of {", ".join(BACKENDS)}, got {name!r}')
    if name == 'auto':
        return backend('numba' if kernels_available() else 'numpy')
    if name == 'numpy':
        return NumpyBackend()
    if not kernels_available():
        raise ValueError('backend "numba" was asked for but numba cannot be imported')
    from slvs_phase import decode_kernels
    return decode_kernels.NumbaBackend()


@functools.lru_cache(maxsize=None)
def kernels_available():
    """True when the numba kernels can be imported (numba installed)."""
    try:
        from slvs_phase import decode_kernels  # noqa: F401
    except ImportError:
        return False
    return True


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
    layout = layout_of(pattern_set)
    frames = _check_frames(frames, layout)
    saturation = _saturation_value(params, frames.dtype)
    be = backend(params.backend)
    thresholds = _group_thresholds(frames, layout, params, saturation, be)
    up, m, reason, counts = be.decode_batch(frames, layout, params.order_tolerance,
                                            saturation, thresholds)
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
        self._layout = layout_of(pattern_set)
        if not (int(height) == height and int(width) == width and height >= 1 and width >= 1):
            raise ValueError(f'image size must be positive integers, got {width} x {height}')
        self.height, self.width = int(height), int(width)
        self._backend = backend(self._params.backend)
        self._strides = subsample_strides(self.height, self.width)
        self._sums = None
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
        elif frame.dtype != self._dtype:
            self._fail(f'frame {index} is {frame.dtype} but the sequence started as '
                       f'{self._dtype}')
        if self._sums is None:
            self._sums = self._backend.streaming_sums(self._layout, (self.height, self.width))
        lay = self._layout
        if index + 1 not in lay.group_start:
            self._sums.add(index, frame, self._saturation)
        else:
            self._thresholds.append(self._sums.complete_group(
                index, frame, self._saturation, self._strides, self._threshold_of,
                self._params.order_tolerance))
        self._next = index + 1
        if self._next == count:
            # the result owns the outputs now; the next sequence gets others
            up, mod, reason, counts = self._sums.take_outputs()
            self._result = _result(up, mod, reason, counts, self._thresholds)

    def _threshold_of(self, modulation_sample):
        return _threshold(self._params, _reference(modulation_sample))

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
