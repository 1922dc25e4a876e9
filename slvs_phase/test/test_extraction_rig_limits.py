"""Rig sizes and intrinsics are checked before anything of their size is allocated.

Issue 17: a camera_info claiming 2147483648 columns grew the feature extractor to 23 GB
(per-column arrays of the rig geometry), 4294967295 crashed it.
"""

import copy
import dataclasses
import tracemalloc

import numpy as np
import pytest

from slvs_phase.calibration import default_rig, rig_from_camera_info_fields, \
    rig_to_camera_info_fields
from slvs_phase.extraction import extract, rig_geometry
from slvs_phase.triangulation import MAX_IMAGE_SIDE, RigGeometry

RIG = default_rig(2)


def changed(intrinsics, changes):
    """A copy with fields set directly (past Intrinsics' own checks, as a message can)."""
    out = copy.copy(intrinsics)
    for k, v in changes.items():
        setattr(out, k, v)
    return out


def with_camera(**changes):
    return dataclasses.replace(RIG, camera=changed(RIG.camera, changes))


def with_projector(**changes):
    return dataclasses.replace(RIG, projector=changed(RIG.projector, changes))


BAD = [
    (with_camera(width=2147483648), 'width'),
    (with_camera(width=4294967295), 'width'),
    (with_camera(height=MAX_IMAGE_SIDE + 1), 'height'),
    (with_camera(width=1), 'width'),
    (with_camera(fx=float('nan')), 'fx'),
    (with_camera(fy=float('inf')), 'fy'),
    (with_camera(fx=1e30), 'fx'),
    (with_camera(cx=1e12), 'cx'),
    (with_camera(cy=float('nan')), 'cy'),
    (with_projector(width=2147483648), 'projector image width'),
    (with_projector(fx=float('nan')), 'projector fx'),
    (dataclasses.replace(RIG, p_T_c=np.full((4, 4), np.nan)), 'p_T_c'),
]


@pytest.mark.parametrize('rig, words', BAD, ids=[w for _, w in BAD])
def test_bad_rig_raises_before_allocating(rig, words):
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=words):
            RigGeometry(rig)
        with pytest.raises(ValueError, match=words):
            rig_geometry(rig)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, f'{peak} bytes allocated before the check'


def test_bad_rig_from_camera_info_is_refused():
    cam, proj = rig_to_camera_info_fields(RIG)
    for width in (2147483648, 4294967295):
        rig = rig_from_camera_info_fields(dict(cam, width=width), proj)
        with pytest.raises(ValueError, match='width'):
            rig_geometry(rig)


def test_largest_accepted_size_builds_and_extract_reports_mismatch():
    big = with_camera(width=MAX_IMAGE_SIDE, height=MAX_IMAGE_SIDE,
                      cx=MAX_IMAGE_SIDE / 2, cy=MAX_IMAGE_SIDE / 2)
    g = RigGeometry(big)
    assert g.u_col.shape == (MAX_IMAGE_SIDE,)
    # a map of another size is an invalid result, not an exception
    res = extract(np.zeros((8, 8), np.float32), big)
    assert not res.valid and '16384' in res.reason
