"""The fast realistic route of slvs_sim.render against the slow one it replaced.

`world_realistic_reference_render.py` beside this file is a frozen copy of slvs_sim.render
before the realistic world was made fast (issue 15: cropped defocus levels, the gamma
compensation as a table, ...). Rendered in the realistic world on a small image, the new
renderer must give the same geometry maps and noise-free signal within floating-point
reordering (|diff| <= 1e-3 DN) and the same 8-bit frames after rounding for >= 99.9 % of
pixels, never more than 1 DN apart (same seed).
"""

import numpy as np
import pytest
from slvs_phase.calibration import default_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_sim.render import Renderer
from slvs_sim.scene import PipeScene
from slvs_sim.world import load_world
import world_realistic_reference_render as ref

S_DESIRED = [0.05, 0.0, 0.45, 0.8, 1.0]
S_INITIAL = [0.03, 0.0, 0.5, 0.5, -0.2]
S_UW0 = [0.0, 0.0, 0.45, 0.0, 0.0]


@pytest.fixture(scope='module')
def pair():
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)          # 320 x 256: every effect, fast
    w = load_world('realistic')
    ps = default_pattern_set()
    new = Renderer(rig, w.apply_to_scene(PipeScene()), ps, noise=w.noise,
                   radiometry=w.radiometry, optics=w.optics)
    optics = dict(vars(w.optics))
    # the frozen slow renderer predates the rook sub-ray pattern: compared with it off
    assert not optics.pop('subsample_rooks', False)
    old = ref.Renderer(rig, w.apply_to_scene(PipeScene()), ps, noise=ref.Noise(),
                       radiometry=ref.Radiometry(**vars(w.radiometry)),
                       optics=ref.Optics(**optics))
    return new, old


@pytest.mark.parametrize('s, roll', [(S_DESIRED, 0.0), (S_INITIAL, 1.3), (S_UW0, 0.2)])
def test_fast_realistic_render_matches_the_slow_one(pair, s, roll):
    new, old = pair
    T = pose_from_features(s, roll)
    gn, go = new.geometry(T), old.geometry(T)
    for name in ('U_p', 'V_p', 'depth', 'z_pipe', 'shading', 'ambient'):
        np.testing.assert_allclose(getattr(gn, name), getattr(go, name), rtol=0,
                                   atol=1e-9, equal_nan=True, err_msg=name)
    for name in ('pipe_mask', 'lit_mask', 'groove_mask'):
        np.testing.assert_array_equal(getattr(gn, name), getattr(go, name), err_msg=name)
    ps = new.pattern_set.patterns()
    for p in ps:
        np.testing.assert_allclose(new.signal(gn, p), old.signal(go, p), rtol=0, atol=1e-3)
    fn = new.frames(gn, np.random.default_rng(7), start_time=0.01)
    fo = old.frames(go, np.random.default_rng(7), start_time=0.01)
    diff = np.abs(fn.astype(np.int32) - fo)
    assert diff.max() <= 1
    assert np.mean(diff == 0) >= 0.999


@pytest.mark.parametrize('gamma, bits', [(2.2, 8), (1.8, 10), (2.6, 6)])
def test_compensation_levels_by_thresholds_are_numpys_power(gamma, bits):
    """The kernels' table level (thresholds, no power) is numpy's float32 level exactly.

    Checked on every float32 within 256 ulps of each threshold (where the level steps) and
    on 10^6 uniform values in [0, 1].
    """
    from slvs_sim import render_kernels as K
    thr = K.compensation_thresholds(gamma, bits)
    start = K.level_starts(thr)
    near = (thr.view(np.uint32)[:, None].astype(np.int64) + np.arange(-256, 257)[None])
    near = np.clip(near, 0, np.float32(1.0).view(np.uint32)).astype(np.uint32)
    v = np.concatenate([near.view(np.float32).ravel(),
                        np.random.default_rng(3).uniform(0, 1, 10 ** 6).astype(np.float32),
                        np.float32([0.0, 1.0])])
    q = np.float32((1 << bits) - 1)
    want = np.round(np.power(v, np.float32(1.0 / gamma)) * q).astype(np.int64)
    np.testing.assert_array_equal(np.searchsorted(thr, v, side='right'), want)
    # and the kernel's bin start + scan (through add_lit with a table of level numbers)
    table = np.arange(thr.size + 1, dtype=np.float32)
    sig = np.zeros(v.size, np.float32)
    one = np.ones(v.size, np.float32)
    K.add_lit(sig, np.arange(v.size, dtype=np.int64), one, v, np.zeros_like(v),
              np.float32(1.0), np.float32(0.0), np.float32(0.0), np.float32(0.0),
              K.EMIT_TABLE, thr, start, table)
    np.testing.assert_array_equal(sig.astype(np.int64), want)
