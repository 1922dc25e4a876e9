"""Phase noise against theory and the fringe-order error rate of the default configuration.

Theory (small noise): the wrapped phase of an N-step group with additive Gaussian noise
sigma_I on fringes of amplitude B has sigma_phi = sqrt(2 / N) sigma_I / B. Frames are
rendered as uint16 with B = 20000 DN so that rounding adds nothing measurable.
"""

import math

import numpy as np
import pytest

from slvs_phase import decode as D
from slvs_phase import patterns as P

BACKENDS = ['numpy'] + (['numba'] if D.kernels_available() else [])
A_DN, B_DN = 30000.0, 20000.0


@pytest.fixture(scope='module', autouse=True)
def _warm_kernels():
    if D.kernels_available():
        from slvs_phase import decode_kernels
        decode_kernels.warm_up()


def wrapped_error(up, truth, period):
    """Phase error of a map against the truth, rad, wrapped to (-pi, pi]."""
    return np.angle(np.exp(2j * np.pi * (up.astype(np.float64) - truth) / period))


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('steps', [3, 4, 6, 10, 16])
@pytest.mark.parametrize('noise_ratio', [0.002, 0.02, 0.05])
def test_phase_noise_matches_theory(backend, steps, noise_ratio):
    rng = np.random.default_rng(1000 * steps + int(1e4 * noise_ratio))
    h, w = 160, 320
    truth = np.broadcast_to(np.linspace(0.0, 911.0, w), (h, w))
    theory = math.sqrt(2.0 / steps) * noise_ratio
    # the high-frequency group of a dual-frequency set (its phase gives U_p) ...
    ps = P.PatternSet((P.PatternGroup(912.0, 10), P.PatternGroup(57.0, steps)))
    frames = P.render_frames(ps, truth, A_DN, B_DN, noise_ratio * B_DN, rng, np.uint16)
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    # at sigma_I / B = 0.05 and few steps the unit phase is noisy (6 px): a handful of
    # pixels fail the order-consistency check
    assert res.n_valid >= 0.999 * truth.size
    sigma = np.std(wrapped_error(res.up[res.valid], truth[res.valid], 57.0))
    assert sigma == pytest.approx(theory, rel=0.1)
    # ... and a unit-period group on its own
    ps = P.PatternSet((P.PatternGroup(912.0, steps),))
    frames = P.render_frames(ps, truth, A_DN, B_DN, noise_ratio * B_DN, rng, np.uint16)
    res = D.decode(frames, ps, D.DecoderParams(backend=backend))
    sigma = np.std(wrapped_error(res.up, truth, 912.0))
    assert sigma == pytest.approx(theory, rel=0.1)


def test_fringe_order_error_rate_dual_configuration():
    """sigma_I / B = 0.02, the paper's 10 + 10 set, uint8 (B = 100 DN): count wrong orders.

    A pixel has a wrong fringe order when its decoded column is off by more than half a
    high-frequency period. Over 2^20 pixels spanning every projector column, the rate must
    be below 1e-5 (at most 10 pixels); invalidated pixels are counted separately.
    """
    ps = P.dual_frequency()        # the paper's set (the default's: test_fringe_order.py)
    t_h = ps.groups[-1].period_px
    rng = np.random.default_rng(2024)
    h = w = 1024
    yy, xx = np.mgrid[0:h, 0:w]
    truth = np.clip(911.0 * xx / (w - 1) + 3.0 * np.sin(yy / 11.0), 0.0, 911.0)
    frames = P.render_frames(ps, truth, 120.0, 100.0, 2.0, rng, np.uint8)
    res = D.decode(frames, ps)
    err = res.up.astype(np.float64) - truth
    wrong = int(np.count_nonzero(res.valid & (np.abs(err) > 0.5 * t_h)))
    invalid = res.n_pixels - res.n_valid
    assert wrong <= 1e-5 * res.n_pixels, f'{wrong} wrong fringe orders in {res.n_pixels} px'
    assert invalid <= 1e-5 * res.n_pixels, f'{invalid} of {res.n_pixels} px invalidated'
    rms = math.sqrt(np.mean(err[res.valid] ** 2))
    assert rms == pytest.approx(math.sqrt(0.2) * math.sqrt(4 + 1 / 12) / 100 * t_h
                                / (2 * math.pi), rel=0.05)
