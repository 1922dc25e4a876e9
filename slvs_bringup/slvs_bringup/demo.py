"""The closed-loop demo: offline programming vs the corrected path, in simulation.

`./slvs demo [--points 8 | --long] [--variant sim_egm | sim_twist] [--composed] [--out DIR]`

1. Draws the true world from the nominal one with offline-programming errors (pipe pose,
   pipe radius, hand-eye, tool and intrinsics; slvs_bringup.evaluation.inject_errors).
2. Starts the graph (default variant b: through egm_bridge and the EGM emulator), the
   simulator rendering the true world, the perception and the robot side using the
   nominal calibration.
3. Teaches s* once: the torch placed exactly at the first path point in the true world
   (the careful manual teach of the real cell), one capture, `servo/teach`.
4. Walks the preplanned path with the path optimizer (the real-cell RAPID sequence,
   emulated), resuming an interrupted run in the same folder.
5. Evaluates the paper's measures for the offline program and the corrected path and
   writes the report folder (PNG + JSON + Markdown), printing the summary table.
"""

import argparse
import math
import os
import sys
import time

import numpy as np
from slvs_bringup import bringup, evaluation, path_io, report
from slvs_bringup.path_optimizer import (_LatestPose, CellError, PathOptimizer, pose_close,
                                         RapidCell, ServoClient, SimCameraCell,
                                         SimRapidController, write_corrected_path)
from slvs_bringup.result_store import PointResultStore
from slvs_bringup.rosutil import GraphPeer, matrix_to_pose_msg, pose_to_vector, wait_until
from slvs_bringup.supervisor import Supervisor
from slvs_phase.calibration import save_rig


def repo_root():
    return os.environ.get('SLVS_ROOT') or os.getcwd()


def demo_path(n_points, step_deg=5.0):
    """`n_points` points every `step_deg` centred on the top of the pipe (angle 0)."""
    step = math.radians(step_deg)
    return path_io.circumferential_path(n_points, step, start=-step * (n_points - 1) / 2)


def graph_overrides(scenario, run_dir, start_world_T_e, seed):
    """Per-node parameters that put the scenario into the graph.

    The simulator renders the true world; the feature extractor and the EGM bridge use
    the nominal calibration (what a real cell would know).
    """
    save_rig(scenario.rig_true, os.path.join(run_dir, 'rig_true.yaml'))
    save_rig(scenario.rig_nominal, os.path.join(run_dir, 'rig_nominal.yaml'))
    nominal = os.path.join(run_dir, 'rig_nominal.yaml')
    return {
        'sim_camera': {
            'rig_file': os.path.join(run_dir, 'rig_true.yaml'),
            'radius': scenario.radius_true, 'gap': scenario.gap_width,
            'pipe_pose': pose_to_vector(scenario.world_T_pipe_true),
            'initial_pose_from': 'camera_pose',
            'initial_camera_pose': pose_to_vector(start_world_T_e @ scenario.rig_true.e_T_c),
            'seed': int(seed)},
        'feature_extractor': {'calibration_file': nominal, 'radius': scenario.radius_nominal},
        'egm_bridge': {'rig_calibration': nominal},
        'sim_egm_robot': {'initial_flange_pose': pose_to_vector(start_world_T_e)},
    }


class _Teacher:
    """Places the torch exactly (true world) and teaches s* from one capture."""

    def __init__(self, peer, variant, e_T_c_true):
        from geometry_msgs.msg import PoseStamped
        from slvs_msgs.msg import ServoFeatures
        self.node = peer.node
        self.variant = variant
        self.e_T_c = e_T_c_true
        topic = 'sim/move_flange' if variant == 'sim_egm' else 'sim/set_camera_pose'
        self.pub = self.node.create_publisher(PoseStamped, topic, 10)
        self.pose = _LatestPose(self.node, 'sim/flange_pose' if variant == 'sim_egm'
                                else 'sim/camera_pose')
        self.features = []
        self.node.create_subscription(ServoFeatures, 'features', self.features.append, 10)

    def place(self, world_T_e, timeout=30.0):
        from geometry_msgs.msg import PoseStamped
        T = world_T_e if self.variant == 'sim_egm' else world_T_e @ self.e_T_c
        msg = PoseStamped()
        msg.header.frame_id = 'world'
        matrix_to_pose_msg(T, msg.pose)
        wait_until(lambda: self.pub.get_subscription_count() > 0, timeout)
        sent = time.monotonic()
        self.pub.publish(msg)
        if not wait_until(lambda: (lambda P: P is not None and pose_close(P, T))(
                self.pose.fresh(sent)), timeout):
            raise CellError(f'the simulator did not take the teach pose within {timeout} s')

    def teach(self, servo, timeout=60.0):
        n0 = len(self.features)
        servo.capture(timeout)
        if not wait_until(lambda: len(self.features) > n0, timeout):
            raise CellError('no features after the teach capture')
        f = self.features[-1]
        if not f.valid:
            raise CellError(f'the features at the teach pose are invalid: {f.reason}')
        return servo.teach(None)


