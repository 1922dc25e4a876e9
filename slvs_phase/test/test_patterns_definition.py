"""The fringe pattern definition shared by driver, simulator and decoder."""

import math

import numpy as np
import pytest

from slvs_phase import patterns as P


def test_default_set_is_the_papers_dual_frequency():
    ps = P.default_pattern_set()
    assert (ps.width, ps.height) == (912, 1140)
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
