"""Phase-shifting fringe patterns: the one definition shared by driver, simulator and decoder.

Pattern n of a group with N steps and period T (projector pixels) is, at the projector
coordinate x it codes (pixels, pixel centres at integers):

    I_n(x) = A + B cos(2 pi x / T - 2 pi n / N)

so that the wrapped phase atan2(sum I_n sin(2 pi n / N), sum I_n cos(2 pi n / N)) equals
2 pi x / T modulo 2 pi. The set's `direction` says which coordinate x is:

- 'columns' (the default): x is the projector column U_p (column 0 on the left); the
  fringes are vertical stripes and each pattern lights a plane of the column coordinate.
- 'rows': x is the projector row V_p (row 0 at the top); horizontal stripes.

A `PatternSet` is an ordered tuple of groups, coarsest first: group 0 has the unit period
(T at least the projector's extent along x, one fringe across the image, no ambiguity);
later groups have shorter periods and are unwrapped by the previous one (temporal,
hierarchical unwrapping). The frames of a set are ordered group by group, step by step.
To the decoder a row set is just a set whose periods are in projector rows and whose
extent is the projector height: `slvs_phase.decode.decode` returns V_p for it.

`FlatPattern` is a uniform frame (the white and black frames of a calibration capture);
`CalibrationSequence` is the capture of the calibration workflow: white, black, a column
set and a row set, so that every camera pixel gets (U_p, V_p) and the board is seen
under full light. Its `patterns()` are `CalibrationFrame`s (index in the whole sequence,
the FlatPattern or Pattern shown), so the trigger_driver's sequencer runs it like a set.
"""

from dataclasses import dataclass
import math

import numpy as np

#: DLP LightCrafter 4500 native resolution (columns, rows).
PROJECTOR_WIDTH = 912
PROJECTOR_HEIGHT = 1140

#: the projector coordinate a set codes: 'columns' (U_p, vertical fringes) or 'rows' (V_p)
DIRECTIONS = ('columns', 'rows')


@dataclass(frozen=True)
class PatternGroup:
    """One frequency group: `steps` equally spaced phase shifts of one period.

    Attributes
    ----------
    period_px : float
        Fringe period T along the coded projector coordinate (columns or rows, see
        `PatternSet.direction`), projector pixels (> 0).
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
    direction: str = 'columns'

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
        Frequency groups in unwrapping order; group 0 must span the whole projector along
        the coded coordinate (period >= `extent`) so that its phase is unambiguous.
    width, height : int
        Projector resolution, pixels.
    amplitude_offset, amplitude : float
        A and B of the pattern, as a fraction of full scale (A + B <= 1, A - B >= 0).
    direction : str
        'columns' (periods in projector columns, the decoder gives U_p) or 'rows'
        (periods in projector rows, the decoder gives V_p).
    """

    groups: tuple
    width: int = PROJECTOR_WIDTH
    height: int = PROJECTOR_HEIGHT
    amplitude_offset: float = 0.5
    amplitude: float = 0.5
    direction: str = 'columns'

    def __post_init__(self):
        object.__setattr__(self, 'groups', tuple(self.groups))
        if len(self.groups) < 1:
            raise ValueError('a pattern set needs at least one group')
        if self.width < 1 or self.height < 1:
            raise ValueError(f'projector size must be positive, got {self.width} x {self.height}')
        if self.direction not in DIRECTIONS:
            raise ValueError(f'pattern direction must be one of {", ".join(DIRECTIONS)}, '
                             f'got {self.direction!r}')
        if self.groups[0].period_px < self.extent:
            raise ValueError(f'group 0 must have the unit period (>= the projector extent, '
                             f'{self.extent} {self.direction}) to be unambiguous, '
                             f'got {self.groups[0].period_px}')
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

    @property
    def extent(self) -> int:
        """Projector pixels along the coded coordinate: width for columns, height for rows."""
        return int(self.width if self.direction == 'columns' else self.height)

    def patterns(self):
        """All frames of the set, in projection order (list of `Pattern`)."""
        out = []
        for gi, g in enumerate(self.groups):
            for n in range(g.steps):
                out.append(Pattern(len(out), gi, float(g.period_px), int(g.steps), n,
                                   self.direction))
        return out

    def intensity(self, pattern: Pattern, x):
        """Pattern intensity at coded coordinate(s) x (column or row, px), 0 .. 1 (float64)."""
        x = np.asarray(x, dtype=np.float64)
        return self.amplitude_offset + self.amplitude * np.cos(
            2.0 * np.pi * x / pattern.period_px - pattern.phase_shift)

    def image(self, pattern: Pattern, dtype=np.uint8):
        """The projector image of one pattern, shape (height, width).

        uint8 / uint16 images are scaled to the dtype's full range and rounded; float
        images are in [0, 1].
        """
        line = _scaled(self.intensity(pattern, np.arange(self.extent)), dtype)
        if self.direction == 'rows':
            line = line[:, None]
        return np.broadcast_to(line, (self.height, self.width)).copy()


