"""Calibration capture through the running graph (issue 14), at process level.

sim_camera (`scene: board`, the 640 x 512 rig of default_rig(4)) and the trigger_driver
(sim backend) run as the installed executables, the way `./slvs run` starts them; the
`calibrate capture` command places the camera for each view (`--robot sim_camera`:
sim/set_camera_pose), captures the calibration sequence through the capture service and
writes the capture folder. Checked against the offline route (`calibrate simulate`:
slvs_sim.target rendering the same board poses): noise-free frames equal to the DN, and
the board corners and their projector coordinates the offline analysis finds in the live
folder within 0.05 camera px / 0.15 projector px of the truth (largest error over the
corners; slvs_sim.target.TargetRenderer.corner_truth), and within 0.005 / 0.01 px of what
it finds in the offline folder.
"""

import os

import numpy as np
import pytest
from slvs_bringup import calibrate
from slvs_bringup.testing import NodeProcess
from slvs_phase.calibrate.board import Board
from slvs_phase.calibrate.capture import Capture, CaptureWriter
from slvs_phase.calibrate.rig import analyse_view
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.patterns import calibration_sequence
from slvs_sim import target

VIEWS = 3
SEED = 4


def _graph(rig_file, noise):
    sim = NodeProcess('slvs_sim', 'sim_camera', params={
        'rig_file': rig_file, 'scene': 'board', 'noise': noise, 'seed': 1,
        'initial_pose_from': 'camera_pose',
        'initial_camera_pose': [0.9, 0.2, 0.65, 1.0, 0.0, 0.0, 0.0]})
    drv = NodeProcess('slvs_phase', 'trigger_driver', params={
        'timing.frame_timeout': 30.0, 'timing.max_retries': 1})
    return sim, drv


def _corners_vs_truth(folder, renderer, c_T_targets):
    """Largest camera and projector corner errors (px) of the offline analysis."""
    cap = Capture(folder)
    cam_err, proj_err, n = 0.0, 0.0, 0
    for name, T in zip(cap.views, c_T_targets):
        v = analyse_view(name, cap.frames(name), cap.board, cap.sequence)
        assert v.used, f'{name}: {v.reason}'
        cam, proj = renderer.corner_truth(T)
        lit = np.all(np.isfinite(v.projector_px), axis=1)
        assert lit.sum() >= 20
        cam_err = max(cam_err, float(np.abs(v.camera_px - cam[v.ids]).max()))
        proj_err = max(proj_err, float(np.abs(v.projector_px[lit] - proj[v.ids][lit]).max()))
        n += len(v.ids)
    return cam_err, proj_err, n


@pytest.mark.process
def test_live_rig_capture_matches_the_offline_simulation(tmp_path, capsys):
    rig = default_rig(4)
    rig_file = str(tmp_path / 'rig.yaml')
    save_rig(rig, rig_file)
    board = Board()
    c_T_targets = target.random_board_poses(board, VIEWS, seed=SEED)
    out = str(tmp_path / 'live')
    sim, drv = _graph(rig_file, noise=False)
    with sim, drv:
        code = calibrate.main(['capture', 'rig', '--out', out, '--views', str(VIEWS),
                               '--robot', 'sim_camera', '--rig', rig_file,
                               '--seed', str(SEED), '--timeout', '120'])
        printed = capsys.readouterr()
        assert code == 0, printed.err + sim.output() + drv.output()
    lines = [ln for ln in printed.out.splitlines() if ln.startswith('[')]
    assert len(lines) == VIEWS and all('corners' in ln and 'lit' in ln for ln in lines), \
        printed.out
    assert not os.path.exists(out + '.partial')
    cap = Capture(out)
    assert cap.kind == 'rig' and len(cap.views) == VIEWS
    assert cap.sequence == calibration_sequence()
    # the same board poses rendered offline, noise-free
    ref = target.TargetRenderer(rig, board, noise=None)
    offline = str(tmp_path / 'offline')
    w = CaptureWriter(offline, 'rig', board, calibration_sequence())
    for name, frames in zip(cap.views, target.simulate_rig_views(
            ref, calibration_sequence(), c_T_targets)):
        live = cap.frames(name).astype(int)
        diff = np.abs(live - frames.astype(int))
        # the pose went through a PoseStamped (quaternion): a sub-ray on a texel edge
        # may flip, nothing else
        assert diff.mean() < 0.01 and np.mean(diff > 1) < 1e-4, (name, diff.mean(),
                                                                 diff.max())
        w.add_view(frames)
    w.close()
    live_err = _corners_vs_truth(out, ref, c_T_targets)
    off_err = _corners_vs_truth(offline, ref, c_T_targets)
    print(f'corner errors vs truth, max over {live_err[2]} corners: live camera '
          f'{live_err[0]:.4f} px, projector {live_err[1]:.4f} px; offline '
          f'{off_err[0]:.4f} / {off_err[1]:.4f} px')
    assert live_err[0] < 0.05 and live_err[1] < 0.15
    assert abs(live_err[0] - off_err[0]) < 0.005 and abs(live_err[1] - off_err[1]) < 0.01


