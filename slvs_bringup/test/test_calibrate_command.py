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
