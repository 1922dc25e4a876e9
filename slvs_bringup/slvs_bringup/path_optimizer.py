"""The path optimizer: walk a preplanned torch path, servo at each point, keep the result.

For each point k of the path (slvs_bringup.path_io, poses in the pipe frame, placed in the
world by the path's nominal `world_T_pipe` and the nominal tool e_T_t):

1. the cell moves the robot there (RAPID MoveL; in simulation sim/move_flange or
   sim/set_camera_pose);
2. the PC sends a `servo/servo_to` goal (slvs_msgs/action/ServoTo) and waits for it;
3. the reached pose is read back (RAPID CRobT through RWS; in simulation the emulator's
   pose) and stored, atomically, in the run folder (slvs_bringup.result_store).

A rerun after a crash or kill resumes at the first unfinished point. When all points are
done the corrected path is written as CSV, YAML and an ABB RAPID module of robtargets.

The parts live in their own modules: the cells (`slvs_bringup.cells`: RapidCell over a
RapidLink, SimCameraCell), RAPID I/O (`slvs_bringup.rapid_io`: robtarget parsing, the RWS
link; `slvs_bringup.rapid`: module text), the servo client and pose tracker
(`slvs_bringup.servo_client`), and the RAPID program emulator of simulation
(`slvs_sim.rapid_emulator`). This module holds the sequence (`PathOptimizer`), the
corrected-path writer and the command line. Progress goes to the logger
'slvs_bringup.path_optimizer' (per point at INFO, per servo iteration at DEBUG; the
command line prints INFO and, with --verbose, DEBUG).

See docs/path_optimizer.md.
"""

import argparse
import logging
import os
import sys
import time

import numpy as np
from slvs_bringup import path_io, rapid
from slvs_bringup.cells import CellError, RapidCell, SimCameraCell
from slvs_bringup.rapid_io import RwsRapidLink
from slvs_bringup.result_store import PointResultStore
from slvs_bringup.rosutil import GraphPeer
from slvs_bringup.servo_client import PoseTracker, ServoClient
from slvs_phase.atomic import write_text as atomic_write_text
from slvs_phase.calibration import load_rig, pose_to_dict
from slvs_sim.rapid_emulator import SimRapidController
import yaml

LOGGER = 'slvs_bringup.path_optimizer'


class _CallbackHandler(logging.Handler):
    def __init__(self, out):
        super().__init__()
        self.out = out

    def emit(self, record):
        self.out(self.format(record))


def callback_logger(out, level=logging.INFO):
    """A logger (not in logging's registry) that hands each formatted line to `out(text)`.

    For callers that collect or print the optimiser's progress themselves (the demo,
    tests); `out` is called in the optimiser's thread.
    """
    log = logging.Logger(LOGGER, level)
    handler = _CallbackHandler(out)
    handler.setFormatter(logging.Formatter('%(message)s'))
    log.addHandler(handler)
    return log


