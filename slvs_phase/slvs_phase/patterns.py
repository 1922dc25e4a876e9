"""Phase-shifting fringe patterns: the one definition shared by driver, simulator and decoder.

Pattern n of a group with N steps and period T (projector pixels) is, at projector column
x (pixels, pixel centres at integers, column 0 on the left):

    I_n(x) = A + B cos(2 pi x / T - 2 pi n / N)

so that the wrapped phase atan2(sum I_n sin(2 pi n / N), sum I_n cos(2 pi n / N)) equals
2 pi x / T modulo 2 pi. The fringes vary along columns only (vertical stripes), so each
pattern lights a plane of the projector's column coordinate.

A `PatternSet` is an ordered tuple of groups, coarsest first: group 0 has the unit period
(T equal to the projector width, one fringe across the image, no ambiguity); later groups
have shorter periods and are unwrapped by the previous one (temporal, hierarchical
unwrapping). The frames of a set are ordered group by group, step by step.
"""

from dataclasses import dataclass
import math

import numpy as np

#: DLP LightCrafter 4500 native resolution (columns, rows).
PROJECTOR_WIDTH = 912
PROJECTOR_HEIGHT = 1140


@dataclass(frozen=True)
class PatternGroup:
    """One frequency group: `steps` equally spaced phase shifts of one period.

    Attributes
    ----------
    period_px : float
        Fringe period T along projector columns, projector pixels (> 0).
    steps : int
        Number of phase steps N (>= 3).
    """

    period_px: float
    steps: int

    def __post_init__(self):
        if not (isinstance(self.steps, (int, np.integer)) and self.steps >= 3):
            raise ValueError(f'a pattern group needs at least 3 phase steps, got {self.steps!r}')
        if not (math.isfinite(self.period_px) and self.period_px > 0):
            raise ValueError(f'fringe period must be a positive number of pixels, '
                             f'got {self.period_px!r}')


@dataclass(frozen=True)
class Pattern:
    """One frame of a set: which group, which step, and the resulting phase shift (rad)."""

    index: int
    group: int
    period_px: float
    steps: int
    step: int

    @property
    def phase_shift(self) -> float:
        """Phase shift 2 pi n / N of this pattern, rad."""
        return 2.0 * math.pi * self.step / self.steps


@dataclass(frozen=True)
class PatternSet:
    """An ordered set of fringe groups, coarsest (unit period) first.

    Attributes
    ----------
    groups : tuple of PatternGroup
        Frequency groups in unwrapping order; group 0 must span the whole projector
        (period >= width) so that its phase is unambiguous.
    width, height : int
        Projector resolution, pixels.
    amplitude_offset, amplitude : float
        A and B of the pattern, as a fraction of full scale (A + B <= 1, A - B >= 0).
    """

    groups: tuple
    width: int = PROJECTOR_WIDTH
    height: int = PROJECTOR_HEIGHT
    amplitude_offset: float = 0.5
    amplitude: float = 0.5

    def __post_init__(self):
        object.__setattr__(self, 'groups', tuple(self.groups))
        if len(self.groups) < 1:
            raise ValueError('a pattern set needs at least one group')
        if self.width < 1 or self.height < 1:
            raise ValueError(f'projector size must be positive, got {self.width} x {self.height}')
        if self.groups[0].period_px < self.width:
            raise ValueError(f'group 0 must have the unit period (>= projector width '
                             f'{self.width} px) to be unambiguous, got {self.groups[0].period_px}')
        for a, b in zip(self.groups, self.groups[1:]):
            if b.period_px > a.period_px:
                raise ValueError('groups must be ordered from the longest period to the shortest')
        a, b = self.amplitude_offset, self.amplitude
        if not (0 < b <= a and a + b <= 1.0 + 1e-12):
            raise ValueError(f'pattern offset/amplitude must satisfy 0 < B <= A, A + B <= 1; '
                             f'got A={a}, B={b}')

    @property
    def count(self) -> int:
        """Total number of frames in the set."""
        return sum(g.steps for g in self.groups)

    def patterns(self):
        """All frames of the set, in projection order (list of `Pattern`)."""
        out = []
        for gi, g in enumerate(self.groups):
            for n in range(g.steps):
                out.append(Pattern(len(out), gi, float(g.period_px), int(g.steps), n))
        return out

    def intensity(self, pattern: Pattern, x):
        """Pattern intensity at projector column(s) x, fraction of full scale (float64)."""
        x = np.asarray(x, dtype=np.float64)
        return self.amplitude_offset + self.amplitude * np.cos(
            2.0 * np.pi * x / pattern.period_px - pattern.phase_shift)

    def image(self, pattern: Pattern, dtype=np.uint8):
        """The projector image of one pattern, shape (height, width).

        uint8 / uint16 images are scaled to the dtype's full range and rounded; float
        images are in [0, 1].
        """
        row = self.intensity(pattern, np.arange(self.width))
        dtype = np.dtype(dtype)
        if dtype.kind == 'u':
            row = np.round(row * np.iinfo(dtype).max).astype(dtype)
        else:
            row = row.astype(dtype)
        return np.broadcast_to(row, (self.height, self.width)).copy()


