"""The modulation reference: same thresholds from both backends and the streaming decoder."""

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


@pytest.mark.parametrize('shape', [(2048, 2560), (1024, 1280), (480, 640), (96, 160), (7, 5000),
                                   (5000, 3)])
def test_subsample_has_about_the_reference_size(shape):
    sy, sx = D.subsample_strides(*shape)
    n = -(-shape[0] // sy) * -(-shape[1] // sx)
    assert sy >= sx >= 1
    assert min(shape[0] * shape[1], 0.9 * D.REFERENCE_SAMPLES) <= n <= 4 * D.REFERENCE_SAMPLES
    assert -(-shape[0] // sy) >= min(shape[0], 16)         # never only a handful of rows


@pytest.fixture(scope='module')
def wide_scene():
    """512 x 2048 px (subsample strides (32, 2)), amplitudes spread, some pixels saturated."""
    ps = P.dual_frequency()        # two groups of 10 steps: the sums below
    rng = np.random.default_rng(11)
    h, w = 512, 2048
    up = np.broadcast_to(np.linspace(0.0, 911.0, w), (h, w))
    amp = rng.uniform(0.0, 100.0, (h, w))
    frames = P.render_frames(ps, up, 120.0, amp, 2.0, rng, np.uint8)
    frames[4, ::3, ::2] = 255                               # saturated in group 0 only
    frames[15, 1::5, ::4] = 255                             # ... and in group 1
    return ps, frames


@pytest.mark.parametrize('backend', BACKENDS)
def test_batch_and_streaming_thresholds_agree_with_the_reference(wide_scene, backend):
    ps, frames = wide_scene
    assert D.subsample_strides(*frames.shape[1:]) == (32, 2)
    ref = D.decode(frames, ps, D.DecoderParams(backend='numpy')).thresholds_dn
    assert ref[0] > 4.0 and ref[1] > 4.0                    # the relative threshold decides
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    np.testing.assert_allclose(res.thresholds_dn, ref, rtol=1e-5)
    dec = D.StreamingDecoder(ps, *frames.shape[1:], D.DecoderParams(backend=backend))
    for i, f in enumerate(frames):
        dec.add(i, f)
    np.testing.assert_allclose(dec.finish().thresholds_dn, ref, rtol=1e-5)
    # 5 % of the 99th percentile of the unsaturated samples of each group
    sy, sx = D.subsample_strides(*frames.shape[1:])
    for g, (k0, k1) in enumerate(((0, 10), (10, 20))):
        sub = frames[k0:k1, ::sy, ::sx].astype(np.float64)
        n = np.arange(k1 - k0)
        s = np.tensordot(np.sin(2 * np.pi * n / 10), sub, axes=1)
        c = np.tensordot(np.cos(2 * np.pi * n / 10), sub, axes=1)
        m = 0.2 * np.hypot(s, c)[~(sub == 255).any(axis=0)]
        assert ref[g] == pytest.approx(0.05 * np.percentile(m, 99.0), rel=1e-5)