class PathOptimizer:
    """Walk `path` with `cell` and `servo`, storing each point in `store`.

    Parameters
    ----------
    path : TorchPath
        Needs `world_T_pipe` (the nominal pipe pose the offline program used).
    e_T_t : (4, 4)
        The nominal tool (TCP in the flange), as the controller's tool data.
    trajectory : PoseTracker, optional
        A pose topic to sample during each servo (for the convergence plots), with
        `keep_history`.
    log : logging.Logger, optional
        Where progress goes (default: the logger 'slvs_bringup.path_optimizer').
    """

    def __init__(self, path, e_T_t, cell, servo, store, desired=None,
                 position_tolerance=0.0, angle_tolerance=0.0, max_iterations=0,
                 servo_timeout=300.0, trajectory=None, log=None):
        if path.world_T_pipe is None:
            raise ValueError('the path file must give world_T_pipe (the nominal pipe pose)')
        self.path, self.e_T_t = path, np.asarray(e_T_t, float)
        self.cell, self.servo, self.store = cell, servo, store
        self.desired = desired
        self.tol = (position_tolerance, angle_tolerance, max_iterations)
        self.servo_timeout = servo_timeout
        self.trajectory = trajectory
        self.log = logging.getLogger(LOGGER) if log is None else log

    def target(self, k):
        """The offline-programmed flange pose of point k (world)."""
        return self.path.world_T_pipe @ self.path[k].pipe_T_t @ np.linalg.inv(self.e_T_t)

    def run_point(self, k):
        """Move to point k, servo, store and return its record (dict)."""
        p = self.path[k]
        n = len(self.path)
        t0 = time.monotonic()
        target = self.target(k)
        self.cell.move_to(k, target)
        t_moved = time.monotonic()
        if self.trajectory is not None:
            self.trajectory.history.clear()
            self.trajectory.recording = True
        last = [0.0]

        def progress(fb):
            now = time.monotonic()
            if now - last[0] > 0.25:
                last[0] = now
                e = np.asarray(fb.error)
                self.log.debug('  point %d/%d %s: iteration %d, |e_pos| %.3f mm', k + 1, n,
                               p.name, fb.iteration, 1e3 * np.max(np.abs(e[:3])))
        result, feedback, status = self.servo.servo(self.desired, *self.tol,
                                                    timeout=self.servo_timeout,
                                                    on_feedback=progress)
        t_servoed = time.monotonic()
        world_T_e = self.cell.finish(k)
        if self.trajectory is not None:
            self.trajectory.recording = False
        err = np.asarray(result.final_error, float)
        fb_t0 = feedback[0][0] if feedback else t0
        record = {
            'name': p.name, 'angle': p.angle,
            'converged': bool(result.converged), 'iterations': int(result.iterations),
            'final_error': err.tolist(), 'message': result.message, 'status': int(status),
            'olp_world_T_e': target.tolist(), 'world_T_e': world_T_e.tolist(),
            'duration': time.monotonic() - t0,
            # s: move to the point, servo to convergence, store the reached pose
            'timing': {'move': t_moved - t0, 'servo': t_servoed - t_moved,
                       'finish': time.monotonic() - t_servoed},
            'trace': {'t': [t - fb_t0 for t, _ in feedback],
                      'iteration': [int(f.iteration) for _, f in feedback],
                      'error': [list(f.error) for _, f in feedback],
                      'twist': [[f.twist.linear.x, f.twist.linear.y, f.twist.linear.z,
                                 f.twist.angular.x, f.twist.angular.y, f.twist.angular.z]
                                for _, f in feedback]},
        }
        if self.trajectory is not None and self.trajectory.history:
            record['trace']['position_t'] = [t - fb_t0 for t, _ in self.trajectory.history]
            record['trace']['position'] = [x.tolist() for _, x in self.trajectory.history]
        self.store.save(k, record)
        self.log.info('  point %d/%d %s: %s in %d iterations, |e_pos| %.4f mm, %.1f s%s',
                      k + 1, n, p.name, 'converged' if result.converged else 'NOT converged',
                      result.iterations, 1e3 * np.max(np.abs(err[:3])), record['duration'],
                      '' if result.converged else f' ({result.message})')
        return record

    def run(self):
        """Walk from the first unfinished point to the end; returns all stored results."""
        n = len(self.path)
        first = self.store.first_unfinished()
        if first is None:
            self.log.info('all %d points already done in %s', n, self.store.directory)
        else:
            done = len(self.store.done_indices())
            if done:
                self.log.info('resuming at point %d of %d (%d done)', first + 1, n, done)
            for k in range(first, n):
                if self.store.load(k) is None:
                    self.run_point(k)
        self.cell.close()
        return self.store.results()


def write_corrected_path(out_dir, results, e_T_t, module_name='SLVS_CorrectedPath'):
    """corrected_path.csv / .yaml (TCP in world, m) and <module_name>.mod; returns paths."""
    names = [r['name'] for r in results]
    angles = [r['angle'] for r in results]
    world_T_t = [np.asarray(r['world_T_e']) @ e_T_t for r in results]
    files = {'csv': os.path.join(out_dir, 'corrected_path.csv'),
             'yaml': os.path.join(out_dir, 'corrected_path.yaml'),
             'rapid': os.path.join(out_dir, f'{module_name}.mod')}
    atomic_write_text(files['csv'], path_io.poses_to_csv_text(
        names, angles, world_T_t,
        extra={'converged': [int(r['converged']) for r in results],
               'iterations': [r['iterations'] for r in results]}))
    atomic_write_text(files['yaml'], yaml.safe_dump({
        'frame': 'world', 'tool_e_T_t': pose_to_dict(e_T_t),
        'points': [dict(name=n, angle=a, converged=r['converged'],
                        iterations=r['iterations'], **pose_to_dict(T))
                   for n, a, r, T in zip(names, angles, results, world_T_t)]},
        sort_keys=False))
    bad = [r['name'] for r in results if not r['converged']]
    comment = 'SLVS corrected torch path (robtargets reached after visual servoing).'
    if bad:
        comment += f'\nNOT converged: {", ".join(bad)}'
    atomic_write_text(files['rapid'], rapid.rapid_module(
        module_name, names, world_T_t, e_T_t=e_T_t, comment=comment,
        array_name='pSlvsCorrected'))
    return files


