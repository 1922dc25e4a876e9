"""Fringe orders at low modulation: the default set unwraps right where steel is dark.

Issue 13: on polished steel the modulation drops to ~8 DN and the old 16:1 dual set got
~1 % wrong fringe orders. The default set is chosen by this measurement (8-bit frames,
read noise 2 DN, offset 60 DN, modulation 8 DN, 2 M pixels, seeded):

| set (20 frames each) | wrong orders | valid | U_p rms (8 DN / 40 DN) |
|---|---|---|---|
| dual 10 + 10, 16 fringes (the old default) | 1.0e-2 | 62 % | 1.03 / 0.205 px |
| triple 6 + 6 + 8, 4 and 24 fringes (default) | 9.5e-7 | 91 % | 0.77 / 0.153 px |

(8.4 M pixels each, /tmp/fo/fo2.py of this session; the test below re-measures 2 M.)
"""

import numpy as np

from slvs_phase import decode, patterns as P


def _order_errors(ps, b_dn, n_maps=2, shape=(1024, 1024), seed=8):
    rng = np.random.default_rng(seed)
    wrong = valid = total = 0
    t_h = ps.groups[-1].period_px
    for _ in range(n_maps):
        up = rng.uniform(5.0, ps.width - 5.0, shape)
        frames = P.render_frames(ps, up, 60.0, b_dn, 2.0, rng, np.uint8)
        res = decode.decode(frames, ps)
        ok = res.valid
        wrong += int(np.count_nonzero(ok & (np.abs(res.up - up) > t_h / 4)))
        valid += int(np.count_nonzero(ok))
        total += up.size
    return wrong / total, valid / total


def test_default_set_keeps_fringe_orders_at_8_dn_modulation():
    ps = P.default_pattern_set()
    assert ps.count == 20                      # the capture takes as long as before
    wrong, valid = _order_errors(ps, 8.0)
    assert wrong < 1e-5, wrong
    assert valid > 0.85, valid


def test_the_old_dual_set_fails_there():
    """The reason for the change, kept as a measurement that can fail."""
    wrong, valid = _order_errors(P.dual_frequency(), 8.0, n_maps=1, shape=(256, 1024))
    assert wrong > 1e-3 and valid < 0.8
