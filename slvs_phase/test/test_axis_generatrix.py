"""Axis extraction on exact (noise-free) phase maps: offsets, parallel and rotated rigs.

The maps come from `slvs_phase.cylinder.render_phase_map` (pixel-centre ray tracing of an
ideal cylinder) and, for an independent check, from the simulator's true U_p.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slvs_phase.calibration import default_rig, Rig
from slvs_phase.cylinder import (Axis, axis_from_pose, generatrix_offsets,
                                 ray_cylinder_depth, render_phase_map)
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.generatrix import GeneratrixParams
from slvs_phase.geometry import make_pose

R_PIPE = 0.051
DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)
INITIAL = (0.03, 0.0, 0.5, 0.5, -0.2)
SQUARE = (0.0, 0.004, 0.42, 0.0, 0.0)


def rotated_rig(angle_deg, axis, binning=2):
    """Return the default rig with the projector turned about `axis` (camera frame).

    The projector turns through its own centre: it keeps its place 0.1 m left of the camera.
    """
    rig = default_rig(binning)
    ax = np.asarray(axis, float) / np.linalg.norm(axis)
    c_R_p = Rotation.from_rotvec(np.radians(angle_deg) * ax).as_matrix()
    p_R_c = c_R_p.T
    C_p = np.array([-0.1, 0.0, 0.0])
    return Rig(rig.camera, rig.projector, make_pose(p_R_c, -p_R_c @ C_p), rig.e_T_c, rig.e_T_t)


def truth(T):
    axis, S = axis_from_pose(T)
    return np.array([axis.x_o, S[1], axis.z_o, axis.u, axis.w])


def test_offsets_exact_and_finite_at_square_pose():
    assert generatrix_offsets(0.0, 0.0, R_PIPE) == (0.0, R_PIPE)
    dx, dz = generatrix_offsets(0.0, 1.0, R_PIPE)
    assert dx == 0.0 and dz == pytest.approx(R_PIPE * math.sqrt(2.0), abs=1e-15)


@pytest.mark.parametrize('s', [DESIRED, INITIAL, SQUARE, (-0.02, 0.0, 0.6, -0.3, 0.4)])
def test_offsets_map_least_depth_points_onto_the_axis(s):
    """Brute force: the least-depth point of each row plane lies on the offset line."""
    axis = Axis(s[0], s[2], s[3], s[4])
    dx, dz = generatrix_offsets(axis.u, axis.w, R_PIPE)
    uc = np.linspace(-0.6, 0.6, 400001)
    for v in (-0.25, 0.0, 0.2):
        Z = ray_cylinder_depth(uc, v, axis, R_PIPE)
        i = np.nanargmin(Z)
        # refine with a parabola through the neighbours (the grid step is 3e-6)
        z0, z1, z2 = Z[i - 1:i + 2]
        t = 0.5 * (z0 - z2) / (z0 - 2 * z1 + z2)
        du = uc[1] - uc[0]
        Zv = z1 - 0.25 * (z0 - z2) * t
        D = np.array([(uc[i] + t * du) * Zv, v * Zv, Zv])
        y = D[1]
        assert D[0] + dx == pytest.approx(axis.x_o + axis.u * y, abs=1e-8)
        assert D[2] + dz == pytest.approx(axis.z_o + axis.w * y, abs=1e-8)


@pytest.mark.parametrize('method, centring', [('generatrix', 'line'), ('cylinder_fit', 'line'),
                                              ('generatrix', 'iterate')])
@pytest.mark.parametrize('s', [DESIRED, INITIAL, SQUARE])
def test_noiseless_parallel_rig_recovers_axis_below_1um(s, method, centring):
    rig = default_rig(2)
    T = pose_from_features(s)
    params = ExtractionParams(method=method, generatrix=GeneratrixParams(centring=centring))
    res = extract(render_phase_map(rig, T, R_PIPE), rig, params)
    assert res.axis_valid, res.axis_reason
    e = res.s - truth(T) if res.valid else None
    ax = res.axis.as_array() - axis_from_pose(T)[0].as_array()
    assert np.max(np.abs(ax[:2])) < 1e-6       # x_o, z_o: < 1 um
    assert np.max(np.abs(ax[2:])) < 1e-6       # u, w: < 1e-6 (0.06 mdeg)
    assert res.valid, res.reason
    assert abs(e[1]) < 0.05e-3                 # seam y on a point-sampled map: < 50 um


@pytest.mark.parametrize('angle', [5.0, 10.0])
@pytest.mark.parametrize('rot_axis', [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.4, 1.0, -0.3)])
def test_rotated_projector_same_accuracy(angle, rot_axis):
    rig = rotated_rig(angle, rot_axis)
    for s in (DESIRED, INITIAL):
        T = pose_from_features(s)
        up = render_phase_map(rig, T, R_PIPE)
        res = extract(up, rig)
        assert res.axis_valid, res.axis_reason
        ax = res.axis.as_array() - axis_from_pose(T)[0].as_array()
        assert np.max(np.abs(ax)) < 1e-6, (s, ax)


def test_paper_variant_is_the_coarse_baseline():
    """Integer maxima and plain least squares: the quantisation shows (~0.1 mm or worse)."""
    rig = default_rig(2)
    T = pose_from_features(DESIRED)
    up = render_phase_map(rig, T, R_PIPE)
    paper = extract(up, rig, ExtractionParams(generatrix=GeneratrixParams.paper()))
    fine = extract(up, rig)
    assert paper.axis_valid and fine.axis_valid
    e_paper = np.abs(paper.axis.as_array() - axis_from_pose(T)[0].as_array())
    e_fine = np.abs(fine.axis.as_array() - axis_from_pose(T)[0].as_array())
    assert e_paper[0] > 100 * e_fine[0]


def test_simulator_truth_map_agrees():
    """The simulator's own ray tracer (independent code) gives the same sub-um result."""
    render = pytest.importorskip('slvs_sim.render')
    scene = pytest.importorskip('slvs_sim.scene')
    gt = pytest.importorskip('slvs_sim.ground_truth')
    from slvs_phase.patterns import default_pattern_set
    rig = default_rig(2)
    ren = render.Renderer(rig, scene.PipeScene(radius=R_PIPE), default_pattern_set(),
                          noise=None)
    for s in (DESIRED, INITIAL):
        T = pose_from_features(s, roll=0.2)
        res = extract(ren.geometry(T).U_p, rig)
        assert res.valid, res.reason
        e = res.s - gt.features(T)
        assert np.max(np.abs(e[[0, 2]])) < 1e-6 and np.max(np.abs(e[3:])) < 1e-6, e


