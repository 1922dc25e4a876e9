"""The two-pipe axis model on exact maps of imperfect joints (slvs_sim's ray tracer).

A kinked or high-low joint is two pipes with their own axes; the reference axis is the
pipe frame of slvs_sim.scene (the bisector of the two axes through the midpoint of their
seam-plane points). One line through both pipes is biased by the kink's V and the
high-low's tilt (0.05 .. 0.15 mm, 0.02 .. 0.15 deg here); the two-pipe model recovers the
reference to well under a micrometre on exact maps. Ovality is not modelled: its
first-order residual is checked against the support-function formula of
`slvs_phase.generatrix.AxisModelParams`.
"""

import math

import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.cylinder import Axis
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.generatrix import AxisModelParams, bisector_axis, TwoPipeResult

render = pytest.importorskip('slvs_sim.render')
scene_mod = pytest.importorskip('slvs_sim.scene')
gt = pytest.importorskip('slvs_sim.ground_truth')

R_PIPE = 0.051
POSES = {'desired': (0.05, 0.0, 0.45, 0.8, 1.0), 'initial': (0.03, 0.0, 0.5, 0.5, -0.2),
         'u=w=0': (0.05, 0.0, 0.45, 0.0, 0.0)}
JOINTS = {'kink': {'kink': math.radians(0.3), 'kink_angle': 0.7},
          'high-low': {'high_low': 0.0003, 'high_low_angle': 2.2},
          'kink + high-low': {'kink': math.radians(0.5), 'kink_angle': -1.1,
                              'high_low': 0.0005, 'high_low_angle': 0.3}}
SINGLE = ExtractionParams(axis_model=AxisModelParams(model='single_line'))


@pytest.fixture(scope='module')
def rig():
    return default_rig(2)


def exact_map(rig, joint, s, roll=0.0):
    """(U_p map, c_T_pipe) of `joint` (PipeScene keys) at features `s`, noise-free."""
    from slvs_phase.patterns import default_pattern_set
    sc = scene_mod.PipeScene(radius=R_PIPE, **joint)
    ren = render.Renderer(rig, sc, default_pattern_set(), noise=None)
    T = pose_from_features(s, roll)
    return ren.geometry(T).U_p, T


def errors(res, T):
    """(x_o, y_s, z_o errors m, direction error rad) against the reference axis."""
    true = gt.features(T)
    d0 = np.array([true[3], 1.0, true[4]])
    d0 /= np.linalg.norm(d0)
    e = res.s - true
    return e[0], e[1], e[2], math.acos(min(1.0, abs(float(res.axis.direction @ d0))))


@pytest.mark.parametrize('joint', list(JOINTS))
@pytest.mark.parametrize('pose', list(POSES))
def test_two_pipe_recovers_the_reference_axis(rig, joint, pose):
    up, T = exact_map(rig, JOINTS[joint], POSES[pose])
    res = extract(up, rig)
    assert res.valid, res.reason
    assert res.axis_model == 'two_pipe', res.axis_model_reason
    ex, ey, ez, ang = errors(res, T)
    assert abs(ex) < 1e-6 and abs(ez) < 1e-6, (ex, ez)
    assert ang < math.radians(1e-3), math.degrees(ang)
    # the binary seam (no modulation map) on the reference axis
    assert abs(ey) < 10e-6, ey
    sc = JOINTS[joint]
    assert res.kink == pytest.approx(sc.get('kink', 0.0), abs=math.radians(0.01))
    assert res.high_low == pytest.approx(sc.get('high_low', 0.0), abs=10e-6)
    # the single line through both pipes sees the misalignment (what the model removes)
    single = extract(up, rig, SINGLE)
    assert single.valid and single.axis_model == 'single_line'
    sx, sy, sz, sang = errors(single, T)
    assert max(abs(sx), abs(sy), abs(sz)) > 40e-6 or sang > math.radians(0.05), \
        (sx, sy, sz, math.degrees(sang))


def test_ideal_joint_unchanged(rig):
    """Coaxial pipes: the two-pipe axis is the single line's to a fraction of a um."""
    up, T = exact_map(rig, {}, POSES['desired'], roll=0.2)
    two, one = extract(up, rig), extract(up, rig, SINGLE)
    assert two.axis_model == 'two_pipe' and one.axis_model == 'single_line'
    assert np.max(np.abs(two.s - one.s)[[0, 2]]) < 0.5e-6
    assert np.max(np.abs(two.s - one.s)[3:]) < 2e-6
    assert abs(two.kink) < math.radians(0.005) and two.high_low < 3e-6


