"""The cylinder fit's numba normal equations agree with the numpy reference to rounding."""


import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.cylinder import axis_from_pose, render_phase_map
from slvs_phase.cylinder_fit import CylinderFitParams, fit_cylinder, surface_points
from slvs_phase.extraction import rig_geometry
from slvs_phase.features import pose_from_features
from slvs_phase.generatrix import generatrix_axis, pipe_runs

pytest.importorskip('numba')

R_PIPE = 0.051


@pytest.mark.parametrize('fit_radius', [False, True])
@pytest.mark.parametrize('s', [(0.05, 0.0, 0.45, 0.8, 1.0), (0.03, 0.0, 0.5, 0.5, -0.2)])
def test_numba_fit_matches_numpy(s, fit_radius):
    rig = default_rig(2)
    geom = rig_geometry(rig)
    rng = np.random.default_rng(4)
    T = pose_from_features(s)
    up = render_phase_map(rig, T, R_PIPE)
    up = (up + rng.normal(0.0, 0.1, up.shape)).astype(np.float32)
    runs = pipe_runs(up)
    start = generatrix_axis(up, geom, R_PIPE, runs=runs).axis
    P = surface_points(up, geom, runs, CylinderFitParams())
    params = CylinderFitParams(fit_radius=fit_radius)
    fits = {b: fit_cylinder(P, start, R_PIPE, params, backend=b) for b in ('numpy', 'numba')}
    assert fits['numpy'].valid and fits['numba'].valid
    assert fits['numba'].iterations == fits['numpy'].iterations
    np.testing.assert_allclose(fits['numba'].axis.as_array(), fits['numpy'].axis.as_array(),
                               rtol=0, atol=1e-12)
    assert fits['numba'].radius == pytest.approx(fits['numpy'].radius, rel=1e-12)
    assert fits['numba'].rms == pytest.approx(fits['numpy'].rms, rel=1e-9)
    # and the fit is the truth to the noise (0.1 px of U_p)
    err = fits['numba'].axis.as_array() - axis_from_pose(T)[0].as_array()
    assert np.max(np.abs(err)) < 1e-4
