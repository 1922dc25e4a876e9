"""Holes where a specular highlight saturates, and the seam over sub-pixel axial shifts.

Issue 13: on steel the highlight sits 0.13-0.25 half-widths from the generatrix, inside
the vertex windows and the seam band, and its saturated pixels are invalid there: a
stripe along the pipe. The extractor uses the pixels beside it (exact maps from
`render_phase_map`, the stripe cut out of every row).
"""

import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.cylinder import render_phase_map
from slvs_phase.extraction import extract
from slvs_phase.features import features_from_pose, pose_from_features
from slvs_phase.generatrix import pipe_runs

DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)
INITIAL = (0.03, 0.0, 0.5, 0.5, -0.2)
SQUARE = (0.0, 0.0, 0.45, 0.0, 0.0)


def highlight_stripe(up, rig, lo, hi, side):
    """Set NaN the pixels lo..hi half-widths from the generatrix, on one side, every row.

    The generatrix column per row is taken from the extraction of the intact map.
    """
    res = extract(up, rig)
    assert res.valid, res.reason
    runs = pipe_runs(up)
    keep = ~runs.cut
    half = np.median(0.5 * (runs.right[keep] - runs.left[keep]))
    G = res.generatrix_points
    v = G[:, 1] / G[:, 2] * rig.camera.fy + rig.camera.cy
    u = G[:, 0] / G[:, 2] * rig.camera.fx + rig.camera.cx
    order = np.argsort(v)
    col = np.interp(np.arange(up.shape[0]), v[order], u[order])
    d = side * (np.arange(up.shape[1])[None, :] - col[:, None]) / half
    out = up.copy()
    out[(d >= lo) & (d <= hi)] = np.nan
    return out


@pytest.mark.parametrize('binning', [2, 1], ids=['1280', '2560'])
@pytest.mark.parametrize('s', [DESIRED, INITIAL, SQUARE], ids=['desired', 'initial', 'square'])
def test_extraction_uses_the_pixels_beside_a_highlight(binning, s):
    rig = default_rig(binning)
    T = pose_from_features(s, roll=0.3)
    up = render_phase_map(rig, T)
    true = features_from_pose(T)
    for side in (1, -1):
        holed = highlight_stripe(up, rig, 0.13, 0.25, side)
        assert np.isnan(holed).sum() > np.isnan(up).sum() + 5 * up.shape[0]
        res = extract(holed, rig)
        assert res.valid, (side, res.reason)
        e = res.s - true
        assert np.max(np.abs(e[[0, 2]])) < 1e-6 and np.max(np.abs(e[3:])) < 1e-6, (side, e)
        assert abs(e[1]) < 0.01e-3, (side, e)     # seam y: < 10 um


def shifted(s, dy):
    """Features of the pipe moved by dy (m) along its own axis: only y_s changes."""
    x, ys, z, u, w = s
    return (x, ys + dy, z, u, w)


@pytest.mark.parametrize('s', [DESIRED, INITIAL], ids=['desired', 'initial'])
def test_seam_error_over_subpixel_axial_shifts_at_the_papers_poses(s):
    """The seam crosses the image rows at a slant: its error stays below 10 um."""
    rig = default_rig(2)
    errors = []
    for dy in np.linspace(0.0, 0.3e-3, 7):          # one row pitch is ~0.28 mm here
        T = pose_from_features(shifted(s, dy), roll=0.3)
        res = extract(render_phase_map(rig, T), rig)
        assert res.valid, res.reason
        errors.append(res.s[1] - features_from_pose(T)[1])
    assert np.max(np.abs(errors)) <= 0.01e-3, errors


def test_square_pose_maps_do_not_change_within_a_row_pitch():
    """At u = w = 0 a point-sampled map holds no sub-pixel seam information.

    The pipe is then translation-invariant along camera y, so moving it along its axis
    changes the map only when a gap edge crosses a pixel centre: here maps 0.02 mm apart
    are bit-identical (and over most of the 0.28 mm row pitch only a few pixels far out on
    the curved edge change), so no estimator that reads only such maps can follow the
    seam there (the dead zone of issue 13 is mostly in the data). A sub-pixel seam there
    needs pixel-area integration (partial pixels at the gap's edges) and the decoder's
    modulation map.
    """
    rig = default_rig(2)
    maps = [render_phase_map(rig, pose_from_features(shifted(SQUARE, dy), roll=0.3))
            for dy in (0.0, 0.020e-3)]
    assert np.array_equal(np.isnan(maps[0]), np.isnan(maps[1]))
    np.testing.assert_array_equal(maps[0], maps[1])