def test_ovality_residual_is_the_support_function_offset(rig):
    """Both pipes oval alike: the residual is the first-order support-function offset.

    A pipe of radius R (1 + e cos 2 (theta - a)), e = ovality / 2, touches the row's
    least-depth plane (outward normal n, angle phi in the pipe's cross-section) at
    h n + h' t, h = R (1 + e cos 2 (phi - a)), h' = -2 R e sin 2 (phi - a), t = dn/dphi;
    the model (radius R behind the contact point) puts the axis at
    R e (cos 2 (phi - a) n - 2 sin 2 (phi - a) t) from the truth. The direction and the
    seam keep no ovality bias.
    """
    ov, a = 0.006, 0.4
    up, T = exact_map(rig, {'ovality': ov, 'ovality_angle': a, 'ovality_angle_b': a},
                      POSES['u=w=0'])
    res = extract(up, rig)
    assert res.valid and res.axis_model == 'two_pipe', res.reason
    ex, ey, ez, ang = errors(res, T)
    # n: the camera's -z (the least-depth direction at w = 0) in the pipe frame
    n = T[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    phi = math.atan2(n[1], n[0])
    n = np.array([math.cos(phi), math.sin(phi), 0.0])
    t = np.array([-math.sin(phi), math.cos(phi), 0.0])
    e = 0.5 * ov
    E = R_PIPE * e * (math.cos(2 * (phi - a)) * n - 2.0 * math.sin(2 * (phi - a)) * t)
    E_cam = T[:3, :3] @ E
    # first order: 10 % of the tangential amplitude 2 R e, 5 % of the normal one R e
    assert ex == pytest.approx(E_cam[0], abs=0.2 * R_PIPE * e + 3e-6)
    assert ez == pytest.approx(E_cam[2], abs=0.05 * R_PIPE * e + 3e-6)
    assert ang < math.radians(2e-3) and abs(ey) < 10e-6


def test_fallback_to_single_line_with_reason(rig):
    """One pipe barely in view: the single line stands, and the result says why."""
    # the seam near the top of the image: pipe A shows few rows
    up, T = exact_map(rig, JOINTS['kink'], (0.05, -0.085, 0.45, 0.0, 0.0))
    strict = ExtractionParams(axis_model=AxisModelParams(min_rows=100000))
    res = extract(up, rig, strict)
    assert res.valid, res.reason
    assert res.axis_model == 'single_line'
    assert 'generatrix rows' in res.axis_model_reason
    assert res.pipe_axes == () and math.isnan(res.kink)
    single = extract(up, rig, SINGLE)
    np.testing.assert_allclose(res.s, single.s, atol=1e-12)
    assert single.axis_model_reason == ''


def test_bisector_of_symmetric_axes_is_their_mean():
    """Two axes placed as slvs_sim places a joint's: the bisector is the pipe frame."""
    ref = Axis(0.01, 0.4, 0.2, -0.1)
    P, d = ref.point, ref.direction
    perp = np.cross(d, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    k = math.radians(0.4)
    lat = np.cross(d, perp)
    da = math.cos(k / 2) * d - math.sin(k / 2) * lat
    db = math.cos(k / 2) * d + math.sin(k / 2) * lat
    S = P + 0.03 * d
    a = Axis.from_point_direction(S - 0.2e-3 * perp, da)
    b = Axis.from_point_direction(S + 0.2e-3 * perp, db)
    got, kink, hl = bisector_axis(a, b, S)
    np.testing.assert_allclose(got.as_array(), ref.as_array(), atol=1e-12)
    assert kink == pytest.approx(k, rel=1e-9) and hl == pytest.approx(0.4e-3, rel=1e-9)


def test_axis_model_params_refused_with_a_sentence():
    with pytest.raises(ValueError, match='model'):
        AxisModelParams(model='three_pipes')
    with pytest.raises(ValueError, match='seam_margin'):
        AxisModelParams(seam_margin=-1.0)
    assert TwoPipeResult(Axis(0, 0.4, 0, 0), 'single_line').reason == ''


@pytest.mark.parametrize('second', ['elsewhere', 'invalid'])
def test_seam_not_found_again_on_the_reference_axis_falls_back(rig, monkeypatch, second):
    """The seam on the reference axis must be the band the pipes were split at."""
    import slvs_phase.extraction as ex
    from slvs_phase.seam import SeamResult
    up, T = exact_map(rig, JOINTS['kink'], POSES['initial'])
    real, calls = ex.find_seam, []

    def find_seam(up, geom, axis, *args, **kw):
        res = real(up, geom, axis, *args, **kw)
        calls.append(axis)
        if len(calls) == 2 and second == 'elsewhere':
            res.point = res.point + 0.005 * axis.direction
        elif len(calls) == 2:
            res = SeamResult(np.full(3, np.nan), math.nan, False, 'no gap found', 0)
        return res

    monkeypatch.setattr(ex, 'find_seam', find_seam)
    res = extract(up, rig)
    assert len(calls) == 2 and res.valid and res.axis_model == 'single_line'
    assert ('mm from the one the pipes were split at' if second == 'elsewhere'
            else 'no seam on the two-pipe reference axis') in res.axis_model_reason
    monkeypatch.setattr(ex, 'find_seam', real)
    np.testing.assert_allclose(res.s, extract(up, rig, SINGLE).s, atol=1e-12)
