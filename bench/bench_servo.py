#!/usr/bin/env python3
"""Servo benchmark: the paper's Fig. 8 simulation, and our best configuration beside it.

Everything runs in-process on the pure cores, with images rendered and decoded at every
iteration: slvs_sim render -> slvs_phase decode -> (+ phase noise) -> slvs_phase extract
-> slvs_servo control law -> slvs_sim integrate_twist for the step time.

Part A (Fig. 8): parallel axes, L = 100 mm, R = 51 mm, s0 = [30 mm, 0, 500 mm, 0.5, -0.2],
s* = [50 mm, 0, 450 mm, 0.8, 1], gain 0.5, step 0.2 s, no speed limit, Gaussian noise of
variance 1 px^2 added to the phase map, noise-free images, stop at |e_pos| < 0.01 mm and
angle error < 0.01 deg; L at the current, the desired and the mean pose.

Part B: iterations from s0 to the tolerance, the paper's configuration (gain 0.5, step
0.2 s, with our L choice) beside ours (see OURS), (1) with noise-free images, tolerance
the paper's, (2) with realistic image noise (read + shot noise of slvs_sim.render.Noise()),
tolerance the larger of the paper's and 3 sigma of the feature noise measured at s*.
Overshoot is measured on the true features: the largest excursion past zero, as a
fraction of the initial error.

Part C: L against central finite differences of the whole pipeline (noise-free images,
twists of 1 mm and 0.2 deg) at s* and s0.

Usage: bench/bench_servo.py [OUT_DIR] [--quick] [--max-iterations N]
(default OUT_DIR reports/fig8/; --quick renders at 640 x 512 and caps Part A at 40).
Writes errors.png, velocity.png, trajectory.png, best_vs_paper.png and fig8.json.
"""

import argparse
import json
import math
import os
import sys
import time

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from slvs_phase import atomic  # noqa: E402
from slvs_phase.calibration import default_rig  # noqa: E402
from slvs_phase.decode import decode  # noqa: E402
from slvs_phase.extraction import extract, ExtractionParams  # noqa: E402
from slvs_phase.features import angle_error, axis_direction, pose_from_features  # noqa: E402
from slvs_phase.patterns import default_pattern_set  # noqa: E402
from slvs_servo.control import (ControlLaw, InteractionChoice, ServoSession,  # noqa: E402
                                SessionState, StopCriteria)
from slvs_servo.gains import ConstantGain  # noqa: E402
from slvs_sim.ground_truth import (camera_pipe_pose, features, torch_errors,  # noqa: E402
                                   world_camera_pose)
from slvs_sim.motion import integrate_twist  # noqa: E402
from slvs_sim.render import Noise, Renderer  # noqa: E402
from slvs_sim.scene import PipeScene  # noqa: E402

from machine import print_machine  # bench/machine.py (beside this script)

S_STAR = np.array([0.05, 0.0, 0.45, 0.8, 1.0])
S_0 = np.array([0.03, 0.0, 0.5, 0.5, -0.2])
PAPER_POS_TOL = 1e-5
PAPER_ANG_TOL = math.radians(0.01)
CHOICES = (InteractionChoice.CURRENT, InteractionChoice.DESIRED, InteractionChoice.MEAN)

# The paper's law: gain 0.5 1/s, step 0.2 s (lambda dt = 0.1), no speed limit.
PAPER = {'gain': 0.5, 'step_time': 0.2, 'max_linear_speed': math.inf,
         'max_angular_speed': math.inf}
# Ours: L at the current features, lambda dt = 0.9 (nearly a Gauss-Newton step per
# iteration, a little damped so no feature overshoots), with the node's welding speed
# limits (20 mm/s, 5 deg/s) and a 5 s step, so that a saturated step still covers
# 100 mm / 25 deg. L(s) keeps the feature path close to the straight line e -> 0: the seam
# coordinate y_s, whose initial error is 0, strays 1.6 mm (3.9 mm with the mean L, which
# needs one iteration less).
OURS_CHOICE = InteractionChoice.CURRENT
OURS = {'gain': 0.18, 'step_time': 5.0, 'max_linear_speed': 0.020,
        'max_angular_speed': math.radians(5.0)}


