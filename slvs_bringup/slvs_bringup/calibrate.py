"""The calibrate command: `ros2 run slvs_bringup calibrate rig|hand_eye|capture|simulate ...`.

    calibrate capture rig|hand_eye --out DIR [--views N | --poses POSES.yaml]
                      [--robot sim_egm|sim_camera|manual] [--rig RIG.yaml]
                      [--board BOARD.yaml] [--board-pose X Y Z QX QY QZ QW]
                      [--pose-topic TOPIC] [--seed S] [--timeout S]
                      [--calibrate RIG.yaml [--nominal RIG.yaml] [--report DIR]]
    calibrate rig --capture DIR [--nominal RIG.yaml] --out RIG.yaml [--report DIR]
    calibrate hand_eye --capture DIR --rig RIG.yaml --out RIG.yaml [--report DIR]
                       [--method tsai|park|daniilidis]
    calibrate tcp --touches TOUCHES.yaml --rig RIG.yaml --out RIG.yaml [--report DIR]
                  [--position-only]
    calibrate simulate rig|hand_eye --out DIR [--views N] [--truth RIG.yaml] [--seed S]
    calibrate simulate tcp --out TOUCHES.yaml [--truth RIG.yaml] [--world W] [--seed S]

`capture` records a capture folder through the running graph
(slvs_bringup.calibrate_live): for each view the robot moves to the view's flange pose
(`--robot sim_egm`: sim/move_flange of sim_egm_robot; `sim_camera`: sim/set_camera_pose,
no robot; `manual`: a real cell, the operator jogs the robot and presses Enter, the pose
read on robot/pose), the trigger_driver's capture service captures one calibration view
(Capture kind KIND_CALIBRATION: white, black, column and row fringes), the view is checked
(corners, lit, blur: a line per view) and written with the flange pose b_T_e the robot
reports; the folder appears complete or not at all (staged in DIR.partial). The poses:
`--poses` (a YAML list of {translation, rotation}, any robot), or in simulation `--views N`
(default 15 rig, 12 hand_eye) drawn around the board at `--board-pose` (default: where
sim_camera's `scene: board` puts it) through the e_T_c of `--rig`. `--calibrate OUT` then
runs `rig` (nominal: --nominal, else --rig) or `hand_eye` (with --rig) on the new folder.
`rig` and `hand_eye` calibrate offline from a saved capture folder
(slvs_phase.calibrate.capture); `tcp` the torch's TCP e_T_t from touch-up flange poses
(slvs_phase.calibrate.tcp: >= 4 touches of a fixed tip, optionally the 'z' and 'x'
elongator poses; a YAML list of {name, kind, b_T_e: {translation, rotation}}, the poses
the controller shows while the TCP touches the tip). `simulate` writes such a folder or
touch file from the simulator (the board rendered with the rig's optics and noise; the
touches with the world's robot errors), so the whole workflow runs without a cell. A
line is printed per view, then the coverage message and the report paths.
Live capture needs a projector the trigger_driver draws on: the sim backend, or genicam
with the window or LightCrafter (video port) projector; a recording or `projector: none`
refuses it.
Exit code 0 on success, 2 on bad input or a degenerate set (the message says what to add),
1 when the graph did not do what a live capture asked, 130 on Ctrl-C.
"""

import argparse
import os
import sys

from slvs_phase.calibrate.checks import DegenerateSetError
from slvs_phase.calibrate.workflow import run_hand_eye, run_rig, run_tcp, save_touches
from slvs_phase.calibration import default_rig, load_rig


#: the board's pose in the robot base of the simulated hand-eye captures (m)
SIM_B_T_TARGET_EULER_DEG, SIM_B_T_TARGET_POSITION = (180.0, 0.0, 10.0), (0.8, 0.1, 0.2)


def simulate_capture(truth, what, out_dir, views=0, seed=0, progress=print):
    """Write a simulated capture folder of `what` ('rig' | 'hand_eye') rendered with `truth`.

    The board (default `Board()`) is rendered by slvs_sim.target with the optics of the
    `truth` Rig (camera, projector, p_T_c; e_T_c for the hand-eye robot poses); `views`
    board poses (0: 20 for rig, 12 for hand_eye) drawn from `seed`, noise from `seed` + 1.
    Returns `out_dir`.
    """
    from scipy.spatial.transform import Rotation
    from slvs_phase.calibrate.board import Board
    from slvs_phase.calibrate.capture import CaptureWriter
    from slvs_phase.geometry import make_pose
    from slvs_phase.patterns import calibration_sequence
    from slvs_sim import target

    if what not in ('rig', 'hand_eye'):
        raise ValueError(f"simulate_capture writes 'rig' or 'hand_eye', not {what!r}")
    board, seq = Board(), calibration_sequence()
    r = target.TargetRenderer(truth, board)
    w = CaptureWriter(out_dir, what, board, seq)
    n = views or (20 if what == 'rig' else 12)
    poses = target.random_board_poses(board, n, seed=seed)
    if what == 'rig':
        it = ((f, None) for f in target.simulate_rig_views(r, seq, poses, seed + 1))
    else:
        b_T_target = make_pose(Rotation.from_euler('xyz', SIM_B_T_TARGET_EULER_DEG,
                                                   degrees=True).as_matrix(),
                               SIM_B_T_TARGET_POSITION)
        it = target.simulate_hand_eye_views(r, truth.e_T_c, b_T_target, poses, seed + 1)
    for k, (frames, b_T_e) in enumerate(it):
        name = w.add_view(frames, b_T_e)
        progress(f'[{k + 1}/{n}] {name} rendered')
    w.close()
    progress(f'capture written to {out_dir}')
    return out_dir


