"""Extraction on a sub-window of the map, with the camera's principal point shifted.

A region-of-interest route hands `extract` a crop of the phase map and a rig whose camera
is the crop: its size, and (c_x, c_y) moved by the crop's corner. The features must be
those of the full map (noise-free maps: both within 1 um / 1e-6 of the truth).
"""

from dataclasses import replace

import numpy as np
import pytest

from slvs_phase.calibration import default_rig, Rig
from slvs_phase.cylinder import axis_from_pose, render_phase_map
from slvs_phase.extraction import extract
from slvs_phase.features import pose_from_features

DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)
INITIAL = (0.03, 0.0, 0.5, 0.5, -0.2)


def crop_rig(rig, c0, r0, width, height):
    """The rig whose camera sees columns c0 .. c0 + width - 1, rows r0 .. r0 + height - 1."""
    cam = replace(rig.camera, width=width, height=height, cx=rig.camera.cx - c0,
                  cy=rig.camera.cy - r0)
    return Rig(cam, rig.projector, rig.p_T_c, rig.e_T_c, rig.e_T_t)


@pytest.mark.parametrize('dtype', [np.float32, np.float64])
@pytest.mark.parametrize('s', [DESIRED, INITIAL])
def test_crop_with_shifted_principal_point_gives_the_full_map_features(s, dtype):
    rig = default_rig(2)
    T = pose_from_features(s)
    up = render_phase_map(rig, T).astype(dtype)
    r0, r1 = 96, 928                                    # not every row,
    cols = np.flatnonzero(np.any(np.isfinite(up[r0:r1]), axis=0))
    c0 = max(0, int(cols[0]) - 24)                      # the pipe and a margin of 24 px
    c1 = min(up.shape[1], int(cols[-1]) + 25)
    assert c0 > 0 or c1 < up.shape[1]
    sub = np.ascontiguousarray(up[r0:r1, c0:c1])
    full = extract(up, rig)
    part = extract(sub, crop_rig(rig, c0, r0, c1 - c0, r1 - r0))
    assert full.valid, full.reason
    assert part.valid, part.reason
    true = axis_from_pose(T)[0].as_array()
    for res in (full, part):
        e = res.axis.as_array() - true
        assert np.max(np.abs(e[:2])) < 1e-6 and np.max(np.abs(e[2:])) < 1e-6, e
    d = part.s - full.s
    assert np.max(np.abs(d[[0, 2]])) < 1e-6 and np.max(np.abs(d[3:])) < 1e-6, d
    assert abs(d[1]) < 5e-6, d                 # seam y on the point-sampled map
    # the generatrix points are the same camera-frame points (the crop loses no pipe row
    # that the line fit keeps near the crop's middle)
    assert part.points_used >= 0.75 * full.points_used


def test_crop_that_cuts_the_pipe_is_invalid_with_a_reason():
    rig = default_rig(2)
    up = render_phase_map(rig, pose_from_features(DESIRED))
    cols = np.flatnonzero(np.any(np.isfinite(up), axis=0))
    mid = int(0.5 * (cols[0] + cols[-1]))
    sub = np.ascontiguousarray(up[:, mid:])                 # the pipe's left half is gone
    res = extract(sub, crop_rig(rig, mid, 0, sub.shape[1], sub.shape[0]))
    assert not res.valid
    assert 'border' in res.reason
