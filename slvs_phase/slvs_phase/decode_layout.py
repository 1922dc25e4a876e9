"""What every phase-decoder backend shares: the per-pixel reason codes and a set's layout.

The bottom of the decoder: `slvs_phase.decode` (the public API), its numpy reference
(`slvs_phase.decode_numpy`) and its numba kernels (`slvs_phase.decode_kernels`) import this
module, and it imports none of them. The numba kernels freeze the `Reason` values when they
are compiled (numba's cache does not see edits of this file: scripts/bootstrap.sh step 4
clears the kernels' cache when it changes).

Layout arrays: per frame (count,) float32 weights sin and cos of the phase shift 2 pi n / N,
in the set's order (group by group, step by step); per group (n_groups,) float64 periods
(projector pixels) and modulation norms 2 / N; group_start (n_groups + 1,) int64 frame
indices.
"""

import enum
import functools

import numpy as np

from slvs_phase.patterns import PatternSet


class Reason(enum.IntEnum):
    """Per-pixel outcome of a decode (`PhaseResult.reason`, uint8 in the map).

    In order of precedence for a pixel that fails several tests: saturation overrides;
    otherwise the first failing test in group order wins.

    Attributes
    ----------
    VALID
        Every group modulated above its threshold, every unwrapping order-consistent:
        the pixel's projector column is in the map.
    LOW_MODULATION
        B' of some group below that group's threshold (background, shadow, dark surface).
    ORDER_INCONSISTENT
        A coarser group's column differs from the unwrapped finer one by more than
        `order_tolerance` of the finer period (noise or motion between the groups).
    SATURATED
        Some frame at or above the saturation level: the sinusoid is clipped.
    """

    VALID = 0
    LOW_MODULATION = 1
    ORDER_INCONSISTENT = 2
    SATURATED = 3


class PatternLayout:
    """Per-frame weights and per-group constants of a pattern set, as the decoders use them.

    Built once per set by `layout_of` and shared: treat every attribute as read-only.

    Attributes
    ----------
    pattern_set : PatternSet
    sin, cos : ndarray, (count,) float32
        Weights sin(2 pi n / N), cos(2 pi n / N) of every frame.
    group_start : ndarray, (n_groups + 1,) int64
        Index of the first frame of every group, then count.
    group_of : ndarray, (count,) int64
        Group of every frame.
    periods : ndarray, (n_groups,) float64
        Fringe period of every group, projector pixels.
    norm : ndarray, (n_groups,) float64
        2 / N of every group: B' = norm sqrt(S^2 + C^2).
    lo : float
        Unit-period columns land in [lo, lo + periods[0]), projector pixels: the wrap sits
        in the middle of the columns the projector does not have.
    wrap : float
        periods[0] when every later period divides it (the set is periodic in T_0: the
        final column is wrapped into [lo, lo + wrap) too), else 0.
    count, n_groups : int
    """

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
        # (extent: the width, or the height for a row set)
        self.lo = -0.5 - 0.5 * (self.periods[0] - pattern_set.extent)
        self.count = pattern_set.count
        self.n_groups = len(steps)
        # which removes the ambiguity of the unit phase's wrap for columns at the edges
        ratios = self.periods[0] / self.periods[1:]
        periodic = self.n_groups > 1 and np.allclose(ratios, np.round(ratios), rtol=0,
                                                     atol=1e-9 * ratios.max())
        self.wrap = float(self.periods[0]) if periodic else 0.0


@functools.lru_cache(maxsize=16)
def _cached_layout(pattern_set):
    return PatternLayout(pattern_set)


def layout_of(pattern_set):
    """The shared (read-only) PatternLayout of a pattern set: built once per set.

    A cache of the 16 sets used last (PatternSet is frozen and hashable).

    Raises
    ------
    TypeError
        `pattern_set` is not a PatternSet.
    """
    if not isinstance(pattern_set, PatternSet):
        raise TypeError(f'pattern_set must be a slvs_phase.patterns.PatternSet, '
                        f'got {type(pattern_set).__name__}')
    return _cached_layout(pattern_set)
