"""Feature extraction: speed at 2560 x 2048 and 1280 x 1024, accuracy on simulated renders.

    python bench/bench_features.py [--renders 50] [--rotated-renders 10] [--skip-accuracy]
                                   [--seam-shifts 11] [--skip-seam]

Speed: median wall time of `extract` per method on a noisy synthetic map (exact U_p plus
0.1 px Gaussian noise, the decoder's noise level), beside baselines measured in the same
run: a plain pass over the map (np.isfinite(...).sum()), the paper-faithful variant
(integer maximum, plain least squares), the default route on the numpy reference path
('generatrix numpy', backend='numpy'; the default uses the serial numba kernels, warmed
up first), on the parallel numba kernels ('... parallel', threads=0: all cores) and the
previous route ('generatrix iterate': three fits per row from the run's centre, debias
tolerance 1e-9); the 90th percentile of the wall time and the process CPU time (all
threads) beside, and the load average before the speed part (parallel kernels lose their
gain, and more, on a loaded machine).
Accuracy: the simulator renders 8-bit frames (read noise 2 DN, shot noise, modulation
80 DN, 10 + 10 steps) at 1280 x 1024, the decoder decodes them, and the errors against
the ground truth are reported as mean and 1-sigma (std) and RMS over the renders, at the
paper's desired and initial poses, for the default generatrix route, the cylinder fit and
the paper-faithful variant, then with the projector rotated 5 and 10 deg.
Seam over sub-pixel shifts (issue 13): the pipe moved along its axis by --seam-shifts
steps over one row pitch (0.28 mm at 0.45 m) at u = w = 0 (s = [0.05, 0, 0.45, 0, 0], the
demo's geometry) and at the paper's desired and initial poses, rendered in the ideal world
with pixel-area integration (8 x 8 n-rooks sub-rays; and the 4 x 4 square grid of the
realistic preset) and in the realistic world (slvs_sim/config/world_realistic.yaml, and
the same with n-rooks sub-rays), decoded, and the seam y_s of the same maps from the
binary centroid (no modulation map: before) and from the gap's edges in the modulation map
(after): mean, peak-to-peak and max |error| over the shifts (um), and the seam stage's
median time with and without the edges.
"""

import argparse
import math
import os
import time

import numpy as np
from scipy.spatial.transform import Rotation

from slvs_phase.calibration import default_rig, Rig
from slvs_phase.cylinder import render_phase_map
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.generatrix import GeneratrixParams
from slvs_phase.geometry import make_pose

from machine import print_machine  # bench/machine.py (beside this script)

DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)
INITIAL = (0.03, 0.0, 0.5, 0.5, -0.2)
VARIANTS = {
    'generatrix': ExtractionParams(),
    'generatrix parallel': ExtractionParams(threads=0),
    'generatrix iterate': ExtractionParams(
        generatrix=GeneratrixParams(centring='iterate', debias_tolerance=1e-9)),
    'generatrix numpy': ExtractionParams(backend='numpy'),
    'cylinder_fit': ExtractionParams(method='cylinder_fit'),
    'cylinder_fit parallel': ExtractionParams(method='cylinder_fit', threads=0),
    'paper': ExtractionParams(generatrix=GeneratrixParams.paper()),
    'subpixel, no debias': ExtractionParams(generatrix=GeneratrixParams(debias_iterations=0)),
    'debias, plain LS': ExtractionParams(generatrix=GeneratrixParams(robust=False)),
}


def rotated_rig(angle_deg, axis=(0.4, 1.0, -0.3)):
    rig = default_rig(2)
    ax = np.asarray(axis, float) / np.linalg.norm(axis)
    p_R_c = Rotation.from_rotvec(np.radians(angle_deg) * ax).as_matrix().T
    return Rig(rig.camera, rig.projector, make_pose(p_R_c, -p_R_c @ [-0.1, 0.0, 0.0]),
               rig.e_T_c, rig.e_T_t)


def median_time(fn, repeat, cpu=False):
    """Median wall time (s) of fn().

    With `cpu`, also its 90th percentile and the median CPU time of the process (all
    threads: the parallel kernels' workers count, spinning included).
    """
    fn()
    ts, cs = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    if not cpu:
        return float(np.median(ts))
    return float(np.median(ts)), float(np.percentile(ts, 90)), float(np.median(cs))


