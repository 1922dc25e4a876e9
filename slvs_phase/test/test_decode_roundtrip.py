"""decode(): round trips against a known projector-column field, masks, kernel vs reference."""

import math

import numpy as np
import pytest

from slvs_phase import decode as D
from slvs_phase import patterns as P

BACKENDS = ['numpy'] + (['numba'] if D.kernels_available() else [])


@pytest.fixture(scope='module', autouse=True)
def _warm_kernels():
    if D.kernels_available():
        from slvs_phase import decode_kernels
        decode_kernels.warm_up()


def field(h, w, rng=None):
    """A smooth U_p field spanning the projector's pixel centres 0 .. 911, px."""
    yy, xx = np.mgrid[0:h, 0:w]
    up = 911.0 * xx / max(w - 1, 1) + 4.0 * np.sin(yy / 7.0)
    return np.clip(up, 0.0, 911.0)


def sigma_up(ps, amplitude, noise):
    """Theory: sigma_phi = sqrt(2 / N) sigma_I / B of the finest group, in px."""
    g = ps.groups[-1]
    return math.sqrt(2.0 / g.steps) * noise / amplitude * g.period_px / (2 * math.pi)


SETS = {
    'default': P.default_pattern_set(),
    'triple': P.triple_frequency(),
    '4+5': P.PatternSet((P.PatternGroup(912.0, 4), P.PatternGroup(912.0 / 12, 5))),
    'wide-unit': P.PatternSet((P.PatternGroup(1000.0, 6), P.PatternGroup(912.0 / 16, 6))),
}


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('name', list(SETS))
@pytest.mark.parametrize('dtype,offset,amplitude,noise', [
    (np.uint8, 120.0, 100.0, 2.0), (np.uint16, 30000.0, 20000.0, 400.0)])
def test_round_trip_rms_within_theory(backend, name, dtype, offset, amplitude, noise):
    ps = SETS[name]
    rng = np.random.default_rng(7)
    up = field(96, 160)
    frames = P.render_frames(ps, up, offset, amplitude, noise, rng, dtype)
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    assert res.up.dtype == np.float32 and res.up.shape == up.shape
    assert res.n_valid == up.size and res.valid.all()
    err = res.up.astype(np.float64) - up
    # uniform rounding of the frames adds 1/12 DN^2 to the noise variance
    expected = sigma_up(ps, amplitude, math.sqrt(noise ** 2 + 1.0 / 12.0))
    rms = math.sqrt(np.mean(err ** 2))
    assert rms == pytest.approx(expected, rel=0.1)
    assert np.max(np.abs(err)) < 6.5 * expected
    np.testing.assert_allclose(np.median(res.modulation), amplitude, rtol=0.01)


@pytest.mark.parametrize('backend', BACKENDS)
def test_single_unit_group_decodes_the_column_directly(backend):
    ps = P.PatternSet((P.PatternGroup(912.0, 8),))
    up = field(40, 64)
    frames = P.render_frames(ps, up, 30000.0, 20000.0, dtype=np.uint16)
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    np.testing.assert_allclose(res.up, up, atol=0.05)


@pytest.mark.parametrize('shape', [(1, 1), (1, 7), (5, 1), (37, 53), (130, 17)])
def test_kernel_matches_reference(shape):
    if not D.kernels_available():
        pytest.skip('numba not importable')
    ps = P.triple_frequency()
    rng = np.random.default_rng(3)
    up = field(*shape)
    amp = rng.uniform(0.0, 90.0, shape)                    # some pixels below threshold
    frames = P.render_frames(ps, up, 110.0, amp, 3.0, rng, np.uint8)
    frames[:, ::5, ::3] = np.maximum(frames[:, ::5, ::3], 200)
    frames[4, ::7, ::2] = 255                              # saturated in one frame
    ref = D.decode(frames, ps, D.DecoderParams(backend='numpy'))
    ker = D.decode(frames, ps, D.DecoderParams(backend='numba'))
    np.testing.assert_array_equal(ker.reason, ref.reason)
    np.testing.assert_array_equal(ker.valid, ref.valid)
    np.testing.assert_allclose(ker.up, ref.up, atol=2e-4, equal_nan=True)
    np.testing.assert_allclose(ker.modulation, ref.modulation, rtol=1e-5, atol=1e-3,
                               equal_nan=True)
    assert (ker.n_valid, ker.n_low_modulation, ker.n_order_inconsistent, ker.n_saturated) == \
        (ref.n_valid, ref.n_low_modulation, ref.n_order_inconsistent, ref.n_saturated)
    assert ker.n_valid + ker.n_low_modulation + ker.n_order_inconsistent + ker.n_saturated \
        == ker.n_pixels


def test_polynomial_atan2_accuracy():
    if not D.kernels_available():
        pytest.skip('numba not importable')
    import numba as nb

    from slvs_phase.decode_kernels import atan2_f32

    @nb.njit
    def many(y, x, out):
        for i in range(y.shape[0]):
            out[i] = atan2_f32(y[i], x[i])

    a = np.linspace(-np.pi, np.pi, 200001)
    r = np.random.default_rng(0).uniform(1e-3, 1e5, a.size)
    y = (r * np.sin(a)).astype(np.float32)
    x = (r * np.cos(a)).astype(np.float32)
    out = np.empty_like(y)
    many(y, x, out)
    exact = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    err = np.angle(np.exp(1j * (out - exact)))
    assert np.max(np.abs(err)) < 5e-7