def _command_line_logger(level):
    """The command line's logging: slvs_bringup.* as plain lines, warnings on stderr."""
    root = logging.getLogger('slvs_bringup')
    if not root.handlers:
        out = logging.StreamHandler(sys.stdout)
        out.addFilter(lambda record: record.levelno < logging.WARNING)
        err = logging.StreamHandler(sys.stderr)
        err.setLevel(logging.WARNING)
        for handler in (out, err):
            handler.setFormatter(logging.Formatter('%(message)s'))
            root.addHandler(handler)
        root.propagate = False
    root.setLevel(level)
    return logging.getLogger(LOGGER)


def main(argv=None):
    p = argparse.ArgumentParser(prog='path_optimizer', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--path', required=True, help='preplanned path (.yaml with world_T_pipe)')
    p.add_argument('--out', required=True, help='run folder (resumed when it exists)')
    p.add_argument('--rig', required=True, help='rig calibration YAML (nominal tool e_T_t)')
    p.add_argument('--cell', choices=('sim_egm', 'sim_twist', 'rws'), default='sim_egm')
    p.add_argument('--cell-rig', help='simulation: the rig the simulator renders with (its '
                   'hand-eye places / checks the simulated camera; default --rig)')
    p.add_argument('--rws-url', default='http://127.0.0.1:80')
    p.add_argument('--rws-user', default=None)
    p.add_argument('--rws-password', default=None)
    p.add_argument('--position-tolerance', type=float, default=0.0, help='m (0: controller)')
    p.add_argument('--angle-tolerance', type=float, default=0.0, help='rad (0: controller)')
    p.add_argument('--max-iterations', type=int, default=0)
    p.add_argument('--restart', action='store_true', help='discard earlier results')
    p.add_argument('--verbose', action='store_true', help='log every servo iteration')
    ns = p.parse_args(sys.argv[1:] if argv is None else argv)
    log = _command_line_logger(logging.DEBUG if ns.verbose else logging.INFO)
    try:
        path = path_io.load_path(ns.path)
        rig = load_rig(ns.rig)
    except ValueError as exc:
        log.error('path_optimizer: %s', exc)
        return 2
    code = 0
    peer = GraphPeer(f'slvs_path_optimizer_{os.getpid()}', threads=1)
    cell = None
    try:
        store = PointResultStore(os.path.join(ns.out, 'points'), path.fingerprint(), len(path),
                                 restart=ns.restart)
        if ns.cell == 'sim_twist':
            cell_rig = load_rig(ns.cell_rig) if ns.cell_rig else rig
            cell = SimCameraCell(peer.node, cell_rig.e_T_c)
            traj = PoseTracker(peer.node, 'sim/camera_pose', keep_history=True)
        else:
            if ns.cell == 'rws':
                link = RwsRapidLink(ns.rws_url, ns.rws_user, ns.rws_password)
            else:
                targets = [path.world_T_pipe @ q.pipe_T_t for q in path]
                cell_rig = load_rig(ns.cell_rig) if ns.cell_rig else None
                link = SimRapidController(peer.node, targets, rig.e_T_t, rapid.robtarget_literal,
                                          e_T_c_sim=None if cell_rig is None else cell_rig.e_T_c)
            cell = RapidCell(link, rig.e_T_t)
            traj = PoseTracker(peer.node, 'robot/pose', keep_history=True)
        servo = ServoClient(peer.node, peer.executor)
        servo.wait_ready()
        opt = PathOptimizer(path, rig.e_T_t, cell, servo, store,
                            position_tolerance=ns.position_tolerance,
                            angle_tolerance=ns.angle_tolerance,
                            max_iterations=ns.max_iterations, trajectory=traj)
        log.info('path_optimizer: %d points from %s, results in %s', len(path), ns.path, ns.out)
        results = opt.run()
        files = write_corrected_path(ns.out, results, rig.e_T_t)
        log.info('corrected path: %s, %s, %s', files['csv'], files['yaml'], files['rapid'])
    except (CellError, ValueError) as exc:
        log.error('path_optimizer: %s', exc)
        code = 1
    except KeyboardInterrupt:
        log.error('path_optimizer: interrupted; rerun to resume')
        code = 130
    finally:
        if isinstance(getattr(cell, 'link', None), SimRapidController):
            cell.link.close()
        peer.close()
    return code


if __name__ == '__main__':
    sys.exit(main())