class Pipeline:
    """Render -> decode -> (+ phase noise) -> extract, for one camera-pipe pose."""

    def __init__(self, binning=2, image_noise=None, phase_noise_px=0.0, seed=0):
        self.rig = default_rig(binning)
        self.scene = PipeScene()
        self.patterns = default_pattern_set()
        self.renderer = Renderer(self.rig, self.scene, self.patterns, noise=image_noise)
        self.phase_noise_px = phase_noise_px
        self.rng = np.random.default_rng(seed)
        self.params = ExtractionParams(radius=self.scene.radius)
        self.seconds = 0.0
        self.calls = 0

    def measure(self, c_T_pipe):
        t0 = time.perf_counter()
        geom = self.renderer.geometry(c_T_pipe)
        frames = self.renderer.frames(geom, self.rng)
        up = decode(frames, self.patterns).up
        if self.phase_noise_px > 0.0:
            up = up + (self.phase_noise_px * self.rng.standard_normal(up.shape)).astype(
                up.dtype)
        result = extract(up, self.rig, self.params)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return result.s, bool(result.valid), result.reason


def run_servo(pipeline, choice, config, criteria, s0=S_0, s_star=S_STAR):
    """One closed-loop servo run; returns a dict of curves (lists, SI units)."""
    law = ControlLaw(choice, ConstantGain(config['gain']), config['max_linear_speed'],
                     config['max_angular_speed'])
    session = ServoSession(s_star, law, criteria)
    w_T_pipe = pipeline.scene.w_T_pipe
    w_T_c = world_camera_pose(w_T_pipe, pose_from_features(s0))
    curves = {k: [] for k in ('e_measured', 'e_true', 'twist', 'camera_position',
                              'torch_distance', 'torch_angle_error', 'angle_error_true')}
    while True:
        c_T_pipe = camera_pipe_pose(w_T_c, w_T_pipe)
        s_true = features(c_T_pipe)
        s_meas, valid, reason = pipeline.measure(c_T_pipe)
        step = session.update(s_meas, valid, reason)
        dist, ang = torch_errors(c_T_pipe, pipeline.rig)
        curves['e_measured'].append((s_meas - s_star).tolist())
        curves['e_true'].append((s_true - s_star).tolist())
        curves['twist'].append(step.twist.tolist())
        curves['camera_position'].append(w_T_c[:3, 3].tolist())
        curves['torch_distance'].append(dist)
        curves['torch_angle_error'].append(abs(ang - math.pi / 2))
        curves['angle_error_true'].append(angle_error(s_true, s_star))
        if step.done:
            break
        w_T_c = integrate_twist(w_T_c, step.twist, config['step_time'])
    e_true = np.array(curves['e_true'])
    curves.update(state=step.state.value, reason=step.reason, iterations=step.iteration,
                  converged=step.state is SessionState.CONVERGED,
                  overshoot=overshoot(e_true), choice=choice.value,
                  config={k: (v if math.isfinite(v) else None) for k, v in config.items()},
                  position_tolerance=criteria.position_tolerance,
                  angle_tolerance=criteria.angle_tolerance)
    return curves


def overshoot(e):
    """Per feature: largest excursion past zero / |initial error| (None: no initial error).

    The direction features are judged together as the axis direction would be: u and w
    each against their own initial error.
    """
    out = []
    for i in range(e.shape[1]):
        e0 = e[0, i]
        if abs(e0) < 1e-9:
            out.append(None)
            continue
        past = np.maximum(0.0, -np.sign(e0) * e[:, i])
        out.append(float(past.max() / abs(e0)))
    return out


def feature_noise(pipeline, s_star=S_STAR, n=12):
    """Standard deviation of each measured feature at s* and the RMS angle noise (rad)."""
    c_T_pipe = pose_from_features(s_star)
    samples = []
    for _ in range(n):
        s, valid, reason = pipeline.measure(c_T_pipe)
        if valid:
            samples.append(s)
    samples = np.array(samples)
    mean = samples.mean(axis=0)
    d0 = axis_direction(mean)
    ang = [math.atan2(np.linalg.norm(np.cross(axis_direction(s), d0)),
                      float(np.dot(axis_direction(s), d0))) for s in samples]
    return samples.std(axis=0, ddof=1), float(np.sqrt(np.mean(np.square(ang)))), \
        mean - s_star, len(samples)