def _scaled(values, dtype):
    """Values in [0, 1] as `dtype`: unsigned integers scaled to full range and rounded."""
    dtype = np.dtype(dtype)
    if dtype.kind == 'u':
        return np.round(values * np.iinfo(dtype).max).astype(dtype)
    return values.astype(dtype)


def dual_frequency(steps=10, fringes=16, width=PROJECTOR_WIDTH, height=PROJECTOR_HEIGHT,
                   high_steps=None, direction='columns'):
    """The paper's dual-frequency set: a unit-period group and one high-frequency group.

    Parameters
    ----------
    steps : int
        Phase steps of the unit-period group (default 10).
    fringes : float
        Fringes across the projector in the high-frequency group; its period is
        extent / fringes pixels (default 16, i.e. 57 px at 912 columns).
    width, height : int
        Projector resolution, pixels.
    high_steps : int, optional
        Phase steps of the high-frequency group (default: `steps`).
    direction : str
        'columns' (vertical fringes, extent = width) or 'rows' (horizontal, extent =
        height).
    """
    high_steps = steps if high_steps is None else high_steps
    extent = _extent(width, height, direction)
    return PatternSet((PatternGroup(float(extent), steps),
                       PatternGroup(extent / fringes, high_steps)), width, height,
                      direction=direction)


def triple_frequency(steps=(6, 6, 8), fringes=(4, 24), width=PROJECTOR_WIDTH,
                     height=PROJECTOR_HEIGHT, direction='columns'):
    """A three-frequency set for more robust unwrapping: unit, medium and high periods."""
    s0, s1, s2 = steps
    f1, f2 = fringes
    extent = _extent(width, height, direction)
    return PatternSet((PatternGroup(float(extent), s0), PatternGroup(extent / f1, s1),
                       PatternGroup(extent / f2, s2)), width, height, direction=direction)


def _extent(width, height, direction):
    if direction not in DIRECTIONS:
        raise ValueError(f'pattern direction must be one of {", ".join(DIRECTIONS)}, '
                         f'got {direction!r}')
    return width if direction == 'columns' else height


def default_pattern_set():
    """The default configuration: triple frequency, 6 + 6 + 8 steps, 4 and 24 fringes.

    20 frames, as the paper's dual set (10 + 10 steps, 16 fringes), but its fringe orders
    hold where steel is dark: at 8 DN modulation with 2 DN read noise (8-bit frames) the
    dual set unwrapped 1.0e-2 of the pixels to a wrong order and kept 62 % valid, this set
    9.5e-7 and 91 %; its U_p noise is 25 % lower too (0.153 vs 0.205 px rms at 40 DN),
    from the shorter finest period (38 px). Measured on 8.4 M pixels per set;
    slvs_phase/test/test_fringe_order.py re-measures 2 M.
    """
    return triple_frequency()


