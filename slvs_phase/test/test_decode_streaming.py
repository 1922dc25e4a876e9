"""StreamingDecoder: same map as decode(), broken sequences refused with a reason."""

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


def scene(ps, h=48, w=64, dtype=np.uint8, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    up = np.clip(911.0 * xx / (w - 1) + 2.0 * np.cos(yy / 5.0), 0.0, 911.0)
    amp = np.where(xx < 6, 0.0, 90.0)                     # a background strip
    scale = 1.0 if dtype == np.uint8 else 200.0
    frames = P.render_frames(ps, up, 120.0 * scale, amp * scale, 2.0 * scale, rng, dtype)
    frames[3, 10:12, 20:23] = np.iinfo(dtype).max          # saturated in the unit group only
    frames[-1, 30, 40] = np.iinfo(dtype).max               # ... and in the last frame
    return up, frames


def stream(dec, frames):
    for i, f in enumerate(frames):
        dec.add(i, f)
    return dec.finish()


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('name', ['default', 'triple'])
@pytest.mark.parametrize('dtype', [np.uint8, np.uint16])
def test_streaming_equals_batch(backend, name, dtype):
    ps = {'default': P.default_pattern_set(), 'triple': P.triple_frequency()}[name]
    up, frames = scene(ps, dtype=dtype)
    params = D.DecoderParams(backend=backend)
    batch = D.decode(frames, ps, D.DecoderParams(backend='numpy'))
    dec = D.StreamingDecoder(ps, *up.shape, params)
    res = stream(dec, frames)
    assert dec.complete and dec.next_index == ps.count
    np.testing.assert_array_equal(res.reason, batch.reason)
    np.testing.assert_allclose(res.up, batch.up, atol=2e-4, equal_nan=True)
    np.testing.assert_allclose(res.modulation, batch.modulation, rtol=1e-5, atol=1e-3,
                               equal_nan=True)
    assert res.n_saturated == 7 and res.n_low_modulation == 6 * up.shape[0] - 0
    assert np.isnan(res.modulation[10:12, 20:23]).all()
    np.testing.assert_allclose(res.thresholds_dn, batch.thresholds_dn, rtol=1e-5)
    # the next sequence gets fresh arrays: the first result stays intact
    first = res.up.copy()
    dec.reset()
    stream(dec, scene(ps, dtype=dtype, seed=5)[1])
    np.testing.assert_array_equal(res.up, first)


BROKEN = {
    'missing': ([0, 1, 2, 4], 'frame 3 missing'),
    'missing several': ([0, 1, 5], 'frames 2..4 missing'),
    'duplicate': ([0, 1, 1], 'again or out of order'),
    'out of order': ([0, 2, 1], 'frame 1 missing'),
    'index too large': ([0, 25], 'outside the set'),
}


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('kind', list(BROKEN))
def test_broken_order_is_refused_then_recovers(backend, kind):
    ps = P.default_pattern_set()
    up, frames = scene(ps)
    dec = D.StreamingDecoder(ps, *up.shape, D.DecoderParams(backend=backend))
    order, message = BROKEN[kind]
    with pytest.raises(ValueError, match=message):
        for i in order:
            dec.add(i, frames[min(i, ps.count - 1)])
    assert dec.broken is not None and not dec.complete
    with pytest.raises(ValueError, match='broken'):
        dec.finish()
    with pytest.raises(ValueError, match='already broken'):
        dec.add(dec.next_index, frames[dec.next_index])
    dec.reset()
    res = stream(dec, frames)
    ref = D.decode(frames, ps, D.DecoderParams(backend=backend))
    np.testing.assert_array_equal(res.reason, ref.reason)
    np.testing.assert_allclose(res.up, ref.up, atol=2e-4, equal_nan=True)


@pytest.mark.parametrize('backend', BACKENDS)
def test_wrong_frames_are_refused(backend):
    ps = P.default_pattern_set()
    up, frames = scene(ps)
    dec = D.StreamingDecoder(ps, *up.shape, D.DecoderParams(backend=backend))
    cases = [
        (frames[0][:-1], 'shape'),
        (frames[0].T, 'shape'),
        (frames[0].astype(np.float32), 'uint8 or uint16'),
        (frames[0].tolist(), 'uint8 or uint16'),
    ]
    for frame, message in cases:
        dec.reset()
        dec.add(0, frames[0])
        with pytest.raises(ValueError, match=message):
            dec.add(1, frame)
    dec.reset()
    dec.add(0, frames[0])
    with pytest.raises(ValueError, match='started as uint8'):
        dec.add(1, frames[1].astype(np.uint16))
    dec.reset()
    with pytest.raises(ValueError, match='integer'):
        dec.add(0.0, frames[0])


def test_incomplete_and_overfull_sequences():
    ps = P.dual_frequency(steps=3)
    up, frames = scene(ps)
    dec = D.StreamingDecoder(ps, *up.shape)
    with pytest.raises(ValueError, match='incomplete: 0 of 6'):
        dec.finish()
    for i in range(4):
        dec.add(i, frames[i])
    with pytest.raises(ValueError, match='incomplete: 4 of 6'):
        dec.finish()
    dec.add(4, frames[4])
    dec.add(5, frames[5])
    assert dec.finish().n_valid > 0
    with pytest.raises(ValueError, match='outside the set'):
        dec.add(6, frames[0])


def test_constructor_checks():
    ps = P.default_pattern_set()
    with pytest.raises(ValueError, match='positive'):
        D.StreamingDecoder(ps, 0, 10)
    with pytest.raises(TypeError, match='PatternSet'):
        D.StreamingDecoder(None, 10, 10)
    with pytest.raises(TypeError, match='DecoderParams'):
        D.StreamingDecoder(ps, 10, 10, params=0.25)