def calibrate_simulated_cell(truth, nominal, folder, rig_views=0, hand_eye_views=0, seed=0,
                             method='tsai', progress=print):
    """The whole workflow in simulation: captures, rig, then hand-eye, as the commands do.

    `calibrate simulate rig` + `calibrate rig --nominal` + `calibrate simulate hand_eye` +
    `calibrate hand_eye --rig` into `folder` (captures rig_capture/, hand_eye_capture/,
    rig_only.yaml, the final rig.yaml written atomically, the reports in report/).

    Returns
    -------
    (Rig, RigCalibration, HandEyeResult)
        The calibrated rig (e_T_t carried over from `nominal`) and both results.
    """
    os.makedirs(folder, exist_ok=True)
    report = os.path.join(folder, 'report')
    rig_cap = simulate_capture(truth, 'rig', os.path.join(folder, 'rig_capture'),
                               rig_views, seed, progress)
    rig_only = os.path.join(folder, 'rig_only.yaml')
    rig_res = run_rig(rig_cap, nominal, rig_only, report, progress=progress)
    he_cap = simulate_capture(truth, 'hand_eye', os.path.join(folder, 'hand_eye_capture'),
                              hand_eye_views, seed + 10, progress)
    out = os.path.join(folder, 'rig.yaml')
    he_res = run_hand_eye(he_cap, load_rig(rig_only), out, report, method, progress=progress)
    return load_rig(out), rig_res, he_res


#: the reference tip of the simulated touch-ups in the robot base (m), beside the pipe
SIM_TCP_TIP = (0.75, -0.25, 0.15)


def simulate_tcp_touches(truth, robot, out_file=None, n_points=8, seed=0):
    """Touch-up poses of the true tool `truth.e_T_t` on a robot `RobotModel`.

    slvs_sim.tcp_touch with the tip at `SIM_TCP_TIP`; written to `out_file` (YAML,
    atomically) when given. Returns the touches.
    """
    from slvs_sim.tcp_touch import simulate_touches
    touches = simulate_touches(truth.e_T_t, robot, SIM_TCP_TIP, n_points=n_points, seed=seed)
    if out_file:
        save_touches(out_file, touches)
    return touches


def _simulate(args):
    truth = load_rig(args.truth) if args.truth else default_rig(binning=args.binning)
    if args.what == 'tcp':
        from slvs_sim.robot_model import RobotModel
        from slvs_sim.world import load_world
        robot = RobotModel(load_world(args.world).robot)
        simulate_tcp_touches(truth, robot, args.out, seed=args.seed)
        print(f'touches written to {args.out}', flush=True)
        return
    simulate_capture(truth, args.what, args.out, args.views, args.seed,
                     lambda line: print(line, flush=True))


def live_capture(args, say=print):
    """`calibrate capture ...`: capture through the graph, then optionally calibrate."""
    from slvs_bringup import calibrate_live as live
    from slvs_bringup.rosutil import GraphPeer
    from slvs_phase.calibrate.board import Board
    import yaml

    rig = load_rig(args.rig) if args.rig else default_rig(args.binning)
    if args.board:
        with open(args.board) as f:
            d = yaml.safe_load(f)
        board = Board.from_dict(d['board'] if isinstance(d, dict) and 'board' in d else d)
    else:
        board = Board()
    live.staged_path_free(args.out)
    if args.poses:
        poses = live.load_pose_list(args.poses)
    elif args.robot == 'manual':
        poses = [None] * (args.views or 15)
    else:
        from slvs_sim.target import SIM_W_T_BOARD
        w_T_board = live.pose_from_vector(args.board_pose or SIM_W_T_BOARD, '--board-pose')
        n = args.views or (15 if args.what == 'rig' else 12)
        if n < 1:
            raise ValueError(f'--views must be >= 1, got {n}')
        poses = live.sim_view_poses(board, n, w_T_board, rig.e_T_c, args.seed)
    with GraphPeer('calibrate_capture', threads=3) as peer:
        if args.robot == 'sim_egm':
            placer = live.FlangePlacer(peer.node, args.timeout,
                                       args.pose_topic or 'sim/flange_pose', rig.e_T_c)
        elif args.robot == 'sim_camera':
            placer = live.CameraPlacer(peer.node, rig.e_T_c, args.timeout)
        else:
            placer = live.ManualPlacer(peer.node, args.timeout, args.pose_topic or 'robot/pose',
                                       say=say)
        cap = live.LiveCapture(peer.node, args.timeout)
        cap.wait_ready()
        live.capture_views(args.what, args.out, placer, cap, poses, board, progress=say)
    if args.calibrate:
        if args.what == 'rig':
            nominal = load_rig(args.nominal) if args.nominal else rig
            run_rig(args.out, nominal, args.calibrate, args.report, progress=say)
        else:
            run_hand_eye(args.out, rig, args.calibrate, args.report, progress=say)
    return args.out


