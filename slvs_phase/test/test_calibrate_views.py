"""Per-view checks, board detection and the phase fit on single simulated views (cheap)."""

import copy

import numpy as np
import pytest
from slvs_phase.calibrate.board import Board, detect
from slvs_phase.calibrate.capture import Capture, CaptureWriter
from slvs_phase.calibrate.phase import board_windows, corner_projector_coords
from slvs_phase.calibrate.rig import analyse_view
from slvs_phase.calibration import default_rig
from slvs_phase.geometry import make_pose
from slvs_phase.patterns import calibration_sequence, FlatPattern

target = pytest.importorskip('slvs_sim.target')
render = pytest.importorskip('slvs_sim.render')

SEQ = calibration_sequence(steps=4, fringes=16)


def frontal(board, z=0.45, dy=0.0):
    c = np.array([board.size_m[0] / 2, board.size_m[1] / 2, 0.0])
    return make_pose(None, np.array([0.0, dy, z]) - c)


@pytest.fixture(scope='module')
def rig():
    r = default_rig(binning=4)
    r.camera.dist = np.array([-0.08, 0.05, 0.0, 0.0, 0.0])
    return r


@pytest.mark.parametrize('board', [Board(), Board('checkerboard', 9, 6, 0.025)],
                         ids=['charuco', 'checkerboard'])
def test_corners_and_ids_match_the_truth(rig, board):
    r = target.TargetRenderer(rig, board)
    for k, T in enumerate(target.random_board_poses(board, 2, seed=4)):
        img = r.frame(r.geometry(T), FlatPattern('white', 1.0), np.random.default_rng(k))
        d = detect(board, img)
        cam, _ = r.corner_truth(T)
        err = np.hypot(*(d.points - cam[d.ids]).T)
        assert len(d) >= 0.8 * board.n_corners
        assert np.sqrt(np.mean(err ** 2)) < 0.05 and err.max() < 0.2   # ids right, sub-pixel


def test_projector_coordinates_by_local_fit(rig):
    board = Board()
    r = target.TargetRenderer(rig, board)
    T = target.random_board_poses(board, 1, seed=7)[0]
    g = r.geometry(T)
    v = analyse_view('v', r.sequence_frames(g, SEQ, np.random.default_rng(1)), board, SEQ)
    _, proj = r.corner_truth(T)
    lit = np.isfinite(v.projector_px[:, 0])
    assert lit.mean() > 0.8
    # corner error of ~0.02 camera px carries over scaled by the projector's resolution
    err = v.projector_px[lit] - proj[v.ids[lit]]
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.2
    # the board-aligned +-1.25 square window over the white paper (measured 0.034 px with
    # these 4-step sets; the 13 x 13 px window of before: 0.10 px)
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.06
    # not the nearest pixel: a map constant over pixels but linear in the fit is exact
    yy, xx = np.mgrid[0:40, 0:40].astype(np.float64)
    up, vp = (3.0 * xx + 0.5 * yy).astype(np.float32), (2.0 * yy - xx).astype(np.float32)
    pts = np.array([[20.3, 19.6]])
    c, why = corner_projector_coords(pts, up, vp, np.ones_like(up), np.ones_like(up), 5)
    np.testing.assert_allclose(c[0], [3 * 20.3 + 0.5 * 19.6, 2 * 19.6 - 20.3], atol=1e-4)
    assert why == ['']


