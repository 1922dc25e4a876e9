"""The seam among tack welds and false invalid bands, realistic world (issue 13).

slvs_sim's realistic world (specular lobe, defocus, albedo variation, ink marks, 3 tack
welds bridging the gap) at the pose of `./slvs demo --long` (s = (52.9, -12.5, 450.4 mm,
-0.0035, -0.0044)), rolled about the pipe to where the band-wide detector failed: at 30 and
350 deg a false band (9 mm and wider of invalid phase beside the gap, in part of the band's
columns) won over the gap (y_s off by -9.1 and +62 mm at 640 px), at 40 and 160 deg a tack
bridging part of the gap dropped its peak below `min_peak` (no seam). The per-line
detector (`seam._line_consensus`) finds the gap in every one; checked against the old
choice in the same run (the band-wide detector alone), so that the
test can fail. Binning 4 (640 x 512 px) to keep it
fast; seeded noise.
"""

import functools
import math

import numpy as np
import pytest

from slvs_phase import seam
from slvs_phase.calibration import default_rig
from slvs_phase.decode import decode
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_phase.seam import SeamParams

sim = pytest.importorskip('slvs_sim.render')
from slvs_sim import ground_truth as gt  # noqa: E402
from slvs_sim.scene import PipeScene  # noqa: E402
from slvs_sim.world import load_world  # noqa: E402

RIG = default_rig(4)
PS = default_pattern_set()
DEMO_LONG = (0.0529, -0.0125, 0.4504, -0.0035, -0.0044)
TOL_YS = 1e-4               # m: the seam within 0.1 mm of the truth


@functools.lru_cache(maxsize=None)
def decoded(roll_deg):
    w = load_world('realistic')
    ren = sim.Renderer(RIG, w.apply_to_scene(PipeScene()), PS, noise=w.noise,
                       radiometry=w.radiometry, optics=w.optics)
    T = pose_from_features(DEMO_LONG, math.radians(roll_deg))
    d = decode(ren.frames(ren.geometry(T), np.random.default_rng(1)), PS)
    return d, gt.features(T)


@pytest.mark.parametrize('roll', [30.0, 40.0, 160.0, 350.0])
def test_seam_found_beside_tacks_and_false_bands(roll, monkeypatch):
    d, true = decoded(roll)
    res = extract(d.up, RIG, ExtractionParams(), modulation=d.modulation)
    assert res.valid, res.reason
    assert abs(res.s[1] - true[1]) <= TOL_YS, (res.s[1] - true[1], res.seam_method)
    assert res.seam_method == 'edges', res.seam_fallback_reason
    # the band-wide detector alone fails here
    monkeypatch.setattr(seam, '_line_consensus', lambda *args: None)
    old = extract(d.up, RIG, ExtractionParams(), modulation=d.modulation)
    assert not old.valid or abs(old.s[1] - true[1]) > 1e-3


def test_without_the_expected_width_the_consensus_still_finds_the_gap():
    d, true = decoded(350.0)
    p = ExtractionParams(seam=SeamParams(expected_width=0.0))
    res = extract(d.up, RIG, p, modulation=d.modulation)
    assert res.valid, res.reason
    assert abs(res.s[1] - true[1]) <= TOL_YS


def test_seam_params_refuse_bad_consensus_settings():
    with pytest.raises(ValueError, match='expected_width'):
        SeamParams(expected_width=-1e-3)
    with pytest.raises(ValueError, match='min_support'):
        SeamParams(min_support=0.0)


@pytest.mark.parametrize('roll', [30.0, 160.0])
def test_per_line_stages_match_the_numpy_reference(roll, monkeypatch):
    """The numba per-line kernels equal the numpy reference on realistic seam bands.

    The bands of the realistic world (tacks, false bands) and the same with random blobs
    of off, surface and unseen samples: the same runs, sums and consensus.
    """
    pytest.importorskip('numba')
    from slvs_phase.extraction_backend import backend
    seen = []
    real = seam._line_consensus
    monkeypatch.setattr(seam, '_line_consensus',
                        lambda *args: seen.append(args[:6]) or real(*args))
    d, _ = decoded(roll)
    extract(d.up, RIG, ExtractionParams(), modulation=d.modulation)
    assert seen
    ref, fast = backend('numpy'), backend('numba')
    rng = np.random.default_rng(int(roll))
    a, code, lo, bin_w, nb, params = seen[0]
    for trial in range(12):
        c = code.copy()
        if trial:
            for _ in range(rng.integers(1, 6)):
                i0, j0 = rng.integers(0, c.shape[0] - 20), rng.integers(0, c.shape[1] - 8)
                c[i0:i0 + rng.integers(2, 20), j0:j0 + rng.integers(1, 8)] = rng.integers(0, 3)
            c[rng.random(c.shape) < 0.02] = 2
        lines = [be.seam_lines(a, c, lo, bin_w, nb) for be in (ref, fast)]
        for g_ref, g_fast in zip(lines[0][:2], lines[1][:2]):
            assert np.array_equal(g_ref, g_fast)
        runs = [sorted(zip(*(x.tolist() for x in ln[2:]))) for ln in lines]
        assert runs[0] == runs[1]
        k0, k1, jv = lines[0][2:5]
        pick = rng.random(k0.size) < 0.5
        sums = [be.seam_line_sums(a, c, lo, bin_w, *lines[0][:2], np.maximum(k0[pick] - 2, 0),
                                  np.minimum(k1[pick] + 2, nb), jv[pick], np.unique(jv[pick]))
                for be in (ref, fast)]
        np.testing.assert_allclose(sums[1][:4], sums[0][:4], rtol=1e-12, atol=1e-12)
        assert sums[1][4] == sums[0][4]
        for x_ref, x_fast in zip(sums[0][5:], sums[1][5:]):
            np.testing.assert_array_equal(x_fast, x_ref)
        got = [real(a, c, lo, bin_w, nb, params, be) for be in (ref, fast)]
        assert (got[0] is None) == (got[1] is None)
        if got[0] is not None:
            np.testing.assert_allclose(got[1], got[0], rtol=1e-9, atol=1e-12)
