"""Calibration workflow against the simulator's truth (realistic noise, 640 x 512).

Realistic simulation: 8-bit camera, read noise 2 DN, shot noise (40 e-/DN), 0.7 px
Gaussian lens blur, 4 x 4 supersampled board, camera and projector plumb_bob distortion,
a non-parallel p_T_c. Camera 640 x 512 (the GO-5000 binned 4 x 4, fx = 800 px) for CI
time; bench/bench_calibration.py runs 1280 x 1024.
"""

import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from slvs_phase.calibrate import hand_eye as he
from slvs_phase.calibrate.board import Board
from slvs_phase.calibrate.capture import Capture, CaptureWriter
from slvs_phase.calibrate.checks import DegenerateSetError
from slvs_phase.calibrate.rig import analyse_view, calibrate_rig
from slvs_phase.calibrate.workflow import run_hand_eye, run_rig
from slvs_phase.calibration import default_rig, load_rig, save_rig
from slvs_phase.geometry import make_pose
from slvs_phase.patterns import calibration_sequence

sim_target = pytest.importorskip('slvs_sim.target')

# rendering 20 views x 42 frames takes ~2 min on an idle core (much longer under load)
pytestmark = pytest.mark.timeout(3000)

N_VIEWS = 20
N_POSES = 12


B_T_TARGET = make_pose(Rotation.from_euler('xyz', [180, 0, 10], degrees=True).as_matrix(),
                       (0.8, 0.1, 0.2))


def true_rig(binning=4):
    """The simulated truth: distortion on both, a tilted p_T_c, a rotated hand-eye."""
    r = default_rig(binning=binning)
    r.camera.dist = np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0])
    r.projector.dist = np.array([0.02, -0.01, 0.0002, 0.0001, 0.0])
    r.p_T_c = make_pose(Rotation.from_euler('xyz', [0.5, -3.0, 0.3], degrees=True).as_matrix(),
                        (0.1, 0.002, -0.003))
    r.e_T_c = make_pose(Rotation.from_euler('xyz', [1.0, -2.0, 90.5], degrees=True).as_matrix(),
                        (-0.05, 0.01, 0.02))
    return r


def angle_deg(A, B):
    D = np.linalg.inv(A) @ B
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(D[:3, :3]).as_rotvec())))


@pytest.fixture(scope='module')
def session(tmp_path_factory):
    truth = true_rig()
    board = Board()
    seq = calibration_sequence()
    r = sim_target.TargetRenderer(truth, board)
    folder = tmp_path_factory.mktemp('cal') / 'rig_capture'
    w = CaptureWriter(folder, 'rig', board, seq)
    views = []
    poses = sim_target.random_board_poses(board, N_VIEWS, seed=1)
    for k, fr in enumerate(sim_target.simulate_rig_views(r, seq, poses, seed=2)):
        name = w.add_view(fr)
        views.append(analyse_view(name, fr, board, seq))
    w.close()
    res = calibrate_rig(views, board, default_rig(binning=4))
    return truth, board, seq, r, folder, views, res


def test_rig_recovers_the_truth(session):
    """Issue 14's figures, in the realistic simulated world of the module docstring."""
    truth, _, _, _, _, _, res = session
    c, p = res.rig.camera, res.rig.projector
    assert abs(c.fx / truth.camera.fx - 1) <= 5e-4 and abs(c.fy / truth.camera.fy - 1) <= 5e-4
    assert abs(c.cx - truth.camera.cx) <= 0.5 and abs(c.cy - truth.camera.cy) <= 0.5
    assert abs(p.fx / truth.projector.fx - 1) <= 1e-3
    assert abs(p.fy / truth.projector.fy - 1) <= 1e-3
    # measured (seeds as here): p_T_c 0.015 mm / 0.0013 deg, RMS 0.020 / 0.011 px
    assert 1000 * np.linalg.norm(res.rig.p_T_c[:3, 3] - truth.p_T_c[:3, 3]) <= 0.05
    assert angle_deg(truth.p_T_c, res.rig.p_T_c) <= 0.01
    assert res.camera_rms <= 0.1
    assert res.projector_rms <= 0.1


def test_hand_eye_with_the_calibrated_camera(session, tmp_path):
    truth, board, _, r, _, _, res = session
    b_T_target = B_T_TARGET
    poses = sim_target.random_board_poses(board, N_POSES, seed=5, tilt_deg=30.0)
    w = CaptureWriter(tmp_path / 'he', 'hand_eye', board, calibration_sequence())
    for white, b_T_e in sim_target.simulate_hand_eye_views(r, truth.e_T_c, b_T_target, poses,
                                                           seed=6):
        w.add_view(white, b_T_e)
    w.close()
    rig_yaml = tmp_path / 'rig.yaml'
    save_rig(res.rig, rig_yaml)
    out = run_hand_eye(tmp_path / 'he', load_rig(rig_yaml), tmp_path / 'rig_he.yaml',
                       tmp_path / 'report')
    e = out.e_T_c
    assert 1000 * np.linalg.norm(e[:3, 3] - truth.e_T_c[:3, 3]) < 0.1
    assert angle_deg(truth.e_T_c, e) < 0.05
    assert os.path.exists(tmp_path / 'report' / 'hand_eye_report.yaml')
    np.testing.assert_allclose(load_rig(tmp_path / 'rig_he.yaml').e_T_c, e, atol=1e-9)
    cap = Capture(tmp_path / 'he')
    views = [he.analyse_view(n, cap.frames(n)[0], cap.poses[n], board, res.rig.camera)
             for n in cap.views]
    for m in ('park', 'daniilidis'):
        o = he.calibrate_hand_eye(views, board, res.rig.camera, m)
        assert 1000 * np.linalg.norm(o.e_T_c[:3, 3] - truth.e_T_c[:3, 3]) < 0.1


def test_replay_from_the_saved_capture_is_bit_for_bit(session, tmp_path):
    """The capture folder replayed gives the YAML of the live calibration, byte for byte."""
    _, _, _, _, folder, _, res = session
    save_rig(res.rig, tmp_path / 'live.yaml')
    run_rig(folder, default_rig(binning=4), tmp_path / 'replay.yaml', tmp_path / 'rep')
    assert (tmp_path / 'replay.yaml').read_bytes() == (tmp_path / 'live.yaml').read_bytes()
    assert os.path.exists(tmp_path / 'rep' / 'rig_report.yaml')


def test_degenerate_sets_stop_with_what_to_add(session):
    _, board, _, _, _, views, _ = session
    with pytest.raises(DegenerateSetError, match='more'):
        calibrate_rig(views[:4], board, default_rig(binning=4))
    from slvs_phase.calibrate.checks import check_view_spread
    with pytest.raises(DegenerateSetError, match='parallel'):
        check_view_spread([np.eye(3)] * 10, 8)
    with pytest.raises(DegenerateSetError, match='one axis'):
        he.check_motion([make_pose(Rotation.from_euler('z', a, degrees=True).as_matrix())
                         for a in range(0, 100, 10)])