def test_board_aligned_windows_and_gradients():
    """A sheared grid of corners: its windows follow the board; the fit's gradient is exact."""
    board = Board()
    n = board.squares_x - 1
    ids = np.arange(board.n_corners)
    i, j = ids % n, ids // n
    # 12 px squares, sheared: pixel = origin + i a + j b
    a, b = np.array([12.0, 1.5]), np.array([-2.0, 11.0])
    pts = np.array([30.0, 20.0]) + i[:, None] * a + j[:, None] * b
    axes, bounds = board_windows(board, ids, pts, extent=1.25)
    np.testing.assert_allclose(axes[0] @ a, [1, 0], atol=1e-9)
    np.testing.assert_allclose(axes[0] @ b, [0, 1], atol=1e-9)
    # corner (0, 0) may reach 1 square + a quarter left and up (the printed edge), 1.25 in
    np.testing.assert_allclose(bounds[0], [[-1.25, 1.25], [-1.25, 1.25]])
    np.testing.assert_allclose(bounds[n - 1, 0], [-1.25, 1.25])
    yy, xx = np.mgrid[0:130, 0:140].astype(np.float64)
    up = (3.0 * xx + 0.5 * yy + 0.01 * xx * yy).astype(np.float64)
    vp = (2.0 * yy - xx).astype(np.float64)
    mod = np.ones_like(up)
    c, g, why = corner_projector_coords(pts, up, vp, mod, mod, axes=axes, bounds=bounds,
                                        min_relative_modulation=0.7, reject_sigma=5.0,
                                        gradients=True)
    ok = np.array([w == '' for w in why])
    assert ok.sum() >= 20
    x, y = pts[ok, 0], pts[ok, 1]
    np.testing.assert_allclose(c[ok, 0], 3 * x + 0.5 * y + 0.01 * x * y, atol=1e-6)
    np.testing.assert_allclose(g[ok, 0, 0], 3 + 0.01 * y, atol=1e-6)
    np.testing.assert_allclose(g[ok, 1], np.tile([-1.0, 2.0], (ok.sum(), 1)), atol=1e-6)
    assert set(why) - {''} == {'window leaves the image'}
    with pytest.raises(ValueError, match='axes and bounds'):
        corner_projector_coords(pts, up, vp, mod, mod, axes=axes)


def test_bad_views_are_skipped_with_the_reason(rig):
    board = Board()
    rng = np.random.default_rng(0)
    T = frontal(board)
    blurred = target.TargetRenderer(rig, board, blur_sigma_px=4.0)
    v = analyse_view('b', blurred.sequence_frames(blurred.geometry(T), SEQ, rng), board, SEQ)
    assert v.reason.startswith('blurred') or v.reason == 'board not found'
    bright = target.TargetRenderer(rig, board, radiometry=render.Radiometry(projector_dn=400))
    v = analyse_view('s', bright.sequence_frames(bright.geometry(T), SEQ, rng), board, SEQ)
    assert v.reason.startswith('saturated')
    ok = target.TargetRenderer(rig, board)
    away = make_pose(None, (0.5, 0.0, 0.45))
    v = analyse_view('n', ok.sequence_frames(ok.geometry(away), SEQ, rng), board, SEQ)
    assert v.reason == 'board not found'
    # a projector of a narrower field (fy 3000 px: rows lit within +-0.085 m at 0.45 m)
    narrow = copy.deepcopy(rig)
    narrow.projector.fy = 3000.0
    # (ambient light bright enough that the unlit corners are found in the white frame)
    nr = target.TargetRenderer(narrow, board, radiometry=render.Radiometry(ambient_dn=60.0))
    low = frontal(board, dy=0.05)
    v = analyse_view('p', nr.sequence_frames(nr.geometry(low), SEQ, rng), board, SEQ)
    assert v.used and v.projector_reason.startswith('partly outside the projector field')


def test_capture_round_trip(tmp_path, rig):
    board = Board()
    frames = np.random.default_rng(0).integers(0, 255, (SEQ.count, 8, 10), dtype=np.uint8)
    for fmt in ('png', 'npy'):
        w = CaptureWriter(tmp_path / fmt, 'rig', board, SEQ, fmt)
        w.add_view(frames)
        w.close()
        cap = Capture(tmp_path / fmt)
        assert cap.board == board and cap.sequence == SEQ and cap.views == ['view_000']
        np.testing.assert_array_equal(cap.frames('view_000'), frames)
    w = CaptureWriter(tmp_path / 'he', 'hand_eye', board, SEQ)
    with pytest.raises(ValueError, match='robot pose'):
        w.add_view(frames[0])
    pose = make_pose(None, (0.1, 0.2, 0.3))
    w.add_view(frames[0].astype(np.uint16) * 100, pose)
    w.close()
    cap = Capture(tmp_path / 'he')
    np.testing.assert_allclose(cap.poses['view_000'], pose)
    assert cap.frames('view_000').shape == (1, 8, 10)
    with pytest.raises(ValueError, match='already'):
        CaptureWriter(tmp_path / 'he', 'hand_eye', board, SEQ)
    with pytest.raises(ValueError, match='not a capture'):
        Capture(tmp_path / 'nothing')
