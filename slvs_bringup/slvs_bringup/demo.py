"""The closed-loop demo: offline programming vs the corrected path, in simulation.

`./slvs demo [--points 8 | --long] [--variant sim_egm | sim_twist] [--world realistic | ideal]
[--composed] [--out DIR]`

1. Draws the true world from the nominal one with offline-programming errors (pipe pose,
   pipe radius, hand-eye, tool and intrinsics; slvs_bringup.evaluation.inject_errors).
2. Starts the graph (default variant b: through egm_bridge and the EGM emulator), the
   simulator rendering the true world, the perception and the robot side using the
   nominal calibration (slvs_bringup.simrun).
3. Teaches s* once: the torch placed exactly at the first path point in the true world
   (the careful manual teach of the real cell), one capture, `servo/teach`.
4. Walks the preplanned path with the path optimizer (the real-cell RAPID sequence,
   emulated), resuming an interrupted run in the same folder.
5. Evaluates the paper's measures for the offline program and the corrected path and
   writes the report folder (PNG + JSON + Markdown), printing the summary table.
"""

import argparse
import os
import sys
import time

import numpy as np
from slvs_bringup import path_io, report, shm_clean
from slvs_bringup.cells import CellError
from slvs_bringup.path_optimizer import write_corrected_path
from slvs_bringup.result_store import PointResultStore
from slvs_bringup.simrun import SimRun


def repo_root():
    return os.environ.get('SLVS_ROOT') or os.getcwd()


def run_demo(ns, out=print):
    report_dir = os.path.abspath(ns.out or os.path.join(repo_root(), 'reports', 'demo'))
    run_dir = os.path.join(report_dir, 'run')
    n_points = 72 if ns.long else ns.points
    points_dir = os.path.join(run_dir, 'points')
    taught_file = os.path.join(run_dir, 'taught.txt')
    sim = SimRun(ns.variant, run_dir, n_points, ns.seed, composed=ns.composed,
                 echo=ns.verbose, log=out, world=ns.world)
    restart = ns.restart
    try:
        store = PointResultStore(points_dir, sim.path.fingerprint(), n_points, restart)
    except ValueError:
        out(f'{run_dir} holds a run of another path; starting over')
        restart = True
        store = PointResultStore(points_dir, sim.path.fingerprint(), n_points, restart)
    if restart and os.path.exists(taught_file):
        os.unlink(taught_file)
    resume = os.path.exists(taught_file) and bool(store.done_indices())
    sim.start_at = 'olp' if resume else 'teach'
    path_io.save_path(os.path.join(run_dir, 'path.yaml'), sim.path)
    out(f'world {ns.world}: effects ' + (', '.join(sim.world.effects()) or 'none'))
    out(f'SLVS demo: variant {ns.variant}, {n_points} path points, seed {ns.seed}, '
        f'{"composed" if ns.composed else "one process per node"}; report in {report_dir}')
    if not store.complete():
        try:
            sim.start()
            out('graph up: ' + ', '.join(s.name for s in sim.specs))
            if resume:
                with open(taught_file) as f:
                    sim.teach_features([float(v) for v in f.read().split()])
            else:
                out('teaching s* at the exact torch pose of the first point ...')
                s = sim.teach()
                with open(taught_file, 'w') as f:
                    f.write(f'{s.x_o!r} {s.y_s!r} {s.z_o!r} {s.u!r} {s.w!r}\n')
                out(f'  s* = [{s.x_o:.5f}, {s.y_s:.5f}, {s.z_o:.5f}, {s.u:.5f}, {s.w:.5f}]')
            t0 = time.monotonic()
            sim.optimizer(store, out=out).run()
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
    files = report.write_report(report_dir, names, rows, summary,
                                trace_point['trace'] if trace_point else None,
                                trace_point['name'] if trace_point else '', meta)
    out('')
    out(report.format_table(names, rows, summary))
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
    p.add_argument('--world', choices=('ideal', 'realistic'), default='realistic',
                   help='simulated world (slvs_sim/config/world_*.yaml): realistic (default) '
                   'has the effects of a real cell, ideal the perfect pipes and light')
    p.add_argument('--out', default=None, help='report folder (default reports/demo)')
    p.add_argument('--restart', action='store_true', help='discard an earlier run')
    p.add_argument('--verbose', action='store_true', help="show the nodes' output")
    return p


def main(argv=None):
    ns = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    if ns.points < 1:
        print('slvs demo: --points must be at least 1', file=sys.stderr)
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