def dual_frequency(steps=10, fringes=16, width=PROJECTOR_WIDTH, height=PROJECTOR_HEIGHT,
                   high_steps=None):
    """The paper's dual-frequency set: a unit-period group and one high-frequency group.

    Parameters
    ----------
    steps : int
        Phase steps of the unit-period group (default 10).
    fringes : float
        Fringes across the projector width in the high-frequency group; its period is
        width / fringes pixels (default 16, i.e. 57 px at 912 columns).
    high_steps : int, optional
        Phase steps of the high-frequency group (default: `steps`).
    """
    high_steps = steps if high_steps is None else high_steps
    return PatternSet((PatternGroup(float(width), steps),
                       PatternGroup(width / fringes, high_steps)), width, height)


def triple_frequency(steps=(6, 6, 8), fringes=(4, 24), width=PROJECTOR_WIDTH,
                     height=PROJECTOR_HEIGHT):
    """A three-frequency set for more robust unwrapping: unit, medium and high periods."""
    s0, s1, s2 = steps
    f1, f2 = fringes
    return PatternSet((PatternGroup(float(width), s0), PatternGroup(width / f1, s1),
                       PatternGroup(width / f2, s2)), width, height)


def default_pattern_set():
    """The default configuration: dual frequency, 10 + 10 steps, 912 x 1140."""
    return dual_frequency()


def from_metadata(group_periods_px, group_steps, width, height):
    """The pattern set described by a frame's metadata (FringeFrame fields).

    Parameters
    ----------
    group_periods_px : sequence of float
        Fringe period of every group, projector pixels, group order.
    group_steps : sequence of int
        Phase steps N of every group, group order.
    width, height : int
        Projector resolution, pixels (FringePattern.width_px, height_px).

    Raises
    ------
    ValueError
        Different numbers of periods and step counts, or a set `PatternSet` refuses.
    """
    periods = [float(p) for p in group_periods_px]
    steps = [int(n) for n in group_steps]
    if len(periods) != len(steps):
        raise ValueError(f'pattern metadata lists {len(periods)} group periods but '
                         f'{len(steps)} step counts')
    return PatternSet(tuple(PatternGroup(p, n) for p, n in zip(periods, steps)),
                      int(width), int(height))


def render_frames(pattern_set, up, offset_dn, amplitude_dn, noise_dn=0.0, rng=None,
                  dtype=np.uint8):
    """Camera frames of a scene whose pixels see the projector columns `up`.

    A test and simulation helper: frame n of the set is offset + amplitude cos(2 pi up / T -
    2 pi n / N) plus Gaussian noise, rounded and clipped to the dtype's range.

    Parameters
    ----------
    pattern_set : PatternSet
    up : array_like, (H, W)
        Projector column seen by each camera pixel, projector pixels.
    offset_dn, amplitude_dn : float or array_like (H, W)
        Camera-side A and B of the fringes, DN.
    noise_dn : float
        Standard deviation of additive Gaussian noise, DN (needs `rng` when > 0).
    rng : numpy.random.Generator, optional
    dtype : uint8, uint16 or a float dtype (float: no rounding or clipping)

    Returns
    -------
    ndarray, (count, H, W) of `dtype`
    """
    up = np.asarray(up, dtype=np.float64)
    dtype = np.dtype(dtype)
    if noise_dn > 0 and rng is None:
        raise ValueError('render_frames needs an rng for noise_dn > 0')
    out = np.empty((pattern_set.count,) + up.shape, dtype)
    for p in pattern_set.patterns():
        f = offset_dn + amplitude_dn * np.cos(2.0 * np.pi * up / p.period_px - p.phase_shift)
        if noise_dn > 0:
            f = f + rng.normal(0.0, noise_dn, up.shape)
        if dtype.kind == 'u':
            f = np.clip(np.round(f), 0, np.iinfo(dtype).max)
        out[p.index] = f
    return out