def from_metadata(group_periods_px, group_steps, width, height, direction='columns'):
    """The pattern set described by a frame's metadata (FringeFrame fields).

    Parameters
    ----------
    group_periods_px : sequence of float
        Fringe period of every group, projector pixels, group order.
    group_steps : sequence of int
        Phase steps N of every group, group order.
    width, height : int
        Projector resolution, pixels (FringePattern.width_px, height_px).
    direction : str
        'columns' (FringeFrame has no direction field: its sets code columns) or 'rows'.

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
                      int(width), int(height), direction=direction)


@dataclass(frozen=True)
class FlatPattern:
    """A uniform projector frame: `level` of full scale everywhere (white 1, black 0).

    Attributes
    ----------
    name : str
        'white' or 'black' in a `CalibrationSequence`.
    level : float
        Projected value, fraction of full scale, in [0, 1].
    """

    name: str
    level: float

    def __post_init__(self):
        if not (math.isfinite(self.level) and 0.0 <= self.level <= 1.0):
            raise ValueError(f'flat pattern {self.name!r}: level must be in [0, 1] of full '
                             f'scale, got {self.level!r}')

    def image(self, width, height, dtype=np.uint8):
        """The projector image, shape (height, width), scaled like `PatternSet.image`."""
        return np.full((int(height), int(width)), _scaled(np.float64(self.level), dtype))


@dataclass(frozen=True)
class CalibrationSequence:
    """The capture of one calibration view: white, black, a column set, a row set.

    Frame order: 0 white, 1 black, then the column set's frames, then the row set's.
    The white frame is where the board's corners are found; white - black is the
    projector's modulation of each pixel (which pixels the projector lights); the two
    sets give U_p and V_p per camera pixel.

    Attributes
    ----------
    columns, rows : PatternSet
        Sets with direction 'columns' and 'rows', same projector size.
    white, black : FlatPattern
    """

    columns: PatternSet
    rows: PatternSet
    white: FlatPattern = FlatPattern('white', 1.0)
    black: FlatPattern = FlatPattern('black', 0.0)

    def __post_init__(self):
        if not (isinstance(self.columns, PatternSet) and isinstance(self.rows, PatternSet)):
            raise TypeError('a calibration sequence needs two PatternSet objects')
        if self.columns.direction != 'columns' or self.rows.direction != 'rows':
            raise ValueError(f'a calibration sequence needs a column set then a row set, got '
                             f'{self.columns.direction} and {self.rows.direction}')
        if (self.columns.width, self.columns.height) != (self.rows.width, self.rows.height):
            raise ValueError(f'the column set is for a {self.columns.width} x '
                             f'{self.columns.height} projector, the row set for '
                             f'{self.rows.width} x {self.rows.height}')

    @property
    def width(self) -> int:
        """Projector width, pixels."""
        return self.columns.width

    @property
    def height(self) -> int:
        """Projector height, pixels."""
        return self.columns.height

    @property
    def count(self) -> int:
        """Frames of one view."""
        return 2 + self.columns.count + self.rows.count

    def items(self):
        """Every frame's pattern in order: FlatPattern, FlatPattern, Pattern ... (list)."""
        return [self.white, self.black] + self.columns.patterns() + self.rows.patterns()

    def split(self, frames):
        """The frames of one view by role.

        Parameters
        ----------
        frames : ndarray, (count, H, W)

        Returns
        -------
        dict
            'white', 'black': (H, W) views; 'columns', 'rows': (n, H, W) views.

        Raises
        ------
        ValueError
            Not `count` frames.
        """
        frames = np.asarray(frames)
        if frames.ndim != 3 or frames.shape[0] != self.count:
            raise ValueError(f'a calibration view has {self.count} frames (white, black, '
                             f'{self.columns.count} column and {self.rows.count} row '
                             f'patterns), got an array of shape {frames.shape}')
        k = 2 + self.columns.count
        return {'white': frames[0], 'black': frames[1], 'columns': frames[2:k],
                'rows': frames[k:]}

    def patterns(self):
        """Every frame in projection order as `CalibrationFrame` (index 0 .. count - 1).

        The driver-facing view of the sequence (the interface a `PatternSet` offers the
        capture sequencer: `patterns()`, `count`, `width`, `height`).
        """
        return [CalibrationFrame(k, p) for k, p in enumerate(self.items())]

    def set_of(self, direction):
        """The PatternSet of 'columns' or 'rows' (ValueError for anything else)."""
        if direction == 'columns':
            return self.columns
        if direction == 'rows':
            return self.rows
        raise ValueError(f"a calibration sequence has 'columns' and 'rows' sets, not "
                         f'{direction!r}')

    def image(self, frame, dtype=np.uint8):
        """The projector image of one `CalibrationFrame`, shape (height, width)."""
        if frame.is_flat:
            return frame.pattern.image(self.width, self.height, dtype)
        return self.set_of(frame.direction).image(frame.pattern, dtype)

    def to_dict(self):
        """A YAML-able description (the manifest of a saved capture)."""
        def ps(s):
            return {'periods_px': [float(g.period_px) for g in s.groups],
                    'steps': [int(g.steps) for g in s.groups],
                    'amplitude_offset': float(s.amplitude_offset),
                    'amplitude': float(s.amplitude)}
        return {'width': int(self.width), 'height': int(self.height),
                'white_level': float(self.white.level), 'black_level': float(self.black.level),
                'columns': ps(self.columns), 'rows': ps(self.rows)}

    @classmethod
    def from_dict(cls, d):
        """Inverse of `to_dict`; ValueError naming what is wrong."""
        try:
            w, h = int(d['width']), int(d['height'])

            def ps(e, direction):
                return PatternSet(tuple(PatternGroup(float(p), int(n)) for p, n in
                                        zip(e['periods_px'], e['steps'], strict=True)),
                                  w, h, float(e.get('amplitude_offset', 0.5)),
                                  float(e.get('amplitude', 0.5)), direction)
            return cls(ps(d['columns'], 'columns'), ps(d['rows'], 'rows'),
                       FlatPattern('white', float(d.get('white_level', 1.0))),
                       FlatPattern('black', float(d.get('black_level', 0.0))))
        except (KeyError, TypeError) as exc:
            raise ValueError(f'calibration sequence: expected width, height, columns and rows '
                             f'{{periods_px, steps}}: {exc!r}') from exc


