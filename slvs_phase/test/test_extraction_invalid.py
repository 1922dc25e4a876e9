"""Invalid input gives invalid features with a reason, never numbers."""


import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.cylinder import render_phase_map
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.generatrix import GeneratrixParams

RIG = default_rig(2)


def assert_invalid(res, *words):
    assert not res.valid
    assert np.all(np.isnan(res.s))
    text = res.reason.lower()
    for w in words:
        assert w in text, res.reason


def test_wrong_dtype():
    up = np.zeros((RIG.camera.height, RIG.camera.width), dtype=np.uint16)
    assert_invalid(extract(up, RIG), 'float')


def test_wrong_size():
    up = np.full((100, 200), np.nan, dtype=np.float32)
    assert_invalid(extract(up, RIG), '200 x 100', '1280 x 1024')
    assert_invalid(extract(np.zeros(5, np.float32), RIG), 'phase map')


def test_empty_map_is_no_pipe():
    up = np.full((RIG.camera.height, RIG.camera.width), np.nan, dtype=np.float32)
    assert_invalid(extract(up, RIG), 'no pipe')


def test_speckle_noise_only_is_no_pipe():
    rng = np.random.default_rng(3)
    up = np.full((RIG.camera.height, RIG.camera.width), np.nan, dtype=np.float32)
    m = rng.random(up.shape) < 0.002
    up[m] = rng.uniform(0, 900, m.sum())
    assert_invalid(extract(up, RIG), 'no pipe')


def test_pipe_cut_by_the_border():
    # the pipe runs down the left image border: its left silhouette is outside the image
    up = render_phase_map(RIG, pose_from_features((-0.2, 0.0, 0.45, 0.0, 0.0)))
    up[:, 700:] = np.nan
    res = extract(up, RIG)
    assert_invalid(res, 'border')


def test_too_few_rows():
    up = render_phase_map(RIG, pose_from_features((0.0, 0.0, 0.45, 0.0, 0.0)))
    up[:, :] = np.where((np.arange(up.shape[0]) % 100 == 0)[:, None], up, np.nan)
    res = extract(up, RIG, ExtractionParams(generatrix=GeneratrixParams(min_rows=30)))
    assert_invalid(res)
    assert 'rows' in res.reason


def test_no_seam_gives_valid_axis_invalid_features():
    T = pose_from_features((0.0, 0.0, 0.45, 0.0, 0.0))
    res = extract(render_phase_map(RIG, T, gap=0.0), RIG)
    assert res.axis_valid
    assert not res.seam_valid and 'no seam' in res.seam_reason
    assert_invalid(res, 'seam')


def test_seam_out_of_view():
    T = pose_from_features((0.0, 0.4, 0.45, 0.0, 0.0))  # the seam 0.4 m below the optical axis
    res = extract(render_phase_map(RIG, T), RIG)
    assert res.axis_valid
    assert_invalid(res, 'no seam')


def test_bad_params_raise():
    with pytest.raises(ValueError, match='radius'):
        ExtractionParams(radius=-1.0)
    with pytest.raises(ValueError, match='method'):
        ExtractionParams(method='hough')
    with pytest.raises(ValueError, match='degree'):
        GeneratrixParams(degree=7)
    with pytest.raises(TypeError):
        extract(np.zeros((2, 2), np.float32), RIG, params={'radius': 0.05})
