"""What limits the feature accuracy in a real cell: one world effect at a time, then all.

    python bench/bench_realism.py [--renders 4] [--binning 2] [--skip-margin] [--skip-table]
                                  [--only NAME] [--axis-model two_pipe | single_line]

For the ideal world, each effect of the realistic world (slvs_sim/config/world_realistic
.yaml) turned on alone, and the whole realistic world, at the paper's desired and initial
poses and at u = w = 0 (s = [0.05, 0, 0.45, 0, 0], the demo's geometry): renders noisy
8-bit frames at 1280 x 1024 (10 + 10 steps), decodes them (slvs_phase.decode), extracts
the features (slvs_phase.extraction.extract, default generatrix route; axis model
--axis-model, default the extraction's: two_pipe) and prints, against
the ground truth of the reference axis (slvs_sim.scene: the pipe frame), the bias (mean)
and spread (sd) of x_o, z_o and y_s (um) and the mean axis-direction error (mdeg), and
how many renders gave no valid features (with the first reason). The robot errors change
where the camera is, not what it sees: they are not in this table (test_world_robot.py).

Then the exposure margin: the light (projector and ambient) scaled by 1/16 .. 16 in the
realistic world with rough (GGX alpha 0.3) and polished (0.05) steel, one render per
multiplier and pose: the multipliers at which extraction is valid at all three poses and
the widest contiguous valid range around 1 (max / min). The machine line comes first.
"""

import argparse
import math
import os
import sys
import time

import numpy as np

from machine import print_machine  # bench/machine.py (beside this script)

POSES = {'desired': (0.05, 0.0, 0.45, 0.8, 1.0), 'initial': (0.03, 0.0, 0.5, 0.5, -0.2),
         'u=w=0': (0.05, 0.0, 0.45, 0.0, 0.0)}
ROLL = 0.0
MULTIPLIERS = (0.0625, 0.09, 0.125, 0.18, 0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6,
               8.0, 11.0, 16.0)

#: each effect: the world sections and keys it takes from the realistic preset
EFFECTS = {
    'specular (GGX a 0.3)': {'radiometry': ('specular_weight', 'specular_roughness',
                                            'fresnel_f0')},
    'albedo (scale, ink)': {'scene': ('albedo_variation', 'albedo_length', 'albedo_seed',
                                      'ink_marks', 'ink_albedo', 'ink_width')},
    'inverse square': {'radiometry': ('reference_distance',)},
    'defocus (f/8 @ 0.45 m)': {'optics': ('aperture_m', 'focus_distance_m', 'focal_length_m')},
    'pixel area (4 x 4)': {'optics': ('supersampling',)},
    'ambient flicker': {'radiometry': ('flicker_depth', 'mains_hz', 'flicker_phase',
                                       'frame_rate', 'exposure_time')},
    'gamma 2.2 + 8-bit LUT': {'radiometry': ('gamma', 'gamma_compensation',
                                             'compensation_bits')},
    'gamma 2.2 uncompensated': {'radiometry': ('gamma',)},
    'ovality': {'scene': ('ovality', 'ovality_angle', 'ovality_angle_b')},
    'high-low': {'scene': ('high_low', 'high_low_angle')},
    'kink': {'scene': ('kink', 'kink_angle')},
    'gap variation': {'scene': ('gap_variation', 'gap_angle')},
    'tack in view': {'scene': ('tacks', 'tack_length', 'tack_height', 'tack_overlap'),
                     'extra': {'scene': {'tack_angle': 0.25}}},
}


def world_with(realistic, sections):
    """The ideal world with the listed keys taken from the realistic one."""
    from slvs_sim.world import World
    d = {'scene': {}, 'radiometry': {}, 'optics': {}}
    full = realistic.to_dict()
    for sec, keys in sections.items():
        if sec == 'extra':
            continue
        for k in keys:
            d[sec][k] = full[sec][k]
    for sec, kv in sections.get('extra', {}).items():
        d[sec].update(kv)
    return World.from_dict(d)


def run_case(world, rig, n, seed, scale=1.0, params=None):
    """Feature errors at each pose: {pose: (errors (m, 5 cols), invalid, reason)}."""
    from dataclasses import replace
    from slvs_phase.decode import decode
    from slvs_phase.extraction import extract, ExtractionParams
    from slvs_phase.patterns import default_pattern_set
    from slvs_phase.features import pose_from_features
    from slvs_sim import ground_truth as gt
    from slvs_sim.render import Renderer
    from slvs_sim.scene import PipeScene
    ps = default_pattern_set()
    params = ExtractionParams() if params is None else params
    rad = replace(world.radiometry, projector_dn=world.radiometry.projector_dn * scale,
                  ambient_dn=world.radiometry.ambient_dn * scale)
    ren = Renderer(rig, world.apply_to_scene(PipeScene()), ps, noise=world.noise,
                   radiometry=rad, optics=world.optics)
    out = {}
    timing = []
    for name, s in POSES.items():
        rng = np.random.default_rng(seed)
        T = pose_from_features(s, ROLL)
        t0 = time.perf_counter()
        geom = ren.geometry(T)
        true = gt.features(T)
        d0 = np.array([true[3], 1.0, true[4]])
        d0 /= np.linalg.norm(d0)
        errs, invalid, reason = [], 0, ''
        for k in range(n):
            t1 = time.perf_counter()
            frames = ren.frames(geom, rng, start_time=0.37 * k)
            timing.append((time.perf_counter() - t1) / ps.count)
            res = extract(decode(frames, ps).up, rig, params)
            if not (res.axis_valid and res.seam_valid):
                invalid += 1
                reason = reason or res.reason
                continue
            e = res.s - true
            ang = math.degrees(math.acos(min(1.0, abs(float(res.axis.direction @ d0)))))
            errs.append((e[0], e[2], e[1], ang))
        out[name] = (np.array(errs).reshape(-1, 4), invalid, reason,
                     time.perf_counter() - t0)
    return out, float(np.median(timing)) if timing else math.nan


