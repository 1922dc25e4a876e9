"""Integration, variant (b): every node in its own process, through EGM.

egm_bridge and the EGM controller emulator; the path optimizer started as a user starts it,
killed and resumed.
"""

import os
import signal
import subprocess

import numpy as np
import pytest
from slvs_bringup import path_io
from slvs_bringup.rapid_io import parse_robtarget
from slvs_bringup.result_store import PointResultStore
from slvs_bringup.simrun import SimRun
from slvs_bringup.testing import executable_path, wait_until


@pytest.fixture(scope='module')
def egm_run(tmp_path_factory):
    run = SimRun('sim_egm', tmp_path_factory.mktemp('egm'), n_points=2, seed=4,
                 camera_binning=4, log=lambda *a, **k: None)
    run.start()
    try:
        run.teach()
        yield run
    finally:
        codes = run.close()
        assert all(c == 0 for c in codes.values()), (codes, run.supervisor.forced_stops)


@pytest.mark.process
def test_one_path_point_converges_through_egm(egm_run, tmp_path):
    store = PointResultStore(tmp_path / 'points', egm_run.path.fingerprint(), 2)
    rec = egm_run.optimizer(store, out=lambda *a, **k: None).run_point(1)
    assert rec['converged'], rec['message']
    rows, _ = egm_run.evaluate(store.results())
    assert rows[1]['olp_distance'] > 0.5e-3
    assert rows[1]['corrected_distance'] < 0.1 * rows[1]['olp_distance']
    assert rows[1]['corrected_angle'] < 0.1 * rows[1]['olp_angle']
    # the emulated RAPID program stored what the robot reached (CRobT with the tool)
    np.testing.assert_allclose(np.asarray(rec['world_T_e'])[:3, 3],
                               np.asarray(rec['olp_world_T_e'])[:3, 3], atol=5e-3)


@pytest.mark.process
def test_killed_path_run_resumes_without_redoing_or_losing_points(egm_run, tmp_path):
    path_file = tmp_path / 'path.yaml'
    path_io.save_path(path_file, egm_run.path)
    out = tmp_path / 'out'
    cmd = [executable_path('slvs_bringup', 'path_optimizer'), '--path', str(path_file),
           '--out', str(out), '--rig', os.path.join(egm_run.run_dir, 'rig_nominal.yaml'),
           '--cell', 'sim_egm', '--cell-rig', os.path.join(egm_run.run_dir, 'rig_true.yaml')]
    first = out / 'points' / 'point_0000.json'
    with open(tmp_path / 'run1.log', 'w') as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            wait_until(lambda: first.exists() or proc.poll() is not None, 240.0,
                       what='the first point on disk')
            assert proc.poll() is None, (tmp_path / 'run1.log').read_text()
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    stored = first.read_bytes()
    assert not (out / 'points' / 'point_0001.json').exists()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout + done.stderr
    assert 'resuming at point 2 of 2 (1 done)' in done.stdout
    assert 'point 1/2' not in done.stdout           # point 1 was not redone
    assert first.read_bytes() == stored
    store = PointResultStore(out / 'points', egm_run.path.fingerprint(), 2)
    results = store.results()
    assert [r['index'] for r in results] == [0, 1] and all(r['converged'] for r in results)
    rows, summary = egm_run.evaluate(results)
    assert summary['improvement']['distance'] > 0.9
    text = (out / 'SLVS_CorrectedPath.mod').read_text()
    for r in results:
        rt = text.split(f'CONST robtarget p_{r["name"]} := ')[1].split(';')[0]
        np.testing.assert_allclose(parse_robtarget(rt),
                                   np.asarray(r['world_T_e']) @ egm_run.e_T_t, atol=1e-6)
    assert len((out / 'corrected_path.csv').read_text().splitlines()) == 3