def speed(repeat):
    load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    print(f'## speed (median of {repeat}, wall ms; ratio to the plain pass and process CPU ms '
          f'in brackets); load average {load}')
    rng = np.random.default_rng(0)
    for binning in (1, 2):
        rig = default_rig(binning)
        for name, s in (('desired', DESIRED), ('initial', INITIAL)):
            up = render_phase_map(rig, pose_from_features(s))
            up = (up + rng.normal(0, 0.1, up.shape)).astype(np.float32)
            base, _, base_cpu = median_time(lambda: int(np.isfinite(up).sum()), repeat, True)
            line = [f'{rig.camera.width} x {rig.camera.height} {name}: plain pass '
                    f'{base * 1e3:.1f} (cpu {base_cpu * 1e3:.1f})']
            for v in ('paper', 'generatrix', 'generatrix parallel', 'generatrix iterate',
                      'generatrix numpy', 'cylinder_fit', 'cylinder_fit parallel'):
                t, t90, c = median_time(lambda: extract(up, rig, VARIANTS[v]), repeat, True)
                line.append(f'{v} {t * 1e3:.1f} ({t / base:.1f}x; p90 {t90 * 1e3:.1f}; '
                            f'cpu {c * 1e3:.1f}, {c / base_cpu:.1f}x)')
            res = extract(up, rig)
            st = ', '.join(f'{k} {v * 1e3:.1f}' for k, v in res.timings.items())
            print('  ' + ';\n    '.join(line))
            print(f'    generatrix stages (ms): {st}')


def accuracy(n, rigs, variants):
    from slvs_phase.decode import decode
    from slvs_phase.patterns import default_pattern_set
    from slvs_sim import ground_truth as gt
    from slvs_sim.render import Noise, Renderer
    from slvs_sim.scene import PipeScene
    ps = default_pattern_set()
    for rig_name, rig in rigs:
        ren = Renderer(rig, PipeScene(), ps, noise=Noise())
        for pose_name, s in (('desired', DESIRED), ('initial', INITIAL)):
            rng = np.random.default_rng(2024)
            T = pose_from_features(s, roll=0.3)
            geom = ren.geometry(T)
            true = gt.features(T)
            d0 = np.array([true[3], 1.0, true[4]])
            d0 /= np.linalg.norm(d0)
            errs = {v: [] for v in variants}
            invalid = dict.fromkeys(variants, 0)
            for _ in range(n):
                up = decode(ren.frames(geom, rng), ps).up
                for v in variants:
                    res = extract(up, rig, VARIANTS[v])
                    if not res.axis_valid or not res.seam_valid:
                        invalid[v] += 1
                        continue
                    e = res.s - true
                    ang = math.degrees(math.acos(min(1.0, abs(float(res.axis.direction @ d0)))))
                    errs[v].append((e[0], e[2], math.hypot(e[0], e[2]), ang, e[1]))
            print(f'## accuracy, {rig_name}, {pose_name} pose, {n} renders '
                  f'(mm, mm, mm, deg, mm)')
            for v in variants:
                a = np.array(errs[v])
                if a.size == 0:
                    print(f'  {v:22s} all invalid')
                    continue
                a[:, [0, 1, 2, 4]] *= 1e3
                rms = np.sqrt(np.mean(a ** 2, axis=0))
                print(f'  {v:22s} x_o mean {a[:, 0].mean():+.4f} sd {a[:, 0].std():.4f} | '
                      f'z_o mean {a[:, 1].mean():+.4f} sd {a[:, 1].std():.4f} | '
                      f'point rms {rms[2]:.4f} | dir rms {rms[3]:.4f} sd {a[:, 3].std():.4f} | '
                      f'seam y mean {a[:, 4].mean():+.4f} sd {a[:, 4].std():.4f}'
                      + (f' | invalid {invalid[v]}' if invalid[v] else ''))