def main(argv=None):
    ap = argparse.ArgumentParser(prog='calibrate', description=__doc__.split('\n')[0])
    sub = ap.add_subparsers(dest='cmd', required=True)
    a = sub.add_parser('rig', help='camera + projector + p_T_c from a rig capture')
    a.add_argument('--capture', required=True)
    a.add_argument('--nominal', help='nominal rig YAML (default: default_rig)')
    a.add_argument('--binning', type=int, default=2, help='default rig binning')
    a.add_argument('--out', required=True)
    a.add_argument('--report')
    b = sub.add_parser('hand_eye', help='e_T_c from a hand-eye capture')
    b.add_argument('--capture', required=True)
    b.add_argument('--rig', required=True)
    b.add_argument('--out', required=True)
    b.add_argument('--report')
    b.add_argument('--method', default='tsai', choices=('tsai', 'park', 'daniilidis'))
    t = sub.add_parser('tcp', help='e_T_t (the TCP) from touch-up flange poses')
    t.add_argument('--touches', required=True)
    t.add_argument('--rig', required=True)
    t.add_argument('--out', required=True)
    t.add_argument('--report')
    t.add_argument('--position-only', action='store_true',
                   help='keep the rig tool rotation, calibrate only the TCP position')
    c = sub.add_parser('capture', help='capture a rig or hand_eye folder through the '
                       'running graph (trigger_driver, robot or simulator)')
    c.add_argument('what', choices=('rig', 'hand_eye'))
    c.add_argument('--out', required=True, help='new capture folder')
    c.add_argument('--views', type=int, default=0,
                   help='views drawn around the board (simulation; default 15 rig, 12 '
                   'hand_eye) or operator views (manual)')
    c.add_argument('--poses', help='YAML list of flange poses b_T_e {translation, rotation}')
    c.add_argument('--robot', default='sim_egm', choices=('sim_egm', 'sim_camera', 'manual'))
    c.add_argument('--rig', help='rig YAML whose e_T_c places the views (default: default_rig)')
    c.add_argument('--binning', type=int, default=2, help='default rig binning')
    c.add_argument('--board', help='board YAML (Board.to_dict or a capture manifest)')
    c.add_argument('--board-pose', type=float, nargs=7, metavar='V',
                   help="board in world/base [x y z qx qy qz qw] (m); default: sim_camera's")
    c.add_argument('--pose-topic', help='where the robot reports its flange pose (default '
                   'sim/flange_pose for sim_egm, robot/pose for manual)')
    c.add_argument('--seed', type=int, default=0, help='seed of the simulated view poses')
    c.add_argument('--timeout', type=float, default=120.0, help='bound on every wait, s')
    c.add_argument('--calibrate', metavar='RIG_OUT.yaml',
                   help='then calibrate from the new folder into this rig YAML')
    c.add_argument('--nominal', help='rig: nominal rig YAML for --calibrate (default --rig)')
    c.add_argument('--report', help='report folder for --calibrate')
    s = sub.add_parser('simulate', help='write a simulated capture folder or touch file')
    s.add_argument('what', choices=('rig', 'hand_eye', 'tcp'))
    s.add_argument('--out', required=True)
    s.add_argument('--world', default='realistic',
                   help='slvs_sim world whose robot errors the simulated touches carry')
    s.add_argument('--views', type=int, default=0)
    s.add_argument('--truth', help='true rig YAML (default: default_rig)')
    s.add_argument('--binning', type=int, default=2)
    s.add_argument('--seed', type=int, default=0)
    args, _ = ap.parse_known_args(argv)   # ros2 run may append --ros-args

    def say(line):
        print(line, flush=True)
    try:
        if args.cmd == 'rig':
            nominal = load_rig(args.nominal) if args.nominal else default_rig(args.binning)
            run_rig(args.capture, nominal, args.out, args.report, progress=say)
        elif args.cmd == 'hand_eye':
            run_hand_eye(args.capture, load_rig(args.rig), args.out, args.report,
                         args.method, progress=say)
        elif args.cmd == 'capture':
            live_capture(args, say)
        elif args.cmd == 'tcp':
            run_tcp(args.touches, load_rig(args.rig), args.out, args.report,
                    orientation=not args.position_only, progress=say)
        else:
            _simulate(args)
    except (DegenerateSetError, ValueError, TypeError) as exc:
        print(f'calibrate: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('calibrate: interrupted; no capture folder written', file=sys.stderr)
        return 130
    except RuntimeError as exc:            # LiveCaptureError: the graph did not answer
        print(f'calibrate: {exc}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