@pytest.mark.parametrize('s, step, centring', [(DESIRED, 0, 'line'), (INITIAL, 0, 'line'),
                                               (INITIAL, 2, 'line'), (DESIRED, 0, 'iterate')])
def test_numba_kernels_match_numpy_reference(s, step, centring):
    """The fused kernels and the numpy reference agree to rounding, stage by stage.

    step 2 is the column stride that 2560 px wide maps get by default.
    """
    pytest.importorskip('numba')
    from slvs_phase import generatrix as g
    from slvs_phase.extraction import rig_geometry
    from slvs_phase.seam import find_seam, SeamParams
    rig = default_rig(2)
    geom = rig_geometry(rig)
    rng = np.random.default_rng(5)
    up = render_phase_map(rig, pose_from_features(s), R_PIPE)
    up = (up + rng.normal(0.0, 0.1, up.shape)).astype(np.float32)
    up[rng.random(up.shape) < 0.01] = np.nan          # dropouts: masked windows
    runs = {b: g.pipe_runs(up, backend=b) for b in ('numpy', 'numba')}
    for name in ('rows', 'left', 'right', 'cut'):
        assert np.array_equal(getattr(runs['numpy'], name), getattr(runs['numba'], name))
    assert runs['numpy'].valid_fraction == pytest.approx(runs['numba'].valid_fraction)
    p = g.GeneratrixParams(col_step=step, centring=centring)
    rv = {b: g.row_vertices(up, geom, runs['numpy'], p, b)[0] for b in ('numpy', 'numba')}
    assert np.array_equal(rv['numpy'].rows, rv['numba'].rows)
    assert np.array_equal(rv['numpy'].centre, rv['numba'].centre)
    assert np.array_equal(rv['numpy'].mask, rv['numba'].mask)
    assert (rv['numpy'].k, rv['numpy'].step) == (rv['numba'].k, rv['numba'].step)
    np.testing.assert_allclose(rv['numba'].t, rv['numpy'].t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rv['numba'].q, rv['numpy'].q, rtol=1e-12)
    axis = axis_from_pose(pose_from_features(s))[0]
    bias = {b: g.model_vertex_bias(geom, rv['numpy'], axis, R_PIPE, 2, b)
            for b in ('numpy', 'numba')}
    np.testing.assert_allclose(bias['numba'][0], bias['numpy'][0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(bias['numba'][1], bias['numpy'][1], rtol=0, atol=1e-11)
    assert np.array_equal(bias['numba'][2], bias['numpy'][2])
    D = g.vertex_points(geom, rv['numpy'])
    lines = {b: g.fit_line(D, backend=b) for b in ('numpy', 'numba')}
    assert np.array_equal(lines['numpy'].inliers, lines['numba'].inliers)
    for name in ('u', 'x_d', 'w', 'z_d', 'rms'):
        assert getattr(lines['numba'], name) == pytest.approx(getattr(lines['numpy'], name),
                                                              rel=1e-9, abs=1e-13)
    seams = {b: find_seam(up, geom, axis, R_PIPE, 100.0, SeamParams(col_step=step), b)
             for b in ('numpy', 'numba')}
    assert seams['numpy'].valid and seams['numba'].valid
    np.testing.assert_allclose(seams['numba'].point, seams['numpy'].point, rtol=0, atol=1e-12)
    assert seams['numba'].width == pytest.approx(seams['numpy'].width, rel=1e-9)
    res = {b: extract(up, rig, ExtractionParams(generatrix=p, seam=SeamParams(col_step=step),
                                                backend=b)) for b in ('numpy', 'numba')}
    assert res['numpy'].valid and res['numba'].valid
    np.testing.assert_allclose(res['numba'].s, res['numpy'].s, rtol=0, atol=1e-12)


def test_line_centring_puts_windows_on_the_vertex():
    """The 'line' centring fits each row once, its window within a pixel of the vertex.

    It keeps (nearly) the rows of the 'iterate' centring, whose windows end further off.
    """
    from slvs_phase import generatrix as g
    from slvs_phase.extraction import rig_geometry
    rig = default_rig(2)
    geom = rig_geometry(rig)
    rng = np.random.default_rng(8)
    up = render_phase_map(rig, pose_from_features(DESIRED), R_PIPE)
    up = (up + rng.normal(0.0, 0.1, up.shape)).astype(np.float32)
    runs = g.pipe_runs(up)
    rv, _ = g.row_vertices(up, geom, runs, g.GeneratrixParams())
    rv_it, _ = g.row_vertices(up, geom, runs, g.GeneratrixParams(centring='iterate'))
    assert rv.rows.size >= 0.97 * rv_it.rows.size
    rms_t = math.sqrt(np.mean(rv.t ** 2))
    assert rms_t < 1.0 and rms_t < math.sqrt(np.mean(rv_it.t ** 2))     # px
    # too few sample rows for the line: every row is re-centred from its run instead
    assert g._vertex_line(np.arange(5), np.zeros(5)) is None


def test_generatrix_params_are_checked():
    with pytest.raises(ValueError, match='centring'):
        GeneratrixParams(centring='middle')
    with pytest.raises(ValueError, match='degree'):
        GeneratrixParams(degree=5)


@pytest.mark.parametrize('roll', [0.0, 0.3, -1.2])
def test_pose_for_features_reads_back_through_axis_from_pose(roll):
    s = (0.031, -0.004, 0.47, 0.2, -0.35)
    T = pose_from_features(s, roll)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    axis, S = axis_from_pose(T)
    np.testing.assert_allclose([axis.x_o, S[1], axis.z_o, axis.u, axis.w], s, atol=1e-12)
