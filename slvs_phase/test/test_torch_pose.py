"""slvs_phase.torch_pose: the nominal torch pose on the pipe (shared by s* and the paths)."""

import math

import numpy as np
import pytest
from slvs_phase.geometry import check_pose
from slvs_phase.torch_pose import torch_pose_on_pipe


@pytest.mark.parametrize('angle', [0.0, 0.7, -2.0, math.pi])
def test_torch_is_radial_and_points_at_the_axis(angle):
    T = check_pose(torch_pose_on_pipe(angle, tcp_to_axis=0.06, axial_offset=0.002))
    np.testing.assert_allclose(T[:3, 2], [-math.cos(angle), -math.sin(angle), 0.0],
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(T[:3, 1], [0.0, 0.0, 1.0], rtol=0, atol=0)
    # the TCP, 0.06 m further along the torch, reaches the axis at the seam offset
    np.testing.assert_allclose(T[:3, 3] + 0.06 * T[:3, 2], [0.0, 0.0, 0.002],
                               rtol=0, atol=1e-15)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-15)


def test_non_finite_arguments_are_named():
    for kwargs, name in (({'path_angle': math.nan}, 'path_angle'),
                         ({'path_angle': 0.0, 'tcp_to_axis': math.inf}, 'tcp_to_axis'),
                         ({'path_angle': 0.0, 'axial_offset': -math.inf}, 'axial_offset')):
        with pytest.raises(ValueError, match=name):
            torch_pose_on_pipe(**kwargs)
