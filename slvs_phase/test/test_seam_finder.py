"""Seam centre and gap width along the pipe; noise-only gaps are rejected."""


import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.cylinder import axis_from_pose, render_phase_map
from slvs_phase.extraction import extract
from slvs_phase.features import pose_from_features

RIG = default_rig(2)


@pytest.mark.parametrize('s', [(0.05, 0.0, 0.45, 0.8, 1.0), (0.03, 0.0, 0.5, 0.5, -0.2),
                               (0.0, 0.013, 0.45, 0.1, 0.3), (0.01, -0.02, 0.47, -0.2, 0.0)])
@pytest.mark.parametrize('gap', [0.001, 0.002, 0.004])
def test_seam_centre_and_width(s, gap):
    T = pose_from_features(s)
    res = extract(render_phase_map(RIG, T, gap=gap), RIG)
    assert res.valid, res.reason
    _, S = axis_from_pose(T)
    # point-sampled maps quantise the gap edges to a pixel (~0.3 mm here)
    assert abs(res.s[1] - S[1]) < 0.05e-3
    assert np.linalg.norm(res.seam_point - S) < 0.1e-3
    assert res.seam_width == pytest.approx(gap, abs=0.15e-3)


def test_noise_holes_are_not_a_seam():
    """Dropouts (random invalid pixels, a small blob) do not make a gap; the real gap wins."""
    rng = np.random.default_rng(7)
    T = pose_from_features((0.0, 0.01, 0.45, 0.2, 0.1))
    up = render_phase_map(RIG, T, gap=0.002)
    up[rng.random(up.shape) < 0.03] = np.nan
    # a 5 x 5 px hole on the generatrix 0.1 m away from the seam
    res0 = extract(render_phase_map(RIG, T, gap=0.002), RIG)
    r = 300
    c = int(np.median(res0.generatrix_points[:, 0] / res0.generatrix_points[:, 2])
            * RIG.camera.fx + RIG.camera.cx)
    up[r:r + 5, c - 2:c + 3] = np.nan
    res = extract(up, RIG)
    assert res.valid, res.reason
    _, S = axis_from_pose(T)
    assert abs(res.s[1] - S[1]) < 0.05e-3


def test_noise_only_gives_no_seam():
    rng = np.random.default_rng(8)
    T = pose_from_features((0.0, 0.0, 0.45, 0.0, 0.0))
    up = render_phase_map(RIG, T, gap=0.0)
    up[rng.random(up.shape) < 0.03] = np.nan
    res = extract(up, RIG)
    assert res.axis_valid
    assert not res.seam_valid and 'no seam' in res.seam_reason, res.seam_reason
