"""The closed-loop demo: offline programming vs the corrected path, in simulation.

`./slvs demo [--points 8 | --long] [--variant sim_egm | sim_twist] [--world realistic | ideal]
[--composed] [--desired taught | model] [--calibrate] [--out DIR]`

1. Draws the true world from the nominal one with offline-programming errors (pipe pose,
   pipe radius, hand-eye, tool and intrinsics; slvs_bringup.evaluation.inject_errors).
2. Starts the graph (default variant b: through egm_bridge and the EGM emulator), the
   simulator rendering the true world, the perception and the robot side using the
   nominal calibration (slvs_bringup.simrun).
3. Teaches s* once: the torch placed exactly at the first path point in the true world
   (the careful manual teach of the real cell), one capture, `servo/teach`.
4. Walks the preplanned path with the path optimizer (the real-cell RAPID sequence,
   emulated), resuming an interrupted run in the same folder.
With `--desired model` step 3 is skipped: every point servos to the desired features
computed from the model (slvs_servo.desired: the rig's e_T_c and e_T_t and the point's
torch pose on the pipe), with the nominal rig, or with `--calibrate` the rig calibrated
first in the simulated cell (the board rendered in the true world, the rig then the
hand-eye calibration of `slvs_bringup calibrate`, run/calibration/rig.yaml), which the
perception and the robot side then use too.

5. Evaluates the paper's measures for the offline program and the corrected path and
   writes the report folder (PNG + JSON + Markdown), printing the summary table.
"""

import argparse
from dataclasses import replace
import json
import math
import os
import shutil
import sys
import time

import numpy as np
from slvs_bringup import calibrate, path_io, report, shm_clean
from slvs_bringup.cells import CellError
from slvs_bringup.evaluation import ErrorMagnitudes
from slvs_bringup.path_optimizer import write_corrected_path
from slvs_bringup.result_store import PointResultStore
from slvs_bringup.simrun import SimRun
from slvs_phase import atomic
from slvs_phase.calibrate.workflow import run_tcp
from slvs_phase.calibration import load_rig, save_rig
from slvs_phase.geometry import invert_pose, rotation_log
from slvs_sim.world import PRESETS as WORLD_PRESETS


def repo_root():
    return os.environ.get('SLVS_ROOT') or os.getcwd()


def _pose_error(A, B):
    """(mm, deg) between two poses (4 x 4, m): translation and rotation of A^-1 B."""
    D = invert_pose(A) @ B
    return (1e3 * float(np.linalg.norm(A[:3, 3] - B[:3, 3])),
            math.degrees(float(np.linalg.norm(rotation_log(D[:3, :3])))))


def rig_errors(rig, truth):
    """Errors of a rig against the true one: the figures of issue 14 (dict of floats).

    Focal lengths in % (the larger of x, y), principal points in px, p_T_c and e_T_c in
    mm / deg, e_T_t (not calibrated: carried over from the nominal rig) in mm / deg.
    """
    def focal(a, b):
        return 100.0 * max(abs(a.fx / b.fx - 1.0), abs(a.fy / b.fy - 1.0))

    def pp(a, b):
        return float(math.hypot(a.cx - b.cx, a.cy - b.cy))
    out = {'camera_focal_pct': focal(rig.camera, truth.camera),
           'camera_pp_px': pp(rig.camera, truth.camera),
           'projector_focal_pct': focal(rig.projector, truth.projector),
           'projector_pp_px': pp(rig.projector, truth.projector)}
    for name in ('p_T_c', 'e_T_c', 'e_T_t'):
        mm, deg = _pose_error(getattr(rig, name), getattr(truth, name))
        out[f'{name}_mm'], out[f'{name}_deg'] = mm, deg
    return out


