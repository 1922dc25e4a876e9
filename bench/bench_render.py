"""Benchmark of slvs_sim.render: geometry and pattern frames, beside naive numpy baselines.

For 1280 x 1024 and 2560 x 2048 at the paper's desired pose, 20 frames (the default dual
frequency set), prints the best of several runs (ms):
- geometry: `Renderer.geometry` (ray trace, projector visibility and projection, shading);
- naive geometry: the same maths on every pixel with np.where, float64, no compaction;
- frames: `Renderer.frames`, 20 noisy 8-bit frames (float32, lit pixels only, cos/sin of
  each group once);
- frames, no noise: the same without noise (quantisation only);
- naive frames: a per-frame float64 numpy loop over the whole image (cos per frame,
  float64 normals), the same model;
- noise floor: drawing 20 float32 standard-normal images alone (the cost of the noise);
- realistic world: geometry and 20 frames in slvs_sim/config/world_realistic.yaml (every
  effect on: specular, albedo, fall-off, defocus, 4 x 4 edge supersampling, flicker,
  gamma LUT, imperfect joint), as ratios to the ideal world of the same run, and beside
  the old path (the frozen pre-numba renderer slvs_sim/test/world_realistic_reference_render.py,
  same world, 3 frames) and a plain copy of one float32 frame (the memory floor). Each
  realistic figure is given as wall time and as CPU time of the process (all threads,
  time.process_time: what one core spends, less sensitive to the load than wall time),
  with the frame rate it allows against the camera's 60 fps (16.7 ms).
Run: python bench/bench_render.py [--quick] [--no-old]
"""

import argparse
import os
import sys
import time

import cv2
import numpy as np
from slvs_phase.calibration import default_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_sim.render import Noise, Radiometry, Renderer
from slvs_sim.scene import PipeScene
from slvs_sim.world import load_world

from machine import print_machine  # bench/machine.py (beside this script)

