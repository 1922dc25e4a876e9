"""Path files, RAPID module text, the resume-safe result store (pure, no ROS)."""

import json
import math
import os
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_bringup import path_io, rapid
from slvs_bringup.result_store import PointResultStore


def _rand_path(n=6, seed=3):
    rng = np.random.default_rng(seed)
    pts = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        T[:3, 3] = rng.normal(scale=0.1, size=3)
        pts.append(path_io.PathPoint(f'q{k}', rng.uniform(-3, 3), T))
    return path_io.TorchPath(pts, world_T_pipe=pts[0].pipe_T_t.copy())


@pytest.mark.parametrize('ext', ['yaml', 'csv'])
def test_path_file_round_trip(tmp_path, ext):
    path = _rand_path()
    f = tmp_path / f'path.{ext}'
    path_io.save_path(f, path)
    back = path_io.load_path(f)
    assert [p.name for p in back] == [p.name for p in path]
    for a, b in zip(path, back):
        np.testing.assert_allclose(b.pipe_T_t, a.pipe_T_t, atol=1e-12)
        assert b.angle == pytest.approx(a.angle, abs=1e-12)
    assert back.fingerprint() == path.fingerprint()
    if ext == 'yaml':
        np.testing.assert_allclose(back.world_T_pipe, path.world_T_pipe, atol=1e-12)


@pytest.mark.parametrize('ext', ['yaml', 'csv'])
def test_fingerprint_survives_a_file_round_trip(tmp_path, ext):
    # the generated poses hold -0.0 where the read-back ones hold +-1e-16: one fingerprint
    path = path_io.circumferential_path(3, tcp_axis_distance=0.01)
    path_io.save_path(tmp_path / f'p.{ext}', path)
    assert path_io.load_path(tmp_path / f'p.{ext}').fingerprint() == path.fingerprint()


def test_circumferential_path_points_torch_at_axis():
    path = path_io.circumferential_path(8, math.radians(5), tcp_axis_distance=0.06)
    for p in path:
        T = p.pipe_T_t
        # TCP at 0.06 m from the axis in the seam plane, z axis towards the axis
        assert np.hypot(T[0, 3], T[1, 3]) == pytest.approx(0.06)
        assert T[2, 3] == pytest.approx(0.0)
        np.testing.assert_allclose(T[:3, 3] + 0.06 * T[:3, 2], 0.0, atol=1e-12)
        np.testing.assert_allclose(T[:3, 1], [0, 0, 1], atol=1e-12)
        assert math.atan2(T[1, 3], T[0, 3]) == pytest.approx(p.angle)


def test_bad_path_files_name_the_problem(tmp_path):
    f = tmp_path / 'p.csv'
    f.write_text('name,angle,x,y,z,qx,qy,qz,qw\na,0,1,2,three,0,0,0,1\n')
    with pytest.raises(ValueError, match='row 1'):
        path_io.load_path(f)
    f = tmp_path / 'p.yaml'
    f.write_text('frame: world\npoints: []\n')
    with pytest.raises(ValueError, match='pipe frame'):
        path_io.load_path(f)
    with pytest.raises(ValueError, match='extension'):
        path_io.load_path(tmp_path / 'p.txt')


def _parse_robtargets(text):
    out = {}
    pat = re.compile(r'CONST robtarget (\w+) := \[\[([^\]]*)\],\[([^\]]*)\],')
    for m in pat.finditer(text):
        out[m.group(1)] = (np.array(m.group(2).split(','), float),
                           np.array(m.group(3).split(','), float))
    return out


def test_rapid_module_round_trip():
    path = _rand_path(4)
    poses = [p.pipe_T_t for p in path]
    text = rapid.rapid_module('SlvsPath', [p.name for p in path], poses,
                              e_T_t=poses[0], comment='test\nsecond line')
    assert text.startswith('MODULE SlvsPath\n') and text.rstrip().endswith('ENDMODULE')
    assert 'CONST num nSlvsPoints := 4;' in text
    assert 'pSlvsPath{4} := [' in text and 'PERS tooldata tSlvsTorch' in text
    targets = _parse_robtargets(text)
    assert sorted(targets) == sorted('p_' + p.name for p in path)
    for p in path:
        pos_mm, q_wxyz = targets['p_' + p.name]
        np.testing.assert_allclose(pos_mm / 1000.0, p.pipe_T_t[:3, 3], atol=1e-9)
        R = Rotation.from_quat(np.r_[q_wxyz[1:], q_wxyz[0]]).as_matrix()
        np.testing.assert_allclose(R, p.pipe_T_t[:3, :3], atol=1e-5)
        assert q_wxyz[0] >= 0


def test_rapid_refuses_bad_identifiers():
    with pytest.raises(ValueError, match='RAPID identifier'):
        rapid.rapid_module('1bad', ['a'], [np.eye(4)])
    with pytest.raises(ValueError, match='RAPID identifier'):
        rapid.rapid_module('Good', ['has space'], [np.eye(4)])


def test_result_store_resumes_and_refuses_other_path(tmp_path):
    d = tmp_path / 'run'
    store = PointResultStore(d, 'fp-a', 5)
    assert store.first_unfinished() == 0
    for k in (0, 1, 3):
        store.save(k, {'converged': True, 'value': k})
    # a stray temp file of an interrupted write is not a result
    (d / '.point_0002.json.xyz').write_text('{"trunc')
    again = PointResultStore(d, 'fp-a', 5)
    assert again.done_indices() == [0, 1, 3]
    assert again.first_unfinished() == 2
    assert again.load(3)['value'] == 3 and again.load(2) is None
    with pytest.raises(ValueError, match='another path'):
        PointResultStore(d, 'fp-b', 5)
    fresh = PointResultStore(d, 'fp-b', 5, restart=True)
    assert fresh.done_indices() == []
    with open(os.path.join(d, 'run.json')) as f:
        assert json.load(f)['path_fingerprint'] == 'fp-b'
    with pytest.raises(ValueError, match='outside'):
        fresh.save(5, {})