def pipeline_jacobian(pipeline, s, h_lin=1e-3, h_ang=math.radians(0.2)):
    """Central finite differences of the whole pipeline's features under camera twists.

    Returns (J (5, 6), L (5, 6), relative error max|J - L| / max|L|, per-column errors).
    """
    from slvs_phase.geometry import se3_exp
    from slvs_servo.interaction import interaction_matrix
    c_T_pipe = pose_from_features(s)
    J = np.zeros((5, 6))
    for i in range(6):
        h = h_lin if i < 3 else h_ang
        xi = np.zeros(6)
        xi[i] = h
        plus = pipeline.measure(np.linalg.inv(se3_exp(xi)) @ c_T_pipe)[0]
        minus = pipeline.measure(np.linalg.inv(se3_exp(-xi)) @ c_T_pipe)[0]
        J[:, i] = (plus - minus) / (2.0 * h)
    L = interaction_matrix(s)
    cols = [float(np.max(np.abs(J[:, i] - L[:, i])) / max(np.max(np.abs(L[:, i])), 1e-3))
            for i in range(6)]
    return J, L, float(np.max(np.abs(J - L)) / np.max(np.abs(L))), cols


def _save(fig, path):
    atomic.write(path, lambda f: fig.savefig(f, format='png', dpi=110))
    plt.close(fig)


def plot_errors(runs, path, title):
    fig, axes = plt.subplots(2, len(runs), figsize=(5 * len(runs), 7), squeeze=False)
    for j, run in enumerate(runs):
        e = np.array(run['e_measured'])
        k = np.arange(len(e))
        ax = axes[0, j]
        for i, name in enumerate(('e_x', 'e_y', 'e_z')):
            ax.plot(k, e[:, i] * 1e3, label=name)
        ax.set_title(f"L {run['choice']}: {run['iterations']} it, {run['state']}")
        ax.set_ylabel('position error, mm')
        ax.axhline(0.0, color='k', lw=0.5)
        ax.legend()
        ax = axes[1, j]
        for i, name in ((3, 'e_u'), (4, 'e_w')):
            ax.plot(k, e[:, i], label=name)
        ax.set_xlabel('iteration')
        ax.set_ylabel('direction error, 1')
        ax.axhline(0.0, color='k', lw=0.5)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)


def plot_velocity(runs, path, title):
    fig, axes = plt.subplots(2, len(runs), figsize=(5 * len(runs), 7), squeeze=False)
    for j, run in enumerate(runs):
        t = np.array(run['twist'])
        k = np.arange(len(t))
        for i, name in enumerate(('v_x', 'v_y', 'v_z')):
            axes[0, j].plot(k, t[:, i] * 1e3, label=name)
        for i, name in enumerate(('w_x', 'w_y', 'w_z')):
            axes[1, j].plot(k, np.degrees(t[:, 3 + i]), label=name)
        axes[0, j].set_title(f"L {run['choice']}")
        axes[0, j].set_ylabel('linear velocity, mm/s')
        axes[1, j].set_ylabel('angular velocity, deg/s')
        axes[1, j].set_xlabel('iteration')
        axes[0, j].legend()
        axes[1, j].legend()
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)


def plot_trajectory(runs, path, title):
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection='3d')
    for run in runs:
        p = np.array(run['camera_position']) * 1e3
        ax.plot(p[:, 0], p[:, 1], p[:, 2], '.-', ms=3, label=f"L {run['choice']}")
    p0 = np.array(runs[0]['camera_position'][0]) * 1e3
    ax.scatter(*p0, color='k', marker='o', label='start')
    goal = world_camera_pose(np.eye(4), pose_from_features(S_STAR))[:3, 3] * 1e3
    ax.scatter(*goal, color='r', marker='*', s=80, label='a desired pose (roll free)')
    ax.set_xlabel('x, mm')
    ax.set_ylabel('y, mm')
    ax.set_zlabel('z, mm')
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    _save(fig, path)


