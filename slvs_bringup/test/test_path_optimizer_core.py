"""The path optimizer's sequence with fake cell and servo (no ROS): resume, RAPID handshake."""

import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from slvs_bringup import path_io, rapid
from slvs_bringup.cells import CellError, RapidCell
from slvs_bringup.evaluation import default_world_T_pipe
from slvs_bringup.path_optimizer import callback_logger, PathOptimizer, write_corrected_path
from slvs_bringup.rapid_io import parse_robtarget
from slvs_bringup.result_store import PointResultStore
from slvs_phase.geometry import make_pose
from slvs_phase.torch_pose import torch_pose_on_pipe


class FakeServo:
    """Converges at once; raises at point `crash_at` (to emulate a kill)."""

    def __init__(self, crash_at=None):
        self.crash_at = crash_at
        self.calls = 0

    def servo(self, desired, *tol, timeout=0, on_feedback=None):
        if self.crash_at is not None and self.calls == self.crash_at:
            raise KeyboardInterrupt
        self.calls += 1
        fb = SimpleNamespace(iteration=1, error=[1e-3] * 5, twist=SimpleNamespace(
            linear=SimpleNamespace(x=0, y=0, z=0), angular=SimpleNamespace(x=0, y=0, z=0)))
        on_feedback(fb)
        res = SimpleNamespace(converged=True, iterations=3, final_error=[1e-6] * 5,
                              message='')
        return res, [(0.0, fb)], 4


class FakeCell:
    """Moves perfectly; the "reached" pose is the target shifted by 1 mm in x."""

    def __init__(self):
        self.visited = []
        self.last = None

    def move_to(self, k, T):
        self.visited.append(k)
        self.last = np.asarray(T).copy()

    def finish(self, k):
        T = self.last.copy()
        T[0, 3] += 1e-3
        return T

    def close(self):
        pass


def _path(n=5):
    p = path_io.circumferential_path(n, math.radians(5))
    p.world_T_pipe = default_world_T_pipe()
    return p


def test_killed_run_resumes_at_first_unfinished_point_and_loses_none(tmp_path):
    path = _path(5)
    e_T_t = make_pose(None, (0, 0, 0.45))
    d = tmp_path / 'points'
    store = PointResultStore(d, path.fingerprint(), len(path))
    cell = FakeCell()
    opt = PathOptimizer(path, e_T_t, cell, FakeServo(crash_at=3), store,
                        log=callback_logger(lambda text: None))
    with pytest.raises(KeyboardInterrupt):
        opt.run()
    assert store.done_indices() == [0, 1, 2]
    before = {k: (d / f'point_{k:04d}.json').read_bytes() for k in range(3)}
    cell2 = FakeCell()
    lines = []
    store2 = PointResultStore(d, path.fingerprint(), len(path))
    PathOptimizer(path, e_T_t, cell2, FakeServo(), store2,
                  log=callback_logger(lines.append)).run()
    assert cell2.visited == [3, 4]
    assert any('resuming at point 4 of 5 (3 done)' in s for s in lines)
    assert {k: (d / f'point_{k:04d}.json').read_bytes() for k in range(3)} == before
    res = store2.results()
    assert [r['index'] for r in res] == list(range(5))
    for k, r in enumerate(res):
        target = path.world_T_pipe @ path[k].pipe_T_t @ np.linalg.inv(e_T_t)
        np.testing.assert_allclose(r['olp_world_T_e'], target)
        np.testing.assert_allclose(np.asarray(r['world_T_e'])[0, 3], target[0, 3] + 1e-3)
    files = write_corrected_path(tmp_path, res, e_T_t)
    with open(files['csv']) as f:
        assert f.read().count('\n') == 6
    with open(files['rapid']) as f:
        text = f.read()
    assert text.count('CONST robtarget p_p0') == 5
    T0 = np.asarray(res[0]['world_T_e']) @ e_T_t
    m = text.split('CONST robtarget p_p000 := ')[1].split(';')[0]
    np.testing.assert_allclose(parse_robtarget(m), T0, atol=1e-6)


class FakeRapid:
    """The RAPID program SLVS_PathOpt on an in-memory variable table (no robot, no ROS)."""

    def __init__(self, poses):
        self.vars = {'nSlvsPoint': '0', 'bSlvsGo': 'FALSE', 'bSlvsAtPoint': 'FALSE',
                     'bSlvsConverged': 'FALSE', 'bSlvsStored': 'FALSE', 'pSlvsReached': ''}
        self.poses = poses
        self.error = None
        self.cond = threading.Condition()
        self.log = []
        self.thread = threading.Thread(target=self.program, daemon=True)
        self.thread.start()

    def get(self, v):
        with self.cond:
            return self.vars[v]

    def set(self, v, value):  # noqa: A003
        with self.cond:
            self.vars[v] = value
            self.cond.notify_all()

    def wait_for(self, v, value, timeout):
        with self.cond:
            return self.cond.wait_for(lambda: self.vars[v] == value, timeout)

    def program(self):
        with self.cond:
            while True:
                self.cond.wait_for(lambda: self.vars['bSlvsGo'] == 'TRUE')
                self.vars['bSlvsGo'] = 'FALSE'
                k = int(self.vars['nSlvsPoint'])
                if k == 0:
                    return
                self.log.append(('MoveL', k))
                self.vars['bSlvsStored'] = 'FALSE'
                self.vars['bSlvsAtPoint'] = 'TRUE'
                self.cond.wait_for(lambda: self.vars['bSlvsConverged'] == 'TRUE')
                self.vars['pSlvsReached'] = rapid.robtarget_literal(self.poses[k - 1])
                self.vars['bSlvsAtPoint'] = 'FALSE'
                self.vars['bSlvsConverged'] = 'FALSE'
                self.vars['bSlvsStored'] = 'TRUE'
                self.cond.notify_all()


def test_rapid_cell_handshake_returns_the_stored_flange_pose():
    e_T_t = make_pose(None, (0.0, 0.01, 0.45))
    rng = np.random.default_rng(1)
    tcp = []
    for _ in range(3):
        T = torch_pose_on_pipe(rng.uniform(-1, 1), 0.05)
        T[:3, 3] += rng.normal(scale=0.2, size=3)
        tcp.append(T)
    fake = FakeRapid(tcp)
    cell = RapidCell(fake, e_T_t, timeout=5.0)
    for k in range(3):
        cell.move_to(k, None)
        assert fake.get('bSlvsAtPoint') == 'TRUE'
        world_T_e = cell.finish(k)
        np.testing.assert_allclose(world_T_e @ e_T_t, tcp[k], atol=2e-6)
    cell.close()
    fake.set('bSlvsGo', 'TRUE')
    fake.thread.join(5.0)
    assert fake.log == [('MoveL', 1), ('MoveL', 2), ('MoveL', 3)]
    assert not fake.thread.is_alive()


def test_rapid_cell_times_out_with_a_reason():
    class Dead:
        error = None

        def get(self, v):
            return 'FALSE'

        def set(self, v, value):  # noqa: A003
            pass

        def wait_for(self, v, value, timeout):
            return False
    with pytest.raises(CellError, match='bSlvsAtPoint'):
        RapidCell(Dead(), np.eye(4), timeout=0.2).move_to(0, None)
    with pytest.raises(ValueError, match='robtarget'):
        parse_robtarget('[1,2,3]')