@pytest.mark.parametrize('backend', BACKENDS)
def test_background_and_relative_threshold(backend):
    ps = P.default_pattern_set()
    up = field(60, 90)
    amp = np.full(up.shape, 100.0)
    amp[:, :30] = 0.0             # background: flat grey
    amp[:, 30:45] = 3.0           # weak fringes: below the absolute 4 DN threshold
    amp[:, 45:60] = 8.0           # above 4 DN but below 10 % of the 100 DN reference
    frames = P.render_frames(ps, up, 120.0, amp, dtype=np.uint8)
    res = D.decode(frames, ps, D.DecoderParams(min_modulation_dn=4.0, min_modulation_rel=0.1,
                                               backend=backend))
    assert np.all(res.reason[:, :60] == D.LOW_MODULATION)
    assert np.all(np.isnan(res.up[:, :60]))
    assert np.all(res.valid[:, 60:])
    assert res.thresholds_dn[-1] == pytest.approx(10.0, rel=0.02)
    res = D.decode(frames, ps, D.DecoderParams(min_modulation_dn=4.0, min_modulation_rel=0.0,
                                               backend=backend))
    assert np.all(res.valid[:, 45:]) and not res.valid[:, :45].any()
    np.testing.assert_allclose(res.up[:, 45:60], up[:, 45:60], atol=2.0)


@pytest.mark.parametrize('backend', BACKENDS)
def test_saturation(backend):
    ps = P.default_pattern_set()
    up = field(20, 30)
    frames = P.render_frames(ps, up, 30000.0, 20000.0, dtype=np.uint16)
    frames[13, 2:5, 3:9] = 65535
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    assert res.n_saturated == 18 and np.all(res.reason[2:5, 3:9] == D.SATURATED)
    assert np.isnan(res.up[2:5, 3:9]).all() and np.isnan(res.modulation[2:5, 3:9]).all()
    # a 12-bit camera in mono16 saturates at 4095
    frames = P.render_frames(ps, up, 2000.0, 1500.0, dtype=np.uint16)
    frames[2, 0, 0] = 4095
    res = D.decode(frames, ps, D.DecoderParams(saturation_dn=4095, backend=backend))
    assert res.n_saturated == 1 and res.reason[0, 0] == D.SATURATED


@pytest.mark.parametrize('backend', BACKENDS)
def test_fringe_order_consistency_check(backend):
    ps = P.default_pattern_set()
    up = field(30, 40)
    coarse = up.copy()
    coarse[:10] += 20.0           # unit phase off by 20 px = 0.35 T_h: orders disagree
    coarse[10:20] += 10.0         # 0.18 T_h: the right order is still picked
    frames = P.render_frames(ps, up, 120.0, 100.0, dtype=np.uint8)
    frames[:10] = P.render_frames(ps, coarse, 120.0, 100.0, dtype=np.uint8)[:10]
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    assert np.all(res.reason[:10] == D.ORDER_INCONSISTENT) and res.n_order_inconsistent == 400
    np.testing.assert_allclose(res.up[10:], up[10:], atol=0.05)
    res = D.decode(frames, ps, D.DecoderParams(order_tolerance=0.5, backend=backend))
    assert res.n_valid == up.size


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('kind', ['black', 'saturated', 'garbage', 'constant'])
def test_degenerate_frames_do_not_break_decode(backend, kind):
    ps = P.default_pattern_set()
    shape = (ps.count, 24, 32)
    frames = {
        'black': np.zeros(shape, np.uint8),
        'saturated': np.full(shape, 255, np.uint8),
        'garbage': np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8),
        'constant': np.full(shape, 77, np.uint8),
    }[kind]
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    assert np.array_equal(res.valid, np.isfinite(res.up))
    if kind == 'saturated':
        assert res.n_saturated == res.n_pixels
    elif kind in ('black', 'constant'):
        assert res.n_low_modulation == res.n_pixels
    else:
        assert res.n_order_inconsistent > 0.3 * res.n_pixels
        valid_up = res.up[res.valid]
        assert np.all((valid_up > -30) & (valid_up < 950))


def test_input_errors_name_the_problem():
    ps = P.default_pattern_set()
    good = np.zeros((20, 4, 5), np.uint8)
    with pytest.raises(TypeError, match='uint8 or uint16'):
        D.decode(good.astype(np.float32), ps)
    with pytest.raises(TypeError, match='uint8 or uint16'):
        D.decode(good.astype(np.int16), ps)
    with pytest.raises(ValueError, match='20 frames, got 19'):
        D.decode(good[:19], ps)
    with pytest.raises(ValueError, match='shape'):
        D.decode(good[0], ps)
    with pytest.raises(ValueError, match='empty'):
        D.decode(np.zeros((20, 0, 5), np.uint8), ps)
    with pytest.raises(TypeError, match='PatternSet'):
        D.decode(good, 'default')
    with pytest.raises(TypeError, match='DecoderParams'):
        D.decode(good, ps, {'min_modulation_dn': 3})
    for bad in ({'min_modulation_dn': -1}, {'min_modulation_dn': float('nan')},
                {'min_modulation_rel': 1.0}, {'saturation_dn': 0},
                {'saturation_dn': 2.5}, {'order_tolerance': 0.0},
                {'order_tolerance': 0.6}, {'backend': 'cuda'}):
        with pytest.raises(ValueError):
            D.DecoderParams(**bad)


def test_list_of_frames_is_accepted():
    ps = P.dual_frequency(steps=3)
    up = field(8, 9)
    frames = P.render_frames(ps, up, 120.0, 100.0, dtype=np.uint8)
    res = D.decode(list(frames), ps)
    np.testing.assert_allclose(res.up, up, atol=0.3)
