"""The calibrate command's argument handling and error exits (no rendering)."""

import numpy as np
from slvs_bringup import calibrate
from slvs_phase.calibrate.board import Board
from slvs_phase.calibrate.capture import CaptureWriter
from slvs_phase.patterns import calibration_sequence


def test_bad_capture_exits_2_with_a_sentence(tmp_path, capsys):
    assert calibrate.main(['rig', '--capture', str(tmp_path / 'none'), '--out',
                           str(tmp_path / 'r.yaml')]) == 2
    assert 'not a capture folder' in capsys.readouterr().err
    assert not (tmp_path / 'r.yaml').exists()


def test_too_few_views_stop_with_what_to_add(tmp_path, capsys):
    seq = calibration_sequence(steps=3)
    w = CaptureWriter(tmp_path / 'cap', 'rig', Board(), seq)
    w.add_view(np.zeros((seq.count, 64, 80), np.uint8))     # no board in it
    w.close()
    assert calibrate.main(['rig', '--capture', str(tmp_path / 'cap'), '--binning', '4',
                           '--out', str(tmp_path / 'r.yaml')]) == 2
    out = capsys.readouterr()
    assert 'skipped, board not found' in out.out
    assert 'capture' in out.err and 'more' in out.err
    assert not (tmp_path / 'r.yaml').exists()


def test_tcp_round_trip_through_the_command(tmp_path, capsys):
    """`calibrate simulate tcp` then `calibrate tcp` move e_T_t towards the truth.

    The rig's e_T_t moves from the nominal tool to within 0.35 mm of the true one (realistic
    world's robot errors).
    """
    from slvs_phase.calibration import default_rig, load_rig, save_rig
    from slvs_phase.geometry import make_pose
    nominal = default_rig(binning=4)
    truth = type(nominal)(nominal.camera, nominal.projector, nominal.p_T_c, nominal.e_T_c,
                          make_pose(None, (0.0004, -0.0003, 0.4502)))
    save_rig(truth, tmp_path / 'truth.yaml')
    save_rig(nominal, tmp_path / 'nominal.yaml')
    touches = tmp_path / 'touches.yaml'
    assert calibrate.main(['simulate', 'tcp', '--out', str(touches), '--truth',
                           str(tmp_path / 'truth.yaml'), '--seed', '3']) == 0
    assert calibrate.main(['tcp', '--touches', str(touches), '--rig',
                           str(tmp_path / 'nominal.yaml'), '--out', str(tmp_path / 'r.yaml'),
                           '--report', str(tmp_path / 'report'), '--position-only']) == 0
    out = capsys.readouterr().out
    assert 'touch_8:' in out and 'e_T_t written' in out
    got = load_rig(tmp_path / 'r.yaml')
    before = np.linalg.norm(nominal.e_T_t[:3, 3] - truth.e_T_t[:3, 3])
    after = np.linalg.norm(got.e_T_t[:3, 3] - truth.e_T_t[:3, 3])
    assert after < 0.35e-3 and after < 0.7 * before, (before, after)
    np.testing.assert_allclose(got.e_T_c, nominal.e_T_c)
    np.testing.assert_allclose(got.e_T_t[:3, :3], nominal.e_T_t[:3, :3])
    assert (tmp_path / 'report' / 'tcp_report.yaml').exists()


def test_tcp_bad_touch_file_exits_2(tmp_path, capsys):
    from slvs_phase.calibration import default_rig, save_rig
    save_rig(default_rig(binning=4), tmp_path / 'rig.yaml')
    (tmp_path / 't.yaml').write_text('touches:\n  - {name: a, b_T_e: {translation: [1, 2]}}\n')
    assert calibrate.main(['tcp', '--touches', str(tmp_path / 't.yaml'), '--rig',
                           str(tmp_path / 'rig.yaml'), '--out', str(tmp_path / 'r.yaml')]) == 2
    err = capsys.readouterr().err
    assert 'translation must be 3 finite numbers' in err
    assert not (tmp_path / 'r.yaml').exists()
