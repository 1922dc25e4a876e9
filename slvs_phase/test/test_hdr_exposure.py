"""HDR fusion of exposures and the exposure controller (issue 13: shiny steel)."""

import math

import numpy as np
import pytest

from slvs_phase import decode, hdr, patterns as P
from slvs_phase.acquisition.exposure import (ExposureController, ExposureParams,
                                             SequenceStats)

H, W = 64, 96
PS = P.default_pattern_set()


def scene():
    """Projector columns and a reflectance spanning 30:1 (a highlight on dull steel)."""
    yy, xx = np.mgrid[0:H, 0:W]
    up = 40.0 + 820.0 * xx / (W - 1) + 0.5 * yy
    r = 0.1 + 3.0 * np.exp(-((xx - W / 2) ** 2) / (2 * 6.0 ** 2))   # a vertical highlight
    return up, r


def capture(exposure, rng, noise=2.0):
    """8-bit frames at `exposure` (relative): A = 0.6 B = 100 DN x reflectance x exposure."""
    up, r = scene()
    b = 100.0 * r * exposure
    return P.render_frames(PS, up, 0.6 * b + 3.0, b, noise, rng, np.uint8)


def test_fusion_covers_what_no_single_exposure_does():
    rng = np.random.default_rng(4)
    up, _ = scene()
    results = [decode.decode(capture(e, rng), PS) for e in (0.1, 0.8, 6.4)]
    single = [r.valid.mean() for r in results]
    fused = hdr.fuse(results)
    assert max(single) < 0.9, single                  # each exposure misses a part
    assert fused.valid.mean() > 0.99
    assert sum(fused.counts) == fused.n_valid == int(fused.valid.sum())
    err = np.abs(fused.up[fused.valid] - up[fused.valid])
    assert np.sqrt(np.mean(err ** 2)) < 0.5           # projector px: no wrong orders
    # every pixel comes from its highest valid modulation
    mods = np.stack([np.where(r.valid, r.modulation, -np.inf) for r in results])
    assert np.array_equal(fused.source[fused.valid], np.argmax(mods, 0)[fused.valid])
    # the highlight comes from the short exposure, the dull flanks from the long one
    assert fused.source[H // 2, W // 2] == 0 and fused.source[H // 2, 2] == 2


def test_fusion_refuses_no_or_mixed_inputs():
    rng = np.random.default_rng(5)
    r = decode.decode(capture(0.4, rng), PS)
    with pytest.raises(ValueError, match='at least one'):
        hdr.fuse([])

    class Small:
        up = np.zeros((2, 2))
        modulation = np.zeros((2, 2))
        valid = np.ones((2, 2), bool)
    with pytest.raises(ValueError, match='one image size'):
        hdr.fuse([r, Small()])
    one = hdr.fuse([r])
    assert np.array_equal(one.valid, r.valid)
    np.testing.assert_array_equal(one.up[r.valid], r.up[r.valid])


def _stats(exposure, full_well=255.0, bright=2000.0):
    """A lit patch whose modulation grows with exposure; its brightest part saturates."""
    b = np.linspace(0.5, 1.0, 1000) * exposure * bright
    sat = int(np.count_nonzero(1.6 * b > full_well))
    return SequenceStats(1000, sat, float(np.percentile(b[1.6 * b <= full_well], 90))
                         if sat < 1000 else math.nan)


def test_controller_settles_on_the_target_without_saturating():
    p = ExposureParams(min_exposure=1e-4, max_exposure=1.0, target_modulation_dn=60.0)
    c = ExposureController(p, exposure=1e-3)
    for _ in range(12):
        a = c.update(_stats(c.exposure))
    s = _stats(c.exposure)
    assert not a.changed, a.message                         # settled
    assert s.saturated / s.lit <= p.max_saturated
    assert 0.9 * 60.0 <= s.modulation_p90_dn <= 1.1 * 60.0 / 0.9
    assert 'kept' in a.message


def test_controller_steps_are_bounded_and_back_off_from_saturation():
    p = ExposureParams(min_exposure=1e-4, max_exposure=1.0, max_step=2.0)
    c = ExposureController(p, exposure=0.5)
    a = c.update(SequenceStats(1000, 400, 50.0))           # 40 % saturated
    assert 0.25 <= a.exposure < 0.5 and 'saturated' in a.message
    c = ExposureController(p, exposure=1e-3)
    a = c.update(SequenceStats(1000, 0, 1.0))              # far too dark: one step of 2
    assert a.exposure == pytest.approx(2e-3)
    c = ExposureController(p, exposure=0.9)
    a = c.update(SequenceStats(0, 0, math.nan))            # nothing lit: brighter, bounded
    assert a.exposure == 1.0 and 'at its bound' in a.message


def test_hdr_plan_brackets_the_controlled_exposure():
    c = ExposureController(ExposureParams(hdr_exposures=3, hdr_ratio=4.0), exposure=1e-3)
    assert c.plan() == pytest.approx((2.5e-4, 1e-3, 4e-3))
    c = ExposureController(ExposureParams(min_exposure=5e-4, hdr_exposures=3), exposure=1e-3)
    assert c.plan()[0] == 5e-4                             # clipped to the range
    assert ExposureController(ExposureParams(), exposure=1e-3).plan() == (1e-3,)


@pytest.mark.parametrize('bad', [{'min_exposure': 0.0},
                                 {'min_exposure': 1.0, 'max_exposure': 0.5},
                                 {'max_saturated': 1.0}, {'max_step': 1.0},
                                 {'hdr_exposures': 4}, {'hdr_ratio': math.nan},
                                 {'target_modulation_dn': -1.0}])
def test_bad_exposure_params_are_named(bad):
    with pytest.raises(ValueError, match=next(iter(bad)).split('_')[0]):
        ExposureParams(**bad)