def print_case(label, res, n):
    for pose, (a, invalid, reason, _) in res.items():
        head = f'  {label:26s} {pose:8s}'
        if a.shape[0] == 0:
            print(f'{head} all {n} invalid: {reason}')
            continue
        um = a[:, :3] * 1e6
        mean, sd = um.mean(0), um.std(0)
        line = (f'{head} x_o {mean[0]:+8.1f} sd {sd[0]:6.1f} | z_o {mean[1]:+8.1f} '
                f'sd {sd[1]:6.1f} | y_s {mean[2]:+8.1f} sd {sd[2]:6.1f} | '
                f'dir {1e3 * a[:, 3].mean():7.1f}')
        if invalid:
            line += f' | invalid {invalid}/{n}: {reason}'
        print(line, flush=True)


def margin(realistic, rig, alpha, seed):
    from dataclasses import replace
    w = replace(realistic, radiometry=replace(realistic.radiometry, specular_roughness=alpha))
    ok = []
    reasons = {}
    for m in MULTIPLIERS:
        res, _ = run_case(w, rig, 1, seed, scale=m)
        bad = [p for p, (a, inv, why, _) in res.items() if inv]
        ok.append(not bad)
        if bad:
            reasons[m] = '; '.join(f'{p}: {res[p][2]}' for p in bad)
        print(f'    alpha {alpha:4.2f} x {m:5.2f}: ' + ('valid at all poses' if not bad
              else f'invalid at {reasons[m]}'), flush=True)
    i = MULTIPLIERS.index(1.0)
    if not ok[i]:
        return None
    lo = hi = i
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    while hi < len(ok) - 1 and ok[hi + 1]:
        hi += 1
    return MULTIPLIERS[lo], MULTIPLIERS[hi]


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--renders', type=int, default=4, help='noisy renders per case and pose')
    ap.add_argument('--binning', type=int, default=2, choices=(1, 2, 4),
                    help='2: 1280 x 1024 (default), 4: 640 x 512 (quick), 1: 2560 x 2048')
    ap.add_argument('--skip-margin', action='store_true')
    ap.add_argument('--skip-table', action='store_true')
    ap.add_argument('--only', default='', help='run only the effects whose name has this')
    ap.add_argument('--seed', type=int, default=2024)
    ap.add_argument('--axis-model', default='two_pipe', choices=('two_pipe', 'single_line'),
                    help='axis model of the extraction (slvs_phase.generatrix.AxisModelParams)')
    a = ap.parse_args()
    from slvs_phase.extraction import ExtractionParams
    from slvs_phase.generatrix import AxisModelParams
    params = ExtractionParams(axis_model=AxisModelParams(model=a.axis_model))
    from slvs_phase.calibration import default_rig
    from slvs_phase.extraction_backend import backend
    from slvs_sim.world import load_world, World
    backend('auto').warm_up(parallel=False)
    rig = default_rig(1)
    if a.binning != 1:
        rig.camera = rig.camera.scaled(a.binning)
    realistic = load_world('realistic')
    print(f'world: realistic = {os.path.relpath(os.path.join(os.path.dirname(__file__), ".."))}'
          f'/slvs_sim/config/world_realistic.yaml; {rig.camera.width} x {rig.camera.height}, '
          f'{a.renders} renders per case and pose, roll {ROLL}, seed {a.seed}, axis model '
          f'{a.axis_model}; load '
          + ' '.join(f'{x:.2f}' for x in os.getloadavg()))
    if not a.skip_table:
        print('## feature bias (mean) and spread (sd) against the reference axis: x_o, z_o, y_s '
              'um; dir = mean axis-direction error, mdeg')
    cases = [('ideal', World())]
    cases += [(k, world_with(realistic, v)) for k, v in EFFECTS.items()]
    cases += [('all (realistic)', realistic)]
    for label, w in cases:
        if a.skip_table or (a.only and a.only not in label):
            continue
        res, per_frame = run_case(w, rig, a.renders, a.seed, params=params)
        geo = max(r[3] for r in res.values())
        print_case(label, res, a.renders)
        print(f'  {"":26s} render {per_frame * 1e3:.0f} ms per frame; '
              f'{geo:.1f} s per pose (geometry + {a.renders} x 20 frames + decode + extract)',
              flush=True)
    if not a.skip_margin:
        print('## exposure margin: light x m (projector and ambient), realistic world, '
              'valid = axis and seam valid at desired, initial and u=w=0')
        for alpha in (0.3, 0.05):
            rng_ok = margin(realistic, rig, alpha, a.seed)
            if rng_ok is None:
                print(f'  alpha {alpha}: not valid at x 1')
            else:
                print(f'  alpha {alpha}: valid x {rng_ok[0]:g} .. x {rng_ok[1]:g} '
                      f'(range {rng_ok[1] / rng_ok[0]:.1f} x)', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
