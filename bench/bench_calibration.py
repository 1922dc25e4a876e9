"""Calibration workflow at full simulation size: recovered vs true rig and hand-eye.

Realistic simulation (slvs_sim.target: 8-bit, read noise 2 DN, shot noise, 0.7 px blur,
4 x 4 supersampling, camera and projector distortion, a tilted p_T_c); the camera at
`--binning` (2: 1280 x 1024, fx 1600 px, the sim default; 4: the CI test's 640 x 512),
`--views` board views and `--poses` robot poses. Prints the machine line first, then the
errors against the truth beside the issue-14 targets, and the render / calibrate times.

    python bench/bench_calibration.py [--binning 2] [--views 20] [--poses 12] [--steps 10]

(`--binning 4` is the test's world: the same views, seeds and figures.)
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..',
                                'slvs_phase', 'test'))

from machine import print_machine  # noqa: E402  (bench/machine.py beside this script)
import numpy as np  # noqa: E402
from slvs_phase.calibrate import hand_eye as he  # noqa: E402
from slvs_phase.calibrate.board import Board  # noqa: E402
from slvs_phase.calibrate.rig import analyse_view, calibrate_rig  # noqa: E402
from slvs_phase.calibration import default_rig  # noqa: E402
from slvs_phase.patterns import calibration_sequence  # noqa: E402
from slvs_sim import target  # noqa: E402
from test_calibrate_sim import angle_deg, B_T_TARGET, true_rig  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--binning', type=int, default=2)
    ap.add_argument('--views', type=int, default=20)
    ap.add_argument('--poses', type=int, default=12)
    ap.add_argument('--steps', type=int, default=10,
                    help='phase steps of every group of the calibration sets')
    a = ap.parse_args()
    print_machine()
    truth = true_rig(a.binning)
    board, seq = Board(), calibration_sequence(steps=a.steps)
    t0 = time.perf_counter()
    r = target.TargetRenderer(truth, board)
    views = []
    poses = target.random_board_poses(board, a.views, seed=1)
    for k, fr in enumerate(target.simulate_rig_views(r, seq, poses, seed=2)):
        views.append(analyse_view(f'view_{k:03d}', fr, board, seq))
    t1 = time.perf_counter()
    res = calibrate_rig(views, board, default_rig(a.binning), progress=print)
    t2 = time.perf_counter()
    c, p = res.rig.camera, res.rig.projector
    tc, tp = truth.camera, truth.projector
    print(f'camera {c.width} x {c.height}, {a.views} views: render + analyse {t1 - t0:.1f} s, '
          f'calibrate {t2 - t1:.1f} s')
    rows = [('camera fx, fy error %', f'{100 * (c.fx / tc.fx - 1):+.4f}, '
             f'{100 * (c.fy / tc.fy - 1):+.4f}', '0.05'),
            ('camera cx, cy error px', f'{c.cx - tc.cx:+.3f}, {c.cy - tc.cy:+.3f}', '0.5'),
            ('projector fx, fy error %', f'{100 * (p.fx / tp.fx - 1):+.4f}, '
             f'{100 * (p.fy / tp.fy - 1):+.4f}', '0.1'),
            ('p_T_c error mm / deg',
             f'{1000 * np.linalg.norm(res.rig.p_T_c[:3, 3] - truth.p_T_c[:3, 3]):.4f} / '
             f'{angle_deg(truth.p_T_c, res.rig.p_T_c):.4f}', '0.05 / 0.01'),
            ('camera / projector RMS px', f'{res.camera_rms:.4f} / {res.projector_rms:.4f}',
             '0.1 / 0.1')]
    poses = target.random_board_poses(board, a.poses, seed=5, tilt_deg=30.0)
    t3 = time.perf_counter()
    hv = [he.analyse_view(f'pose_{k:03d}', w, b_T_e, board, res.rig.camera)
          for k, (w, b_T_e) in enumerate(target.simulate_hand_eye_views(
              r, truth.e_T_c, B_T_TARGET, poses, seed=6))]
    out = he.calibrate_hand_eye(hv, board, res.rig.camera, 'tsai')
    t4 = time.perf_counter()
    rows.append(('e_T_c error mm / deg',
                 f'{1000 * np.linalg.norm(out.e_T_c[:3, 3] - truth.e_T_c[:3, 3]):.4f} / '
                 f'{angle_deg(truth.e_T_c, out.e_T_c):.4f}', '0.1 / 0.05'))
    print(f'hand-eye, {a.poses} poses: {t4 - t3:.1f} s')
    for name, val, goal in rows:
        print(f'{name:28s} {val:24s} (issue 14: {goal})')


if __name__ == '__main__':
    main()