def projector_distortion_shift_px(intr):
    """Largest shift (px) the distortion coefficients of `intr` cause over its image."""
    import cv2
    u, v = np.meshgrid(np.linspace(0, intr.width - 1, 33), np.linspace(0, intr.height - 1, 27))
    xy = np.column_stack([(u.ravel() - intr.cx) / intr.fx, (v.ravel() - intr.cy) / intr.fy])
    P = np.column_stack([xy, np.ones(len(xy))])
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]], float)
    zero = np.zeros(3)
    a = cv2.projectPoints(P, zero, zero, K, np.asarray(intr.dist, float))[0]
    b = cv2.projectPoints(P, zero, zero, K, np.zeros(5))[0]
    return float(np.max(np.linalg.norm((a - b).reshape(-1, 2), axis=1)))


def perception_rig_file(folder, out=print):
    """The calibrated rig for the graph: `folder`/rig_perception.yaml (written atomically).

    The feature extractor models no projector distortion (slvs_phase.triangulation); the
    fitted projector coefficients are dropped and the largest shift that costs is printed
    (the simulated projector has none: the fit's coefficients are noise).
    """
    rig = load_rig(os.path.join(folder, 'rig.yaml'))
    path = os.path.join(folder, 'rig_perception.yaml')
    if rig.projector.has_distortion:
        shift = projector_distortion_shift_px(rig.projector)
        out(f'the feature extractor models no projector distortion: the calibrated '
            f'coefficients {np.round(rig.projector.dist, 6).tolist()} (at most {shift:.3f} '
            f'projector px over its image) are dropped for the graph')
        rig = replace(rig, projector=replace(rig.projector, dist=np.zeros_like(
            rig.projector.dist)))
    save_rig(rig, path)
    return path


def calibrate_cell(sim, folder, out=print, tcp=True):
    """Calibrate the simulated cell of `sim` into `folder`; returns the figures (dict).

    The board is rendered with the true rig of the run (its injected intrinsics and
    hand-eye errors are what the calibration must recover), started from the nominal
    rig, by `slvs_bringup.calibrate.calibrate_simulated_cell` (the rig, then the
    hand-eye). `folder`/rig.yaml is the calibrated rig; `folder`/figures.json the
    figures, written last (a finished calibration is reused by a resumed run).
    """
    figures_file = os.path.join(folder, 'figures.json')
    truth, nominal = sim.scenario.rig_true, sim.scenario.rig_nominal
    # what the views and the fit depend on (the true TCP is in no image)
    true_optics = {k: v for k, v in truth.to_dict().items() if k != 'e_T_t'}
    key = json.dumps({'true': true_optics, 'nominal': nominal.to_dict(), 'tcp': bool(tcp),
                      'true_tool': truth.to_dict()['e_T_t'] if tcp else None},
                     sort_keys=True)
    rig_file = os.path.join(folder, 'rig.yaml')
    if os.path.exists(figures_file) and os.path.exists(rig_file):
        with open(figures_file) as f:
            figures = json.load(f)
        if figures.get('key') == key:
            out(f'calibration: reusing {folder}')
            figures.update(calibrated_vs_true=rig_errors(load_rig(rig_file), truth),
                           nominal_vs_true=rig_errors(nominal, truth))
            return figures
    if os.path.exists(folder):     # an unfinished or another world's calibration
        shutil.rmtree(folder)
    out('calibrating the simulated cell (board views in the true world) ...')
    rig, rig_res, he_res = calibrate.calibrate_simulated_cell(
        truth, nominal, folder, seed=sim.seed, progress=lambda line: out('  ' + line))
    tcp_figures = {}
    if tcp:
        # the touches carry the world's robot errors; the elongator axes are no better
        # than the nominal tool with such a robot (slvs_phase.calibrate.tcp), so the TCP
        # position only
        touches = os.path.join(folder, 'tcp_touches.yaml')
        calibrate.simulate_tcp_touches(truth, sim.robot, touches, seed=sim.seed)
        tcp_res = run_tcp(touches, rig, rig_file, os.path.join(folder, 'report'),
                          orientation=False, progress=lambda line: out('  ' + line))
        rig = load_rig(rig_file)
        tcp_figures = {'tcp_rms_mm': 1e3 * tcp_res.rms, 'tcp_touches': len(tcp_res.residuals)}
    figures = {'camera_rms_px': float(rig_res.camera_rms),
               'projector_rms_px': float(rig_res.projector_rms),
               'hand_eye_rms_px': float(he_res.rms_px),
               'rig_views': sum(v.used for v in rig_res.views),
               'hand_eye_views': sum(v.used for v in he_res.views),
               'calibrated_vs_true': rig_errors(rig, truth),
               'nominal_vs_true': rig_errors(nominal, truth), 'key': key, **tcp_figures}
    atomic.write_text(figures_file, json.dumps(figures, indent=1) + '\n')
    return figures