@dataclass(frozen=True)
class CalibrationFrame:
    """One frame of a `CalibrationSequence`: its place in the sequence and what it shows.

    Attributes
    ----------
    index : int
        0-based frame index in the whole sequence (white 0, black 1, then the sets).
    pattern : FlatPattern or Pattern
        The frame's content; a Pattern keeps its own index within its set.
    """

    index: int
    pattern: object

    @property
    def is_flat(self) -> bool:
        """True for the white and black frames."""
        return isinstance(self.pattern, FlatPattern)

    @property
    def direction(self) -> str:
        """'flat', 'columns' or 'rows'."""
        return 'flat' if self.is_flat else self.pattern.direction

    @property
    def group(self) -> int:
        """Frequency group within the frame's set (0 for a flat frame)."""
        return 0 if self.is_flat else int(self.pattern.group)

    @property
    def step(self) -> int:
        """Phase step within the group (0 for a flat frame)."""
        return 0 if self.is_flat else int(self.pattern.step)

    @property
    def period_px(self) -> float:
        """Fringe period, projector px (0 for a flat frame)."""
        return 0.0 if self.is_flat else float(self.pattern.period_px)

    @property
    def steps(self) -> int:
        """Phase steps of the group (0 for a flat frame)."""
        return 0 if self.is_flat else int(self.pattern.steps)

    @property
    def phase_shift(self) -> float:
        """Phase shift, rad (0 for a flat frame)."""
        return 0.0 if self.is_flat else float(self.pattern.phase_shift)

    @property
    def level(self) -> float:
        """Projected value of a flat frame, fraction of full scale (0 for a fringe)."""
        return float(self.pattern.level) if self.is_flat else 0.0


def calibration_sequence_from_frames(frames, width, height):
    """The CalibrationSequence a list of frame descriptions was captured with.

    A driver publishes the metadata of every frame (FringeFrame); this rebuilds the
    sequence from it and checks that the frames are exactly its frames, in order.

    Parameters
    ----------
    frames : sequence of dict
        In index order, each with 'direction' ('flat', 'columns' or 'rows'), 'level'
        (flat), 'group', 'step', 'group_periods_px', 'group_steps' (fringes: the set of
        that direction).
    width, height : int
        Projector resolution, pixels.

    Raises
    ------
    ValueError
        The frames do not form white, black, a column set and a row set.
    """
    frames = list(frames)
    if len(frames) < 2 or any(f['direction'] != 'flat' for f in frames[:2]):
        raise ValueError('a calibration sequence starts with the white and the black frame '
                         '(two flat frames)')
    sets = {}
    for direction in ('columns', 'rows'):
        first = next((f for f in frames if f['direction'] == direction), None)
        if first is None:
            raise ValueError(f'the frames hold no {direction} fringe set')
        sets[direction] = from_metadata(first['group_periods_px'], first['group_steps'],
                                        width, height, direction)
    seq = CalibrationSequence(sets['columns'], sets['rows'],
                              FlatPattern('white', float(frames[0]['level'])),
                              FlatPattern('black', float(frames[1]['level'])))
    want = seq.patterns()
    if len(frames) != len(want):
        raise ValueError(f'a calibration sequence of these sets has {len(want)} frames, '
                         f'got {len(frames)}')
    for f, w in zip(frames, want):
        got = (f['direction'], int(f['group']), int(f['step']))
        if got != (w.direction, w.group, w.step):
            raise ValueError(f'frame {w.index} is {f["direction"]} group {f["group"]} step '
                             f'{f["step"]}; the sequence has {w.direction} group {w.group} '
                             f'step {w.step} there')
    return seq


def calibration_sequence(steps=10, fringes=16, rows_fringes=None, width=PROJECTOR_WIDTH,
                         height=PROJECTOR_HEIGHT):
    """The default calibration capture: white, black, dual-frequency columns and rows.

    Parameters
    ----------
    steps : int
        Phase steps of every group (default 10).
    fringes : float
        Fringes across the projector width in the column set's high-frequency group.
    rows_fringes : float, optional
        Fringes across the projector height in the row set (default `fringes`).
    width, height : int
        Projector resolution, pixels.
    """
    rows_fringes = fringes if rows_fringes is None else rows_fringes
    return CalibrationSequence(dual_frequency(steps, fringes, width, height),
                               dual_frequency(steps, rows_fringes, width, height,
                                              direction='rows'))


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
