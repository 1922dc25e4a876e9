"""The fringe pattern definition shared by driver, simulator and decoder."""

import math

import numpy as np
import pytest

from slvs_phase import patterns as P


def test_default_set_is_the_triple_frequency_of_20_frames():
    ps = P.default_pattern_set()
    assert (ps.width, ps.height) == (912, 1140)
    assert [g.steps for g in ps.groups] == [6, 6, 8]
    assert [g.period_px for g in ps.groups] == [912.0, 228.0, 38.0]
    assert ps.count == 20


def test_the_papers_dual_frequency_set():
    ps = P.dual_frequency()
    assert [g.steps for g in ps.groups] == [10, 10]
    assert [g.period_px for g in ps.groups] == [912.0, 57.0]
    assert ps.count == 20


def test_frames_are_ordered_group_by_group_step_by_step():
    ps = P.triple_frequency()
    pats = ps.patterns()
    assert [p.index for p in pats] == list(range(ps.count))
    assert [(p.group, p.step) for p in pats] == [
        (g, n) for g, grp in enumerate(ps.groups) for n in range(grp.steps)]
    for p in pats:
        assert p.phase_shift == pytest.approx(2 * math.pi * p.step / p.steps)


@pytest.mark.parametrize('steps,period', [(3, 912.0), (4, 57.0), (7, 13.3), (20, 912.0 / 24)])
def test_intensity_formula_and_phase_recovery(steps, period):
    ps = P.PatternSet((P.PatternGroup(912.0, 3), P.PatternGroup(period, steps)))
    x = np.arange(912.0)
    pats = [p for p in ps.patterns() if p.group == 1]
    frames = np.array([ps.intensity(p, x) for p in pats])
    expected = 0.5 + 0.5 * np.cos(2 * np.pi * x / period - 2 * np.pi * np.arange(steps)[:, None]
                                  / steps)
    np.testing.assert_allclose(frames, expected, atol=1e-12)
    d = 2 * np.pi * np.arange(steps) / steps
    phase = np.arctan2(np.sin(d) @ frames, np.cos(d) @ frames)
    err = np.angle(np.exp(1j * (phase - 2 * np.pi * x / period)))
    assert np.max(np.abs(err)) < 1e-12


def test_image_dtypes_and_shape():
    ps = P.dual_frequency(steps=3, fringes=8, width=64, height=10)
    p = ps.patterns()[4]
    img8 = ps.image(p)
    assert img8.shape == (10, 64) and img8.dtype == np.uint8
    assert np.all(img8 == img8[0])
    np.testing.assert_array_equal(img8[0], np.round(ps.intensity(p, np.arange(64)) * 255))
    img16 = ps.image(p, np.uint16)
    assert img16.max() <= 65535 and img16.dtype == np.uint16
    imgf = ps.image(p, np.float32)
    assert 0.0 <= imgf.min() and imgf.max() <= 1.0


@pytest.mark.parametrize('kwargs', [
    {'groups': ()},
    {'groups': (P.PatternGroup(100.0, 3),)},                           # not unit period
    {'groups': (P.PatternGroup(912.0, 3), P.PatternGroup(57.0, 3), P.PatternGroup(100.0, 3))},
    {'groups': (P.PatternGroup(912.0, 3),), 'amplitude': 0.6},          # A + B > 1
    {'groups': (P.PatternGroup(912.0, 3),), 'width': 0},
])
def test_invalid_sets_are_refused(kwargs):
    with pytest.raises(ValueError):
        P.PatternSet(**kwargs)


@pytest.mark.parametrize('period,steps', [(57.0, 2), (0.0, 4), (-3.0, 4), (float('nan'), 4),
                                          (57.0, 3.5)])
def test_invalid_groups_are_refused(period, steps):
    with pytest.raises(ValueError):
        P.PatternGroup(period, steps)


def test_from_metadata_round_trip():
    for ps in (P.default_pattern_set(), P.triple_frequency(), P.dual_frequency(4, 8, 640, 480)):
        back = P.from_metadata([g.period_px for g in ps.groups], [g.steps for g in ps.groups],
                               ps.width, ps.height)
        assert back == ps
    with pytest.raises(ValueError, match='group periods'):
        P.from_metadata([912.0, 57.0], [10], 912, 1140)
    with pytest.raises(ValueError):
        P.from_metadata([912.0, 57.0], [10, 2], 912, 1140)