def format_calibration(figures):
    """Lines: calibrated and nominal rig against the truth, and the RMS figures."""
    def row(e):
        return (f"camera f {e['camera_focal_pct']:.4f} %, pp {e['camera_pp_px']:.3f} px; "
                f"projector f {e['projector_focal_pct']:.4f} %; p_T_c {e['p_T_c_mm']:.4f} mm "
                f"/ {e['p_T_c_deg']:.4f} deg; e_T_c {e['e_T_c_mm']:.4f} mm / "
                f"{e['e_T_c_deg']:.4f} deg; e_T_t {e['e_T_t_mm']:.3f} mm / "
                f"{e['e_T_t_deg']:.3f} deg")
    return [f"calibration RMS: camera {figures['camera_rms_px']:.3f} px, projector "
            f"{figures['projector_rms_px']:.3f} px, hand-eye {figures['hand_eye_rms_px']:.3f} px"
            f" ({figures['rig_views']} rig views, {figures['hand_eye_views']} robot poses)",
            'calibrated vs true: ' + row(figures['calibrated_vs_true']),
            'nominal vs true:    ' + row(figures['nominal_vs_true'])] + \
        ([f"e_T_t (the TCP) from {figures['tcp_touches']} simulated touch-ups (the world's "
          f"robot errors): touches RMS {figures['tcp_rms_mm']:.3f} mm; position only, the "
          'nominal tool rotation is kept'] if 'tcp_rms_mm' in figures else
         ['e_T_t (the TCP) is not calibrated: the nominal tool is carried over']
         if figures['calibrated_vs_true']['e_T_t_mm'] > 0 else [])


#: trigger_driver parameters of each `--exposure` choice (slvs_phase README, "Exposure
#: control and HDR capture": ratio 4 with 2 exposures covers x 2 beyond a single one)
EXPOSURE_MODES = {
    'fixed': {},
    'control': {'exposure.control': True},
    'hdr': {'exposure.hdr_exposures': 2, 'exposure.hdr_ratio': 4.0},
    'control+hdr': {'exposure.control': True, 'exposure.hdr_exposures': 2,
                    'exposure.hdr_ratio': 4.0},
}


def exposure_overrides(mode):
    """The SimRun overrides of an `--exposure` mode ({} for 'fixed')."""
    if mode not in EXPOSURE_MODES:
        raise ValueError(f'exposure must be one of {sorted(EXPOSURE_MODES)}, not {mode!r}')
    params = EXPOSURE_MODES[mode]
    return {'trigger_driver': dict(params)} if params else {}