@pytest.mark.process
def test_live_hand_eye_capture_records_the_flange_poses(tmp_path, capsys):
    rig = default_rig(4)
    rig_file = str(tmp_path / 'rig.yaml')
    save_rig(rig, rig_file)
    board = Board()
    w_T_board = calibrate_live_pose(target.SIM_W_T_BOARD)
    want = target.flange_poses_for_views(target.random_board_poses(board, 2, seed=SEED),
                                         w_T_board, rig.e_T_c)
    out = str(tmp_path / 'he')
    sim, drv = _graph(rig_file, noise=True)
    with sim, drv:
        code = calibrate.main(['capture', 'hand_eye', '--out', out, '--views', '2',
                               '--robot', 'sim_camera', '--rig', rig_file,
                               '--seed', str(SEED), '--timeout', '120'])
        printed = capsys.readouterr()
        assert code == 0, printed.err + sim.output() + drv.output()
    cap = Capture(out)
    assert cap.kind == 'hand_eye' and len(cap.views) == 2
    for name, T in zip(cap.views, want):
        np.testing.assert_allclose(cap.poses[name], T, atol=1e-6)
        assert cap.frames(name).shape == (1, 512, 640)
    assert sum('corners' in ln for ln in printed.out.splitlines()) == 2


def true_rig():
    """A distorted rig with a tilted p_T_c (slvs_phase/test/test_calibrate_sim.py's truth)."""
    from scipy.spatial.transform import Rotation
    from slvs_phase.geometry import make_pose
    r = default_rig(4)
    r.camera.dist = np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0])
    r.projector.dist = np.array([0.02, -0.01, 0.0002, 0.0001, 0.0])
    r.p_T_c = make_pose(Rotation.from_euler('xyz', [0.5, -3.0, 0.3], degrees=True).as_matrix(),
                        (0.1, 0.002, -0.003))
    return r


@pytest.mark.process
def test_live_rig_calibration_recovers_the_truth(tmp_path, capsys):
    """Issue 14's tolerances from 15 views captured live (simulation, default noise).

    sim_camera renders a distorted 640 x 512 truth with its default read and shot noise;
    `calibrate capture rig --calibrate` starts from the nominal default_rig(4).
    """
    from scipy.spatial.transform import Rotation
    from slvs_phase.calibration import load_rig
    truth = true_rig()
    truth_file = str(tmp_path / 'truth.yaml')
    save_rig(truth, truth_file)
    nominal_file = str(tmp_path / 'nominal.yaml')
    save_rig(default_rig(4), nominal_file)
    out, rig_out = str(tmp_path / 'live'), str(tmp_path / 'rig.yaml')
    sim, drv = _graph(truth_file, noise=True)
    with sim, drv:
        code = calibrate.main(['capture', 'rig', '--out', out, '--views', '15',
                               '--robot', 'sim_camera', '--rig', truth_file, '--seed', '1',
                               '--timeout', '120', '--calibrate', rig_out,
                               '--nominal', nominal_file, '--report', str(tmp_path / 'rep')])
        printed = capsys.readouterr()
        assert code == 0, printed.err + printed.out + sim.output() + drv.output()
    res = load_rig(rig_out)
    c, p = res.camera, res.projector
    D = np.linalg.inv(truth.p_T_c) @ res.p_T_c
    figures = {'camera_f': max(abs(c.fx / truth.camera.fx - 1), abs(c.fy / truth.camera.fy - 1)),
               'camera_c_px': max(abs(c.cx - truth.camera.cx), abs(c.cy - truth.camera.cy)),
               'projector_f': max(abs(p.fx / truth.projector.fx - 1),
                                  abs(p.fy / truth.projector.fy - 1)),
               'p_T_c_mm': 1000 * float(np.linalg.norm(res.p_T_c[:3, 3] - truth.p_T_c[:3, 3])),
               'p_T_c_deg': float(np.degrees(np.linalg.norm(
                   Rotation.from_matrix(D[:3, :3]).as_rotvec())))}
    print('live calibration vs truth:', {k: f'{v:.3g}' for k, v in figures.items()})
    assert figures['camera_f'] <= 5e-4 and figures['camera_c_px'] <= 0.5
    assert figures['projector_f'] <= 1e-3
    assert figures['p_T_c_mm'] <= 0.05 and figures['p_T_c_deg'] <= 0.01