S_DESIRED = [0.05, 0.0, 0.45, 0.8, 1.0]


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def best_wall_cpu(fn, repeat):
    """Best wall and best process CPU time of `fn` over `repeat` runs, ms."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * min(wall), 1e3 * min(cpu)


def old_renderer(rig, world, scene, ps):
    """The frozen renderer of before the numba kernels (slvs_sim/test), same world."""
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        'slvs_sim', 'test')
    sys.path.insert(0, here)
    import world_realistic_reference_render as ref
    optics = dict(vars(world.optics))
    optics.pop('subsample_rooks', None)
    return ref.Renderer(rig, world.apply_to_scene(scene), ps, noise=ref.Noise(),
                        radiometry=ref.Radiometry(**vars(world.radiometry)),
                        optics=ref.Optics(**optics))


def realistic(rig, scene, ps, c_T_pipe, repeat, with_old):
    """Geometry and per-frame figures of the realistic world, new path beside the old."""
    w = load_world('realistic')
    rr = Renderer(rig, w.apply_to_scene(scene), ps, noise=w.noise, radiometry=w.radiometry,
                  optics=w.optics)
    rng = np.random.default_rng(0)
    rr.frame(rr.geometry(c_T_pipe), ps.patterns()[0], rng)      # numba kernels loaded
    g_wall, g_cpu = best_wall_cpu(lambda: rr.geometry(c_T_pipe), repeat)
    gr = rr.geometry(c_T_pipe)
    f_wall, f_cpu = best_wall_cpu(lambda: rr.frames(gr, rng), repeat)
    f_wall, f_cpu = f_wall / ps.count, f_cpu / ps.count
    img = rr.signal(gr, ps.patterns()[0])
    c_wall, c_cpu = best_wall_cpu(lambda: img.copy(), 5 * repeat)
    print('  realistic world (wall / CPU ms; 60 fps = 16.7 ms per frame):')
    print(f'    geometry pass   {g_wall:8.1f} / {g_cpu:8.1f}')
    print(f'    per frame       {f_wall:8.2f} / {f_cpu:8.2f}   -> {1e3 / f_wall:5.1f} / '
          f'{1e3 / f_cpu:5.1f} fps   plain copy of a frame {c_wall:5.2f} / {c_cpu:5.2f}')
    print(f'    20 frames + geometry {g_wall + ps.count * f_wall:8.1f} / '
          f'{g_cpu + ps.count * f_cpu:8.1f}   a 60 fps camera: {1e3 * ps.count / 60.0:.0f}')
    if with_old:
        old = old_renderer(rig, w, scene, ps)
        o_wall, o_cpu = best_wall_cpu(lambda: old.geometry(c_T_pipe), 1)
        go = old.geometry(c_T_pipe)
        pats = ps.patterns()[:3]
        of_wall, of_cpu = best_wall_cpu(lambda: [old.frame(go, p, rng) for p in pats], 1)
        of_wall, of_cpu = of_wall / len(pats), of_cpu / len(pats)
        print(f'    old path: geometry {o_wall:8.1f} / {o_cpu:8.1f}   per frame '
              f'{of_wall:8.2f} / {of_cpu:8.2f}   speed-up geometry {o_wall / g_wall:5.1f} x, '
              f'frame {of_wall / f_wall:5.1f} x (wall)')
    return g_wall, f_wall


def naive_geometry(rig, scene, c_T_pipe):
    """Every pixel through the same formulas, float64, np.where instead of compaction."""
    cam, proj = rig.camera, rig.projector
    U, V = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                       np.arange(cam.height, dtype=np.float64))
    rays = np.stack([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, np.ones_like(U)], -1)
    pipe_T_c = np.linalg.inv(c_T_pipe)
    d = rays @ pipe_T_c[:3, :3].T
    o = pipe_T_c[:3, 3]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[0] * d[..., 0] + o[1] * d[..., 1]
    c = o[0] ** 2 + o[1] ** 2 - scene.radius ** 2
    disc = b * b - a * c
    hit = (disc > 0) & (b < 0)
    t = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.nan)
    X = o + t[..., None] * d
    z = X[..., 2]
    on = hit & (np.abs(z) >= scene.gap / 2) & (np.abs(z) <= scene.gap / 2 + scene.length)
    n = np.concatenate([X[..., :2] / scene.radius, np.zeros_like(z)[..., None]], -1)
    pipe_T_p = pipe_T_c @ np.linalg.inv(rig.p_T_c)
    lv = pipe_T_p[:3, 3] - X
    cos_i = (n * lv).sum(-1) / np.linalg.norm(lv, axis=-1)
    Xp = X @ np.linalg.inv(pipe_T_p)[:3, :3].T + np.linalg.inv(pipe_T_p)[:3, 3]
    up = proj.fx * Xp[..., 0] / Xp[..., 2] + proj.cx
    vp = proj.fy * Xp[..., 1] / Xp[..., 2] + proj.cy
    lit = on & (cos_i > 0) & (up >= -0.5) & (up <= proj.width - 0.5) & (vp >= -0.5) \
        & (vp <= proj.height - 0.5)
    return np.where(lit, up, np.nan), np.where(lit, 160.0 * cos_i, 0.0), \
        np.where(on, 15.0, 0.0)


def naive_frames(ps, up, shading, ambient, rng, read=2.0, e_per_dn=40.0):
    """Per-frame float64 loop over the whole image: pattern, noise, rounding, clipping."""
    x = np.nan_to_num(up)
    out = np.empty((ps.count,) + up.shape, np.uint8)
    for p in ps.patterns():
        s = ambient + shading * ps.intensity(p, x)
        s = s + np.sqrt(read ** 2 + s / e_per_dn) * rng.standard_normal(s.shape)
        out[p.index] = np.clip(np.round(s), 0, 255).astype(np.uint8)
    return out


def main():
    print_machine()
    # one core, as sim_camera runs it (its main sets the same)
    cv2.setNumThreads(1)
    ap = argparse.ArgumentParser(description='slvs_sim renderer benchmark')
    ap.add_argument('--quick', action='store_true', help='one run each, 1280 x 1024 only')
    ap.add_argument('--ideal-only', action='store_true', help='leave out the realistic world')
    ap.add_argument('--no-old', action='store_true', help='leave out the old-path baseline')
    a = ap.parse_args()
    repeat = 1 if a.quick else 3
    ps = default_pattern_set()
    scene = PipeScene()
    c_T_pipe = pose_from_features(S_DESIRED)
    print(f'slvs_sim renderer, {ps.count} frames, desired pose, best of {repeat} (ms)')
    for binning in ((2,) if a.quick else (2, 1)):
        rig = default_rig(binning)
        H, W = rig.camera.height, rig.camera.width
        r = Renderer(rig, scene, ps, noise=Noise(), radiometry=Radiometry())
        r_clean = Renderer(rig, scene, ps, noise=None)
        g = r.geometry(c_T_pipe)
        rng = np.random.default_rng(0)
        r.frames(g, rng)                    # numba kernels loaded before timing
        t_geom = best(lambda: r.geometry(c_T_pipe), repeat)
        t_geom_naive = best(lambda: naive_geometry(rig, scene, c_T_pipe), repeat)
        t_frames = best(lambda: r.frames(g, rng), repeat)
        t_clean = best(lambda: r_clean.frames(g), repeat)
        up, sh, amb = naive_geometry(rig, scene, c_T_pipe)
        t_naive = best(lambda: naive_frames(ps, up, sh, amb, rng), repeat)
        t_floor = best(lambda: [rng.standard_normal((H, W), dtype=np.float32)
                                for _ in range(ps.count)], repeat)
        print(f'{W} x {H}:')
        print(f'  geometry          {t_geom:8.1f}   naive geometry {t_geom_naive:8.1f}   '
              f'ratio naive / ours {t_geom_naive / t_geom:5.2f}')
        print(f'  frames            {t_frames:8.1f}   naive frames   {t_naive:8.1f}   '
              f'ratio naive / ours {t_naive / t_frames:5.2f}')
        print(f'  frames, no noise  {t_clean:8.1f}   noise floor    {t_floor:8.1f}   '
              f'frames / floor {t_frames / t_floor:5.2f}')
        print(f'  per frame         {t_frames / ps.count:8.2f}   geometry + 20 frames '
              f'{t_geom + t_frames:8.1f}')
        if not a.ideal_only:
            t_rgeom, t_rframe = realistic(rig, scene, ps, c_T_pipe, repeat, not a.no_old)
            print('  ideal vs realistic world (wall):')
            print(f'    geometry pass   ideal {t_geom:8.1f}   realistic {t_rgeom:8.1f}   '
                  f'{t_rgeom / t_geom:4.1f} x ideal')
            print(f'    per frame       ideal {t_frames / ps.count:8.2f}   realistic '
                  f'{t_rframe:8.2f}   {t_rframe * ps.count / t_frames:4.1f} x ideal')


if __name__ == '__main__':
    main()