def run_demo(ns, out=print):
    root = repo_root()
    report_dir = os.path.abspath(ns.out or os.path.join(root, 'reports', 'demo'))
    run_dir = os.path.join(report_dir, 'run')
    os.makedirs(run_dir, exist_ok=True)
    n_points = 72 if ns.long else ns.points
    path = demo_path(n_points)
    scenario = evaluation.inject_errors(evaluation.Scenario(), evaluation.ErrorMagnitudes(),
                                        ns.seed)
    path.world_T_pipe = scenario.world_T_pipe_nominal
    path_io.save_path(os.path.join(run_dir, 'path.yaml'), path)
    e_T_t_nom, e_T_t_true = scenario.rig_nominal.e_T_t, scenario.rig_true.e_T_t
    olp = [evaluation.flange_target(path.world_T_pipe, p.pipe_T_t, e_T_t_nom) for p in path]
    teach_pose = evaluation.flange_target(scenario.world_T_pipe_true, path[0].pipe_T_t,
                                          e_T_t_true)
    store = PointResultStore(os.path.join(run_dir, 'points'), path.fingerprint(), len(path),
                             restart=ns.restart)
    out(f'SLVS demo: variant {ns.variant}, {n_points} path points, seed {ns.seed}, '
        f'{"composed" if ns.composed else "one process per node"}; report in {report_dir}')
    if not store.complete():
        specs = bringup.node_specs(ns.variant, overrides=graph_overrides(
            scenario, run_dir, olp[0] if store.done_indices() else teach_pose, ns.seed))
        sup = Supervisor(specs, os.path.join(run_dir, 'graph'), composed=ns.composed,
                         echo=ns.verbose, log=out)
        try:
            sup.start()
            sup.wait_for_nodes(120.0)
            out('graph up: ' + ', '.join(s.name for s in specs))
            _walk(ns, path, scenario, store, olp, teach_pose, out, sup)
        finally:
            sup.shutdown()
    results = store.results()
    write_corrected_path(run_dir, results, e_T_t_nom)
    by_index = {r['index']: r for r in results}
    corrected = [np.asarray(by_index[k]['world_T_e']) if k in by_index else None
                 for k in range(len(path))]
    rows = evaluation.evaluate_points(scenario, olp, corrected)
    summary = evaluation.summarize(rows)
    names = [p.name for p in path]
    trace_point = by_index.get(len(path) // 2) or (results[0] if results else None)
    trace = trace_point['trace'] if trace_point else None
    meta = {'variant': ns.variant, 'points': n_points, 'seed': ns.seed,
            'composed': bool(ns.composed),
            'converged_points': sum(bool(r['converged']) for r in results),
            'mean_iterations': float(np.mean([r['iterations'] for r in results]))
            if results else 0.0,
            'mean_point_time_s': float(np.mean([r['duration'] for r in results]))
            if results else 0.0,
            'scenario': scenario.to_dict()}
    files = report.write_report(report_dir, names, rows, summary, trace,
                                trace_point['name'] if trace_point else '', meta)
    out('')
    out(report.format_table(names, rows, summary))
    plots = ', '.join(os.path.basename(f) for f in files.values() if f.endswith('.png'))
    out(f'report: {files["markdown"]} (plots {plots})')
    return summary


def _walk(ns, path, scenario, store, olp, teach_pose, out, sup):
    peer = GraphPeer(f'slvs_demo_{os.getpid()}', threads=1)
    link = None
    try:
        servo = ServoClient(peer.node)
        servo.wait_ready(60.0)
        teacher = _Teacher(peer, ns.variant, scenario.rig_true.e_T_c)
        taught_file = os.path.join(store.directory, '..', 'taught.txt')
        if not store.done_indices() or not os.path.exists(taught_file):
            out('teaching s* at the exact torch pose of the first point ...')
            teacher.place(teach_pose)
            s = teacher.teach(servo)
            with open(taught_file, 'w') as f:
                f.write(f'{s.x_o} {s.y_s} {s.z_o} {s.u} {s.w}\n')
            out(f'  s* = [{s.x_o:.5f}, {s.y_s:.5f}, {s.z_o:.5f}, {s.u:.5f}, {s.w:.5f}]')
        else:
            from slvs_msgs.msg import ServoFeatures
            v = [float(x) for x in open(taught_file).read().split()]
            servo.teach(ServoFeatures(x_o=v[0], y_s=v[1], z_o=v[2], u=v[3], w=v[4],
                                      valid=True))
        if ns.variant == 'sim_egm':
            targets = [T @ scenario.rig_nominal.e_T_t for T in olp]
            link = SimRapidController(peer.node, targets, scenario.rig_nominal.e_T_t)
            cell = RapidCell(link, scenario.rig_nominal.e_T_t)
            traj = _LatestPose(peer.node, 'robot/pose', keep_history=True)
        else:
            cell = SimCameraCell(peer.node, scenario.rig_true.e_T_c)
            traj = _LatestPose(peer.node, 'sim/camera_pose', keep_history=True)
        opt = PathOptimizer(path, scenario.rig_nominal.e_T_t, cell, servo, store,
                            trajectory=traj, out=out)
        t0 = time.monotonic()
        opt.run()
        out(f'path done in {time.monotonic() - t0:.1f} s')
        if sup.poll():
            raise CellError(f'node(s) died during the run: {sup.dead}')
    finally:
        if link is not None:
            link.close()
        peer.close()


def build_parser():
    p = argparse.ArgumentParser(prog='slvs demo', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--points', type=int, default=8, help='path points (default 8, 5 deg apart)')
    p.add_argument('--long', action='store_true', help='the full circle: 72 points')
    p.add_argument('--variant', choices=('sim_egm', 'sim_twist'), default='sim_egm')
    p.add_argument('--composed', action='store_true', help='all nodes in one process')
    p.add_argument('--seed', type=int, default=2, help='seed of the injected errors')
    p.add_argument('--out', default=None, help='report folder (default reports/demo)')
    p.add_argument('--restart', action='store_true', help='discard an earlier run')
    p.add_argument('--verbose', action='store_true', help="show the nodes' output")
    return p


def main(argv=None):
    ns = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    if ns.points < 1:
        print('slvs demo: --points must be at least 1', file=sys.stderr)
        return 2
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
