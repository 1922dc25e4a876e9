"""Evaluation maths and the report folder (pure, no ROS)."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_bringup import evaluation as ev
from slvs_bringup import path_io, report
from slvs_phase.features import features_from_pose


def test_line_measures_known_geometry():
    # torch axis along -z through (0.003, 0.0, 0.2); pipe axis along y through the origin
    d, a, s = ev.line_measures([0.003, 0.0, 0.2], [0, 0, -1], [0, 0, 0], [0, 1, 0])
    assert d == pytest.approx(0.003) and a == pytest.approx(0.0) and s == pytest.approx(0.0)
    # tilt the torch by 2 deg towards +y, shift the seam 1 mm along the axis
    tilt = math.radians(2.0)
    dt = [0.0, math.sin(tilt), -math.cos(tilt)]
    d, a, s = ev.line_measures([0.0, 0.001, 0.2], dt, [0, 0, 0], [0, 1, 0])
    assert a == pytest.approx(tilt, abs=1e-12)
    assert d == pytest.approx(0.0, abs=1e-12)
    # foot of the common perpendicular on the pipe axis: where the torch line meets y axis
    assert s == pytest.approx(0.001 + 0.2 * math.tan(tilt), abs=1e-12)
    # parallel lines: plain distance
    d, a, _ = ev.line_measures([0.0, 0.004, 0.0], [1, 0, 0], [0, 0, 0], [1, 0, 0])
    assert d == pytest.approx(0.004) and a == pytest.approx(math.pi / 2)


def test_line_distance_matches_brute_force():
    rng = np.random.default_rng(7)
    for _ in range(20):
        p1, d1, p2, d2 = rng.normal(size=(4, 3))
        d, _, _ = ev.line_measures(p1, d1, p2, d2)
        t = np.linspace(-20, 20, 2001)
        a = p1 + t[:, None] * d1 / np.linalg.norm(d1)
        # for each point of line 1, its distance to line 2
        b = d2 / np.linalg.norm(d2)
        r = a - p2
        dist = np.linalg.norm(r - (r @ b)[:, None] * b, axis=1)
        assert d <= dist.min() + 1e-12
        assert d == pytest.approx(dist.min(), abs=1e-3)


def test_features_from_pose_conventions():
    # the paper's desired features from an explicit pose
    d = np.array([0.8, 1.0, 1.0]) / np.linalg.norm([0.8, 1.0, 1.0])
    x = np.cross([0, 0, 1.0], d)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(d, x), d])
    T[:3, 3] = [0.05, 0.0, 0.45]
    np.testing.assert_allclose(features_from_pose(T), [0.05, 0, 0.45, 0.8, 1.0])
    # sliding the seam point along the axis changes y_s only
    T2 = T.copy()
    T2[:3, 3] += 0.01 * d
    s2 = features_from_pose(T2)
    np.testing.assert_allclose(s2[[0, 2, 3, 4]], [0.05, 0.45, 0.8, 1.0], atol=1e-12)
    assert s2[1] == pytest.approx(0.01 * d[1])


def test_inject_errors_exact_magnitudes_and_seeded():
    nom = ev.Scenario()
    m = ev.ErrorMagnitudes()
    a, b = ev.inject_errors(nom, m, 11), ev.inject_errors(nom, m, 11)
    np.testing.assert_array_equal(a.world_T_pipe_true, b.world_T_pipe_true)
    dT = np.linalg.inv(nom.world_T_pipe_nominal) @ a.world_T_pipe_true
    assert np.linalg.norm(a.world_T_pipe_true[:3, 3] - nom.world_T_pipe_nominal[:3, 3]) \
        == pytest.approx(m.pipe_position)
    assert np.linalg.norm(Rotation.from_matrix(dT[:3, :3]).as_rotvec()) \
        == pytest.approx(m.pipe_angle)
    assert abs(a.radius_true - nom.radius_nominal) == pytest.approx(m.pipe_radius)
    assert abs(a.rig_true.camera.fx / nom.rig_nominal.camera.fx - 1) \
        == pytest.approx(m.focal_relative)
    assert a.rig_nominal is nom.rig_nominal
    assert ev.Scenario.from_dict(a.to_dict()).radius_true == a.radius_true
    c = ev.inject_errors(nom, m, 12)
    assert not np.allclose(c.world_T_pipe_true, a.world_T_pipe_true)


def test_offline_program_errors_follow_injection_and_perfect_path_is_zero():
    nom = ev.Scenario()
    path = path_io.circumferential_path(8, math.radians(5), start=math.radians(-17.5))
    dist, ang = [], []
    for seed in range(40):
        sc = ev.inject_errors(nom, ev.ErrorMagnitudes(), seed)
        olp = [ev.flange_target(sc.world_T_pipe_nominal, p.pipe_T_t, sc.rig_nominal.e_T_t)
               for p in path]
        ideal = [ev.flange_target(sc.world_T_pipe_true, p.pipe_T_t, sc.rig_true.e_T_t)
                 for p in path]
        summ = ev.summarize(ev.evaluate_points(sc, olp, ideal))
        assert summ['corrected']['distance']['max'] < 1e-12
        assert summ['corrected']['angle']['max'] < 1e-9
        assert summ['improvement']['distance'] == pytest.approx(1.0)
        dist.append(summ['olp']['distance']['mean'])
        ang.append(summ['olp']['angle']['mean'])
    # errors of the order of the injected ones (1 mm + 0.5 mm tool, 1 deg + 0.3 deg tool)
    assert 0.3e-3 < np.mean(dist) < 1.5e-3
    assert math.radians(0.3) < np.mean(ang) < math.radians(1.3)


def test_report_folder(tmp_path):
    rows = [{'olp_distance': 1.2e-3, 'olp_angle': math.radians(1.0), 'olp_seam': 0.0,
             'corrected_distance': 1e-4 * k, 'corrected_angle': math.radians(0.05),
             'corrected_seam': 2e-5} for k in range(1, 4)]
    names = ['p0', 'p1', 'p2']
    summ = ev.summarize(rows)
    n = 30
    trace = {'t': list(np.arange(n) * 0.2), 'error': np.outer(0.8 ** np.arange(n), [1e-3] * 5),
             'twist': np.zeros((n, 6)), 'position': np.cumsum(np.ones((n, 3)) * 1e-4, 0)}
    out = report.write_report(tmp_path / 'rep', names, rows, summ, trace, 'p1',
                              meta={'variant': 'sim_egm'})
    for k in ('json', 'markdown', 'bars', 'convergence'):
        assert (tmp_path / 'rep' / out[k].split('/')[-1]).stat().st_size > 100
    data = json.loads((tmp_path / 'rep' / 'report.json').read_text())
    assert data['summary']['olp']['distance']['mean'] == pytest.approx(1.2e-3)
    md = (tmp_path / 'rep' / 'summary.md').read_text()
    assert '| mean |' in md and '| max |' in md and 'yes' in md
    assert summ['corrected']['seam']['max'] == pytest.approx(2e-5)
    text = report.format_table(names, rows, summ)
    assert 'improvement of the mean: distance 83.3 %' in text
    # the max line: corrected distance 0.3 mm, the seam column |seam| 0.020 mm
    assert [ln.split() for ln in text.splitlines() if ln.startswith('  max')] == [
        ['max', '1.200', '1.000', '0.300', '0.050', '0.020']]