def test_render_frames_matches_intensity_definition():
    ps = P.dual_frequency(steps=4, fringes=16)
    up = np.linspace(0, 911, 50).reshape(5, 10)
    f = P.render_frames(ps, up, 100.0, 80.0, dtype=np.float64)
    for p in ps.patterns():
        np.testing.assert_allclose(f[p.index], 100.0 + 80.0 * (ps.intensity(p, up) - 0.5) / 0.5,
                                   atol=1e-9)
    f8 = P.render_frames(ps, up, 200.0, 100.0, dtype=np.uint8)
    assert f8.dtype == np.uint8 and f8.max() == 255          # clipped, not wrapped
    with pytest.raises(ValueError, match='rng'):
        P.render_frames(ps, up, 100.0, 80.0, noise_dn=1.0)


# -- both directions, flat frames, the calibration sequence -------------------------------

def test_row_sets_code_the_projector_row():
    ps = P.dual_frequency(steps=4, fringes=8, width=64, height=40, direction='rows')
    assert ps.direction == 'rows' and ps.extent == 40
    assert [g.period_px for g in ps.groups] == [40.0, 5.0]
    p = ps.patterns()[5]
    assert p.direction == 'rows'
    img = ps.image(p)
    assert img.shape == (40, 64)
    assert np.all(img == img[:, :1])                       # horizontal stripes
    np.testing.assert_array_equal(img[:, 0], np.round(ps.intensity(p, np.arange(40)) * 255))
    cols = P.dual_frequency(steps=4, fringes=8, width=64, height=40)
    assert cols.direction == 'columns' and cols.extent == 64
    assert cols.patterns()[0].direction == 'columns'


def test_row_set_unit_period_must_cover_the_height():
    with pytest.raises(ValueError, match='rows'):
        P.PatternSet((P.PatternGroup(912.0, 3),), 912, 1140, direction='rows')
    with pytest.raises(ValueError, match='direction'):
        P.PatternSet((P.PatternGroup(912.0, 3),), direction='diagonal')
    with pytest.raises(ValueError, match='direction'):
        P.dual_frequency(direction='up')


@pytest.mark.parametrize('direction', ['columns', 'rows'])
def test_decoder_reads_both_directions(direction):
    """decode() unchanged: a row set gives V_p over all 1140 rows, a column set U_p."""
    from slvs_phase.decode import decode, DecoderParams
    ps = P.dual_frequency(steps=6, fringes=16, direction=direction)
    x = np.linspace(-0.4, ps.extent - 0.6, 4001).reshape(1, -1)
    frames = P.render_frames(ps, x, 30000.0, 20000.0, dtype=np.uint16)
    for backend in ('numpy', 'auto'):
        res = decode(frames, ps, DecoderParams(backend=backend, min_modulation_rel=0.0))
        assert res.n_valid == x.size
        assert np.max(np.abs(res.up - x)) < 1e-3


def test_flat_patterns():
    white, black = P.FlatPattern('white', 1.0), P.FlatPattern('black', 0.0)
    assert np.all(white.image(8, 4) == 255) and white.image(8, 4).shape == (4, 8)
    assert np.all(black.image(8, 4, np.uint16) == 0)
    assert np.all(P.FlatPattern('grey', 0.5).image(3, 2, np.float32) == 0.5)
    for bad in (-0.1, 1.5, float('nan')):
        with pytest.raises(ValueError):
            P.FlatPattern('x', bad)


def test_calibration_sequence_order_split_and_round_trip():
    seq = P.calibration_sequence(steps=4, fringes=8, rows_fringes=10)
    assert seq.count == 2 + 8 + 8
    items = seq.items()
    assert items[0] == seq.white and items[1] == seq.black
    assert [p.direction for p in items[2:]] == ['columns'] * 8 + ['rows'] * 8
    assert seq.rows.groups[1].period_px == pytest.approx(1140 / 10)
    frames = np.arange(seq.count * 6, dtype=np.uint8).reshape(seq.count, 2, 3)
    parts = seq.split(frames)
    np.testing.assert_array_equal(parts['white'], frames[0])
    np.testing.assert_array_equal(parts['black'], frames[1])
    np.testing.assert_array_equal(parts['columns'], frames[2:10])
    np.testing.assert_array_equal(parts['rows'], frames[10:])
    with pytest.raises(ValueError, match='frames'):
        seq.split(frames[:-1])
    assert P.CalibrationSequence.from_dict(seq.to_dict()) == seq
    with pytest.raises(ValueError):
        P.CalibrationSequence.from_dict({'width': 912})
    with pytest.raises(ValueError):
        P.CalibrationSequence(seq.rows, seq.columns)


def test_from_metadata_direction():
    ps = P.dual_frequency(direction='rows')
    back = P.from_metadata([g.period_px for g in ps.groups], [g.steps for g in ps.groups],
                           ps.width, ps.height, direction='rows')
    assert back == ps
