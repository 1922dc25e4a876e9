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