def plot_best(rows, path):
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for label, run in rows:
        e = np.array(run['e_true'])
        k = np.arange(len(e))
        pos = np.max(np.abs(e[:, :3]), axis=1) * 1e3
        axes[0].semilogy(k, np.maximum(pos, 1e-6), '.-', label=label)
        axes[1].semilogy(k, np.maximum(np.degrees(run['angle_error_true']), 1e-6), '.-',
                         label=label)
    axes[0].set_ylabel('true max |e_pos|, mm')
    axes[1].set_ylabel('true axis angle error, deg')
    for ax in axes:
        ax.set_xlabel('iteration')
        ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def _summary(run):
    e = np.array(run['e_true'])
    return {k: run[k] for k in ('choice', 'state', 'reason', 'iterations', 'converged',
                                'overshoot', 'position_tolerance', 'angle_tolerance',
                                'config')} | {
        'final_true_position_error_mm': float(np.max(np.abs(e[-1, :3])) * 1e3),
        'final_true_angle_error_deg': math.degrees(run['angle_error_true'][-1]),
        'max_abs_e_y_mm': float(np.max(np.abs(e[:, 1])) * 1e3)}


def main(argv=None):
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('out', nargs='?', default='reports/fig8/')
    ap.add_argument('--quick', action='store_true',
                    help='640 x 512 images and at most 40 iterations in Part A')
    ap.add_argument('--max-iterations', type=int, default=None,
                    help='cap of the Part A runs (default 100, 40 with --quick)')
    args = ap.parse_args(argv)
    binning = 4 if args.quick else 2
    cap = args.max_iterations or (40 if args.quick else 100)
    os.makedirs(args.out, exist_ok=True)
    report = {'binning': binning, 's0': S_0.tolist(), 's_star': S_STAR.tolist()}
    t_start = time.perf_counter()

    # -- Part A: Fig. 8 ----------------------------------------------------------------------
    paper_crit = StopCriteria(PAPER_POS_TOL, PAPER_ANG_TOL, max_iterations=cap,
                              divergence_iterations=1000, max_lost=3)
    fig8 = []
    for i, choice in enumerate(CHOICES):
        pipe = Pipeline(binning, image_noise=None, phase_noise_px=1.0, seed=10 + i)
        run = run_servo(pipe, choice, PAPER, paper_crit)
        fig8.append(run)
        s = _summary(run)
        print(f'Fig. 8, L {choice.value:8s}: {run["state"]} after {run["iterations"]} '
              f'iterations; final true |e_pos| {s["final_true_position_error_mm"]:.4f} mm, '
              f'angle {s["final_true_angle_error_deg"]:.4f} deg '
              f'({pipe.seconds / pipe.calls:.2f} s per measurement)', flush=True)
    title = ('Fig. 8 reproduction: gain 0.5, step 0.2 s, phase noise variance 1 px^2 '
             f'({1280 // (binning // 2)} px wide images)')
    plot_errors(fig8, os.path.join(args.out, 'errors.png'), title)
    plot_velocity(fig8, os.path.join(args.out, 'velocity.png'), title)
    plot_trajectory(fig8, os.path.join(args.out, 'trajectory.png'),
                    'camera trajectory (world = pipe frame)')
    e_z = {run['choice']: float(np.min(np.array(run['e_true'])[:, 2]) * 1e3) for run in fig8}
    e_y = {run['choice']: float(np.min(np.array(run['e_true'])[:, 1]) * 1e3) for run in fig8}
    sigma_p, sigma_pa, _, n_p = feature_noise(Pipeline(binning, None, 1.0, seed=5))
    print(f'feature noise at s* with phase noise variance 1 ({n_p} renders): sigma = '
          f'{np.round(sigma_p[:3] * 1e3, 4).tolist()} mm, angle '
          f'{math.degrees(sigma_pa):.4f} deg (the paper tolerance: 0.01 mm, 0.01 deg); '
          f'most negative true e_z {e_z} mm, e_y {e_y} mm', flush=True)
    report['fig8'] = {'runs': fig8, 'summary': [_summary(r) for r in fig8],
                      'min_true_e_z_mm': e_z, 'min_true_e_y_mm': e_y,
                      'phase_noise_feature_sigma': sigma_p.tolist(),
                      'phase_noise_angle_sigma_rad': sigma_pa}

    # -- Part C: L against finite differences of the whole pipeline ----------------------------
    clean = Pipeline(binning, image_noise=None, seed=1)
    report['pipeline_fd'] = {}
    for name, s in (('s_star', S_STAR), ('s0', S_0)):
        J, L, rel, cols = pipeline_jacobian(clean, s)
        report['pipeline_fd'][name] = {'J': J.tolist(), 'L': L.tolist(), 'relative_error': rel,
                                       'column_relative_errors': cols}
        print(f'L vs finite differences of render-decode-extract at {name} (1 mm, 0.2 deg): '
              f'relative error {rel:.2e}; per column {np.round(cols, 4).tolist()}',
              flush=True)

    # -- Part B: ours beside the paper's configuration -----------------------------------------
    noisy = Pipeline(binning, image_noise=Noise(), seed=99)
    sigma, sigma_ang, bias, n_ok = feature_noise(noisy)
    pos_tol = max(PAPER_POS_TOL, 3.0 * float(np.max(sigma[:3])))
    ang_tol = max(PAPER_ANG_TOL, 3.0 * sigma_ang)
    report['feature_noise'] = {
        'sigma': sigma.tolist(), 'sigma_angle_rad': sigma_ang, 'bias': bias.tolist(),
        'samples': n_ok, 'position_tolerance': pos_tol, 'angle_tolerance': ang_tol,
        'position_tolerance_source': '3 sigma' if pos_tol > PAPER_POS_TOL else 'paper',
        'angle_tolerance_source': '3 sigma' if ang_tol > PAPER_ANG_TOL else 'paper'}
    print(f'feature noise at s* (image noise, {n_ok} renders): sigma = '
          f'{np.round(sigma[:3] * 1e3, 4).tolist()} mm, '
          f'{np.round(sigma[3:], 5).tolist()}; angle {math.degrees(sigma_ang):.4f} deg; '
          f'tolerances {pos_tol * 1e3:.4f} mm ({report["feature_noise"]["position_tolerance_source"]}), '  # noqa: E501
          f'{math.degrees(ang_tol):.4f} deg ({report["feature_noise"]["angle_tolerance_source"]})',  # noqa: E501
          flush=True)
    rows = []
    part_b = {}
    choice = OURS_CHOICE
    for cond, noise, ptol, atol, limit in (
            ('noise-free images', None, PAPER_POS_TOL, PAPER_ANG_TOL, 10),
            ('image noise', Noise(), pos_tol, ang_tol, 15)):
        crit = StopCriteria(ptol, atol, max_iterations=300, divergence_iterations=1000)
        for name, config in (('paper', PAPER), ('ours', OURS)):
            pipe = Pipeline(binning, image_noise=noise, seed=7)
            run = run_servo(pipe, choice, config, crit)
            rows.append((f'{name}, {cond}', run))
            part_b[f'{name}, {cond}'] = {'runs': run, 'summary': _summary(run),
                                         'limit': limit if name == 'ours' else None}
        paper_run = part_b[f'paper, {cond}']['runs']
        ours_run = part_b[f'ours, {cond}']['runs']
        over = [v for v in ours_run['overshoot'] if v is not None]
        print(f'{cond:18s} (tol {ptol * 1e3:.4f} mm, {math.degrees(atol):.4f} deg): '
              f'paper config {paper_run["iterations"]} it ({paper_run["state"]}), '
              f'ours {ours_run["iterations"]} it ({ours_run["state"]}, limit {limit}), '
              f'max overshoot ours {100 * max(over):.2f} % '
              f'(paper {100 * max(v for v in paper_run["overshoot"] if v is not None):.2f} %); '
              f'max |e_y| (initial 0) ours {_summary(ours_run)["max_abs_e_y_mm"]:.2f} mm, '
              f'paper {_summary(paper_run)["max_abs_e_y_mm"]:.2f} mm', flush=True)
    plot_best(rows, os.path.join(args.out, 'best_vs_paper.png'))
    report['part_b'] = part_b
    report['seconds'] = time.perf_counter() - t_start
    atomic.write_text(os.path.join(args.out, 'fig8.json'), json.dumps(report, indent=1))
    os.chmod(os.path.join(args.out, 'fig8.json'), 0o644)
    print(f'wrote {args.out} in {report["seconds"]:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