def seam_shifts(n_shifts):
    from dataclasses import replace
    from slvs_phase.decode import decode
    from slvs_phase.patterns import default_pattern_set
    from slvs_sim import ground_truth as gt
    from slvs_sim.render import Noise, Optics, Renderer
    from slvs_sim.scene import PipeScene
    from slvs_sim.world import load_world
    ps = default_pattern_set()
    rig = default_rig(2)
    real = load_world('realistic')
    worlds = {
        'ideal + pixel area 8x8 rooks': (PipeScene(), Noise(), None,
                                         Optics(supersampling=8, subsample_rooks=True)),
        'ideal + pixel area 4x4 grid': (PipeScene(), Noise(), None, Optics(supersampling=4)),
        'realistic (preset)': (real.apply_to_scene(PipeScene()), real.noise,
                               real.radiometry, real.optics),
        'realistic + 4x4 rooks': (real.apply_to_scene(PipeScene()), real.noise,
                                  real.radiometry, replace(real.optics, subsample_rooks=True)),
    }
    poses = {'u=w=0': (0.05, 0.0, 0.45, 0.0, 0.0), 'desired': DESIRED, 'initial': INITIAL}
    load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    print(f'## seam y_s over {n_shifts} axial shifts in one row pitch (0.28 mm), 1280 x 1024, '
          f'roll 0 (um: mean, peak-to-peak, max |e|); load average {load}')
    t_bin, t_edge = [], []
    for wname, (scene, noise, rad, optics) in worlds.items():
        kw = {} if rad is None else {'radiometry': rad}
        ren = Renderer(rig, scene, ps, noise=noise, optics=optics, **kw)
        for pname, s in poses.items():
            e = {'binary': [], 'edges': []}
            bad, fallbacks = 0, []
            for k, dy in enumerate(np.linspace(0.0, 0.28e-3, n_shifts)):
                x, ys, z, u, w = s
                T = pose_from_features((x, ys + dy, z, u, w), 0.0)
                d = decode(ren.frames(ren.geometry(T), np.random.default_rng(k),
                                      start_time=0.37 * k), ps)
                true = gt.features(T)
                before = extract(d.up, rig)
                after = extract(d.up, rig, modulation=d.modulation)
                if not (before.seam_valid and after.seam_valid):
                    bad += 1
                    continue
                t_bin.append(before.timings['seam'])
                t_edge.append(after.timings['seam'])
                if after.seam_method != 'edges':
                    fallbacks.append(after.seam_fallback_reason)
                e['binary'].append(before.s[1] - true[1])
                e['edges'].append(after.s[1] - true[1])
            parts = []
            for m, v in e.items():
                a = np.array(v) * 1e6
                parts.append(f'{m} {a.mean():+7.1f} p-p {np.ptp(a):6.1f} '
                             f'max {np.abs(a).max():6.1f}' if a.size else f'{m} -')
            extra = (f' | invalid {bad}' if bad else '') + (
                f' | binary fallback {len(fallbacks)}: {fallbacks[0]}' if fallbacks else '')
            print(f'  {wname:30s} {pname:8s} ' + ' | '.join(parts) + extra, flush=True)
    print(f'  seam stage median (ms, same maps): binary {1e3 * np.median(t_bin):.2f}, '
          f'binary + edges {1e3 * np.median(t_edge):.2f}')


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--renders', type=int, default=50)
    ap.add_argument('--rotated-renders', type=int, default=10)
    ap.add_argument('--repeat', type=int, default=15)
    ap.add_argument('--skip-accuracy', action='store_true')
    ap.add_argument('--skip-speed', action='store_true')
    ap.add_argument('--seam-shifts', type=int, default=11)
    ap.add_argument('--skip-seam', action='store_true')
    args = ap.parse_args()
    from slvs_phase.extraction_backend import backend
    backend('auto').warm_up(parallel=not args.skip_speed)
    if not args.skip_speed:
        speed(args.repeat)
    if not args.skip_accuracy:
        accuracy(args.renders, [('parallel rig', default_rig(2))],
                 [v for v in VARIANTS if not v.endswith('parallel')])
        if args.rotated_renders:
            accuracy(args.rotated_renders,
                     [(f'projector rotated {a:g} deg', rotated_rig(a)) for a in (5.0, 10.0)],
                     ['generatrix', 'cylinder_fit'])
    if not args.skip_seam and args.seam_shifts > 1:
        seam_shifts(args.seam_shifts)


if __name__ == '__main__':
    main()