def run_demo(ns, out=print):
    report_dir = os.path.abspath(ns.out or os.path.join(repo_root(), 'reports', 'demo'))
    run_dir = os.path.join(report_dir, 'run')
    n_points = 72 if ns.long else ns.points
    desired = getattr(ns, 'desired', 'taught')
    calibrated = bool(getattr(ns, 'calibrate', False))
    model = desired == 'model'
    # another route's results never mix with these: a folder per route
    exposure = getattr(ns, 'exposure', 'fixed')
    points_dir = os.path.join(run_dir, ('points' if not model else 'points_model_calibrated'
                                        if calibrated else 'points_model')
                              + ('' if exposure == 'fixed' else '_' + exposure))
    taught_file = os.path.join(run_dir, 'taught.txt')
    tcp_known = bool(getattr(ns, 'tcp_calibrated', False))
    # the same draws of the other errors (inject_errors draws the tool last, length 0)
    magnitudes = replace(ErrorMagnitudes(), tool_position=0.0, tool_angle=0.0) \
        if tcp_known else None
    sim = SimRun(ns.variant, run_dir, n_points, ns.seed, magnitudes=magnitudes,
                 composed=ns.composed, echo=ns.verbose, log=out, world=ns.world,
                 overrides=exposure_overrides(exposure))
    restart = ns.restart
    try:
        store = PointResultStore(points_dir, sim.path.fingerprint(), n_points, restart)
    except ValueError:
        out(f'{run_dir} holds a run of another path; starting over')
        restart = True
        store = PointResultStore(points_dir, sim.path.fingerprint(), n_points, restart)
    if restart and os.path.exists(taught_file):
        os.unlink(taught_file)
    if model:
        resume = bool(store.done_indices())
        sim.start_at = 'olp'
    else:
        resume = os.path.exists(taught_file) and bool(store.done_indices())
        sim.start_at = 'olp' if resume else 'teach'
    path_io.save_path(os.path.join(run_dir, 'path.yaml'), sim.path)
    out(f'world {ns.world}: effects ' + (', '.join(sim.world.effects()) or 'none')
        + f'; exposure {exposure}')
    out(f'SLVS demo: variant {ns.variant}, {n_points} path points, seed {ns.seed}, '
        f'{"composed" if ns.composed else "one process per node"}; report in {report_dir}')
    calibration = None
    if calibrated:
        cal_dir = os.path.join(run_dir, 'calibration')
        if restart and os.path.exists(cal_dir):
            shutil.rmtree(cal_dir)
        calibration = calibrate_cell(sim, cal_dir, out, tcp=not tcp_known)
        for line in format_calibration(calibration):
            out(line)
        sim.use_rig_file(perception_rig_file(cal_dir, out))
    if model:
        out(f'desired features from the model, {"calibrated" if calibrated else "nominal"} '
            'rig: s* of point 1 = [' + ', '.join(f'{v:.5f}' for v in sim.model_desired(0))
            + ']')
    if not store.complete():
        try:
            sim.start()
            out('graph up: ' + ', '.join(s.name for s in sim.specs))
            if resume and not model:
                with open(taught_file) as f:
                    sim.teach_features([float(v) for v in f.read().split()])
            elif model:
                # the decoder compiles its kernels on first use (teach's warm-up capture)
                out('warming the graph up (one capture) ...')
                sim.capture_features()
            else:
                out('teaching s* at the exact torch pose of the first point ...')
                s = sim.teach()
                with open(taught_file, 'w') as f:
                    f.write(f'{s.x_o!r} {s.y_s!r} {s.z_o!r} {s.u!r} {s.w!r}\n')
                out(f'  s* = [{s.x_o:.5f}, {s.y_s:.5f}, {s.z_o:.5f}, {s.u:.5f}, {s.w:.5f}]')
            t0 = time.monotonic()
            st = getattr(ns, 'servo_timeout', None)
            timeout = {} if st is None else {'servo_timeout': st}
            (sim.optimizer(store, out=out, desired='model', **timeout) if model
             else sim.optimizer(store, out=out, **timeout)).run()
            out(f'path done in {time.monotonic() - t0:.1f} s')
            if sim.supervisor.poll():
                raise CellError(f'node(s) died during the run: {sim.supervisor.dead}')
        finally:
            sim.close()
    results = store.results()
    write_corrected_path(run_dir, results, sim.e_T_t)
    rows, summary = sim.evaluate(results)
    names = [p.name for p in sim.path]
    by_index = {r['index']: r for r in results}
    trace_point = by_index.get(n_points // 2) or (results[0] if results else None)
    meta = {'variant': ns.variant, 'points': n_points, 'seed': ns.seed,
            'composed': bool(ns.composed),
            'converged_points': sum(bool(r['converged']) for r in results),
            'mean_iterations': float(np.mean([r['iterations'] for r in results]))
            if results else 0.0,
            'mean_point_time_s': float(np.mean([r['duration'] for r in results]))
            if results else 0.0,
            'scenario': sim.scenario.to_dict(),
            'world': ns.world, 'world_effects': sim.world.effects()}
    meta.update(desired=desired, calibrated=calibrated, exposure=exposure)
    if tcp_known:
        meta['tcp'] = 'known (no tool error injected)'

    if model:
        meta['rig'] = sim.rig_file or 'nominal'
        if calibration is not None:
            meta['calibration'] = {k: v for k, v in calibration.items() if k != 'key'}
            for k, v in calibration['calibrated_vs_true'].items():
                meta[f'calibrated_vs_true_{k}'] = v
            for k in ('camera_rms_px', 'projector_rms_px', 'hand_eye_rms_px'):
                meta[f'calibration_{k}'] = calibration[k]
    files = report.write_report(report_dir, names, rows, summary,
                                trace_point['trace'] if trace_point else None,
                                trace_point['name'] if trace_point else '', meta)
    out('')
    out(report.format_table(names, rows, summary))
    out(f"converged {meta['converged_points']} of {n_points} points "
        f"({meta['mean_iterations']:.1f} iterations, {meta['mean_point_time_s']:.1f} s a point "
        'on average)')
    plots = ', '.join(os.path.basename(f) for f in files.values() if f.endswith('.png'))
    out(f'report: {files["markdown"]} (plots {plots}); corrected path and RAPID module in '
        f'{run_dir}')
    return summary


def build_parser():
    p = argparse.ArgumentParser(prog='slvs demo', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--points', type=int, default=8, help='path points (default 8, 5 deg apart)')
    p.add_argument('--long', action='store_true', help='the full circle: 72 points')
    p.add_argument('--variant', choices=('sim_egm', 'sim_twist'), default='sim_egm')
    p.add_argument('--composed', action='store_true', help='all nodes in one process')
    p.add_argument('--seed', type=int, default=2, help='seed of the injected errors')
    p.add_argument('--world', choices=WORLD_PRESETS, default='realistic',
                   help='simulated world (slvs_sim/config/world_*.yaml): realistic (default) '
                   'has the effects of a real cell, ideal the perfect pipes and light, '
                   'pixel_area the ideal one seen by pixels that integrate their area')
    p.add_argument('--exposure', choices=tuple(EXPOSURE_MODES), default='fixed',
                   help='capture: fixed exposure (default), exposure control from the last '
                   'capture, an HDR bracket of 2 exposures (ratio 4) fused per pixel, or '
                   'both (trigger_driver exposure.*)')
    p.add_argument('--desired', choices=('taught', 'model'), default='taught',
                   help='s* taught once at the first point (default) or computed per point '
                   'from the model and the rig (slvs_servo.desired)')
    p.add_argument('--calibrate', action='store_true',
                   help='calibrate the simulated cell first (rig, then hand-eye) and use the '
                   'calibrated rig; with --desired model')
    p.add_argument('--tcp-calibrated', action='store_true',
                   help='the TCP e_T_t is known (no tool error injected; the calibration '
                   'workflow does not calibrate the TCP)')
    p.add_argument('--servo-timeout', type=float, default=None,
                   help='seconds a point may servo (default 300, as PathOptimizer)')
    p.add_argument('--out', default=None, help='report folder (default reports/demo)')
    p.add_argument('--restart', action='store_true', help='discard an earlier run')
    p.add_argument('--verbose', action='store_true', help="show the nodes' output")
    return p


def main(argv=None):
    ns = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    if ns.points < 1:
        print('slvs demo: --points must be at least 1', file=sys.stderr)
        return 2
    if ns.calibrate and ns.desired != 'model':
        print('slvs demo: --calibrate goes with --desired model (taught s* cancel the rig '
              'errors already)', file=sys.stderr)
        return 2
    shm_clean.clean()        # segments that killed runs left in /dev/shm hold RAM
    try:
        summary = run_demo(ns)
    except (CellError, RuntimeError, TimeoutError, ValueError) as exc:
        print(f'slvs demo: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('\nslvs demo: interrupted; run it again to resume', file=sys.stderr)
        return 130
    return 0 if summary['corrected_points'] == summary['points'] else 1


if __name__ == '__main__':
    sys.exit(main())
