"""Exposure control and HDR capture against the simulator's physics (the measured defaults).

    python bench/bench_exposure.py [--binning 4] [--captures 6]

Realistic world (slvs_sim/config/world_realistic.yaml), the paper's desired and initial
poses and u = w = 0 (bench_realism's). An exposure of m x nominal is the light (projector
and ambient) x m before noise and saturation, as sim_camera renders a PatternRequest's
exposure_time.

1. Control: from a start of x 0.25, x 2 and x 4 the driver's controller
   (slvs_phase.acquisition.exposure, the trigger_driver's defaults) runs capture after
   capture on the driver-side statistics; per capture the exposure, saturated fraction,
   modulation p90 and whether the extraction is valid (axis and seam).
2. HDR: polished (GGX alpha 0.05) and rough steel at exposures beyond the single-exposure
   margin, one exposure against a 2- and 3-exposure bracket (hdr_ratio 2, 4): valid
   fraction of the (fused) map and extraction validity.
"""

import argparse
from dataclasses import replace
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine import print_machine  # noqa: E402

POSES = {'desired': (0.05, 0.0, 0.45, 0.8, 1.0), 'initial': (0.03, 0.0, 0.5, 0.5, -0.2),
         'u=w=0': (0.05, 0.0, 0.45, 0.0, 0.0)}
ROLL = 0.0


class Cell:
    """The realistic world at one pose; frames at an exposure multiplier."""

    def __init__(self, rig, alpha, pose, seed=1):
        from slvs_phase.features import pose_from_features
        from slvs_phase.patterns import default_pattern_set
        from slvs_sim.render import Renderer
        from slvs_sim.scene import PipeScene
        from slvs_sim.world import load_world
        w = load_world('realistic')
        rad = replace(w.radiometry, specular_roughness=alpha)
        self.ps = default_pattern_set()
        self.rig = rig
        self.ren = Renderer(rig, w.apply_to_scene(PipeScene()), self.ps, noise=w.noise,
                            radiometry=rad, optics=w.optics)
        self.geom = self.ren.geometry(pose_from_features(pose, ROLL))
        self.rng = np.random.default_rng(seed)

    def frames(self, m):
        return [self.ren.frame(self.geom, p, self.rng, self.ren.frame_time(p), light_scale=m)
                for p in self.ps.patterns()]


def evaluate(cell, members):
    """(valid fraction, extraction valid, reason) of one capture (list of frame lists)."""
    from slvs_phase.decode import decode
    from slvs_phase.extraction import extract
    from slvs_phase.hdr import fused_result
    results = [decode(np.stack(f), cell.ps) for f in members]
    r = results[0] if len(results) == 1 else fused_result(results)[0]
    ex = extract(r.up, cell.rig)
    ok = bool(ex.axis_valid and ex.seam_valid)
    return r.valid_fraction, ok, '' if ok else ex.reason


def control(cell, start, n, max_saturated, nominal=0.008):
    from slvs_phase.acquisition.exposure import (
        capture_statistics, ExposureParams, ExposurePlanner, member_statistics)
    planner = ExposurePlanner(ExposureParams(max_saturated=max_saturated), control=True,
                              initial=start * nominal)
    rows = []
    for _ in range(n):
        (e,) = planner.plan()
        f = cell.frames(e / nominal)
        st = capture_statistics([member_statistics(f, cell.ps.patterns())])
        vf, ok, why = evaluate(cell, [f])
        rows.append((e / nominal, st.saturated / max(st.lit, 1), st.modulation_p90_dn, vf, ok,
                     why))
        planner.observe([(f, cell.ps.patterns())])
    return rows


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--binning', type=int, default=4, choices=(2, 4))
    ap.add_argument('--captures', type=int, default=6)
    ap.add_argument('--skip-control', action='store_true')
    ap.add_argument('--skip-hdr', action='store_true')
    ap.add_argument('--alpha', type=float, nargs='+', default=[0.3, 0.05],
                    help='GGX roughness of the steel (0.3 rough, 0.05 polished)')
    ap.add_argument('--max-saturated', type=float, default=0.02,
                    help="the controller's tolerated saturated fraction (the driver's default)")
    a = ap.parse_args()
    from slvs_phase.calibration import default_rig
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(a.binning // 2)
    print(f'# {rig.camera.width} x {rig.camera.height}, realistic world')
    if not a.skip_control:
        print('## control: exposure (x nominal) / saturated % / p90 DN / valid % / extraction')
        print(f'## max_saturated {a.max_saturated}')
        for alpha in a.alpha:
            for pose in POSES:
                cell = Cell(rig, alpha, POSES[pose])
                for start in (0.25, 2.0, 4.0):
                    rows = control(cell, start, a.captures, a.max_saturated)
                    line = ' | '.join(f'x{m:.2f} {100 * s:.2f}% {p:.0f} {100 * v:.0f}% '
                                      f'{"ok" if ok else "FAIL"}'
                                      for m, s, p, v, ok, _ in rows)
                    print(f'  alpha {alpha:4.2f} {pose:8s} from x{start:4.2f}: {line}',
                          flush=True)
                    fails = [w for *_, ok, w in rows if not ok]
                    if fails:
                        print(f'      first failure: {fails[0]}')
    if not a.skip_hdr:
        print('## HDR: valid % and extraction, one exposure vs brackets around it')
        for alpha in a.alpha:
            for pose in POSES:
                cell = Cell(rig, alpha, POSES[pose])
                for m in (1.0, 2.0, 4.0):
                    out = []
                    single = cell.frames(m)
                    vf, ok, why = evaluate(cell, [single])
                    out.append(f'single {100 * vf:.1f}% {"ok" if ok else "FAIL"}')
                    for n, r in ((2, 4.0), (2, 2.0), (3, 4.0)):
                        k = (n - 1) / 2
                        ms = [m * r ** (i - k) for i in range(n)]
                        vfh, okh, whyh = evaluate(cell, [cell.frames(x) for x in ms])
                        out.append(f'{n}x r{r:g} {100 * vfh:.1f}% {"ok" if okh else "FAIL"}')
                    print(f'  alpha {alpha:4.2f} {pose:8s} x{m:4.2f}: ' + ' | '.join(out),
                          flush=True)


if __name__ == '__main__':
    main()