@pytest.mark.process
@pytest.mark.parametrize('world', ['', 'realistic'])
def test_live_hand_eye_capture_through_the_egm_robot_emulator(tmp_path, capsys, world):
    """--robot sim_egm: MoveL on sim/move_flange, the camera follows sim/flange_pose.

    In the realistic world the camera lands near the commanded pose (robot errors,
    repeatability jitter); the capture records the pose the robot reports.
    """
    rig = default_rig(4)
    rig_file = str(tmp_path / 'rig.yaml')
    save_rig(rig, rig_file)
    board = Board()
    w_T_board = calibrate_live_pose(target.SIM_W_T_BOARD)
    want = target.flange_poses_for_views(target.random_board_poses(board, 2, seed=SEED),
                                         w_T_board, rig.e_T_c)
    from slvs_phase.ros.conversions import matrix_to_vector
    start = list(matrix_to_vector(want[1]))
    robot = NodeProcess('slvs_sim', 'sim_egm_robot', params={
        'initial_pose_from': 'flange_pose', 'initial_flange_pose': start})
    sim = NodeProcess('slvs_sim', 'sim_camera', params={
        'rig_file': rig_file, 'scene': 'board', 'noise': True, 'seed': 1,
        'motion_source': 'flange_pose', 'world': world})
    drv = NodeProcess('slvs_phase', 'trigger_driver', params={
        'timing.frame_timeout': 30.0, 'timing.max_retries': 1})
    out = str(tmp_path / 'he')
    with robot, sim, drv:
        code = calibrate.main(['capture', 'hand_eye', '--out', out, '--views', '2',
                               '--robot', 'sim_egm', '--rig', rig_file,
                               '--seed', str(SEED), '--timeout', '120'])
        printed = capsys.readouterr()
        assert code == 0, printed.err + robot.output() + sim.output() + drv.output()
    cap = Capture(out)
    for name, T in zip(cap.views, want):
        np.testing.assert_allclose(cap.poses[name], T, atol=1e-6)
    assert sum(' corners' in ln for ln in printed.out.splitlines()) == 2, printed.out


def calibrate_live_pose(v):
    from slvs_bringup.calibrate_live import pose_from_vector
    return pose_from_vector(v)


def test_no_graph_fails_clearly_and_writes_nothing(tmp_path, capsys):
    out = str(tmp_path / 'none')
    code = calibrate.main(['capture', 'rig', '--out', out, '--views', '1',
                           '--robot', 'sim_camera', '--timeout', '1'])
    assert code == 1
    assert 'no capture service within 1' in capsys.readouterr().err
    assert not os.path.exists(out) and not os.path.exists(out + '.partial')


def test_staged_writer_leaves_nothing_on_abort_and_renames_on_close(tmp_path):
    seq = calibration_sequence(steps=3)
    w = CaptureWriter(tmp_path / 'cap', 'rig', Board(), seq, staged=True)
    w.add_view(np.zeros((seq.count, 8, 10), np.uint8))
    assert os.path.isdir(str(tmp_path / 'cap') + '.partial')
    assert not os.path.exists(tmp_path / 'cap')
    w.abort()
    assert not os.path.exists(str(tmp_path / 'cap') + '.partial')
    assert not os.path.exists(tmp_path / 'cap')
    w = CaptureWriter(tmp_path / 'cap', 'rig', Board(), seq, staged=True)
    w.add_view(np.zeros((seq.count, 8, 10), np.uint8))
    assert w.close() == str(tmp_path / 'cap')
    assert Capture(tmp_path / 'cap').views == ['view_000']
    assert not os.path.exists(str(tmp_path / 'cap') + '.partial')
    with pytest.raises(ValueError, match='already holds a capture'):
        CaptureWriter(tmp_path / 'cap', 'rig', Board(), seq, staged=True)


def test_ctrl_c_or_an_error_mid_capture_leaves_no_folder(tmp_path):
    """capture_views with a fake placer and camera: interrupted at view 2, nothing left."""
    from slvs_bringup.calibrate_live import capture_views, LiveCaptureError
    seq = calibration_sequence(steps=3)

    class Live:
        def view(self):
            return np.zeros((seq.count, 8, 10), np.uint8), seq

    for exc in (KeyboardInterrupt, LiveCaptureError('the robot did not move')):
        class Placer:
            n = 0

            def place(self, b_T_e, exc=exc):
                Placer.n += 1
                if Placer.n == 2:
                    raise exc
                return np.eye(4)

        out = str(tmp_path / 'cap')
        lines = []
        with pytest.raises(exc if isinstance(exc, type) else type(exc)):
            capture_views('rig', out, Placer(), Live(), [np.eye(4)] * 3, Board(),
                          progress=lines.append)
        assert len(lines) == 1 and lines[0].startswith('[1/3] view_000')
        assert not os.path.exists(out) and not os.path.exists(out + '.partial')
