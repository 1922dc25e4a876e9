"""Cycle time of one path point (MoveL + servo to convergence + store), variant (b).

    python bench/bench_path.py [--points 3] [--binning 2] [--composed] [--world ideal]
                               [--set NODE.PARAM=V] [--trace]

Runs the simulated cell through EGM (slvs_bringup.simrun), every node in its own process,
and reports per point: the cycle time (PathOptimizer record: move, servo, store), the
iterations, the time per iteration. Baselines measured in the same run, with the robot at
rest: capture -> features (the `capture` service then the next `features`: simulator
rendering 20 frames, transport, decoding, extraction) and the servo's fixed time per step
(step_time + settle_time). The projection to a 60 fps camera replaces the measured capture
by 20 frames / 60 fps + the measured decode + extract compute: each capture of the run is
timed from servo/status ('capturing' until the next move or the end), and the projection is
cycle - sum(captures) + count x (20 / 60 + compute). Goal (brief): <= 3 s per point at 60 fps.
"""

import argparse
import statistics
import tempfile
import time

import numpy as np

from machine import print_machine  # bench/machine.py (beside this script)


def capture_intervals(status, t0, t1):
    """Durations of the servo's captures in [t0, t1], s: 'capturing' until the next move/end.

    From servo/status: a capture starts with the WAITING_FEATURES status 'capturing' and
    ends with the next MOVING, CONVERGED or ABORTED status (features arrived and were used).
    """
    from slvs_msgs.msg import ServoStatus
    ends = (ServoStatus.MOVING, ServoStatus.CONVERGED, ServoStatus.ABORTED)
    out, start = [], None
    for t, state, message in list(status):
        if not t0 <= t <= t1:
            continue
        if state == ServoStatus.WAITING_FEATURES and message == 'capturing':
            start = t if start is None else start
        elif state in ends and start is not None:
            out.append(t - start)
            start = None
    return out


def main():
    print_machine()
    from slvs_sim.world import PRESETS
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--points', type=int, default=3)
    ap.add_argument('--binning', type=int, default=2, help='2: 1280 x 1024, 1: 2560 x 2048')
    ap.add_argument('--composed', action='store_true')
    ap.add_argument('--seed', type=int, default=2)
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='override a node parameter (YAML value), e.g. servo_controller.gain=5')
    ap.add_argument('--variant', choices=('sim_egm', 'sim_twist'), default='sim_egm')
    ap.add_argument('--trace', action='store_true', help='print the error of every iteration')
    ap.add_argument('--world', choices=PRESETS, default='ideal',
                    help="simulated world (slvs_sim/config/world_*.yaml); the demo's is "
                         'realistic')
    ns = ap.parse_args()
    import yaml
    overrides = {}
    for item in ns.set:
        key, sep, value = item.partition('=')
        node, dot, param = key.partition('.')
        if not (sep and dot and node and param):
            ap.error(f'--set wants NODE.PARAM=VALUE, got {item!r}')
        overrides.setdefault(node, {})[param] = yaml.safe_load(value)
    from slvs_bringup.result_store import PointResultStore
    from slvs_bringup.simrun import SimRun
    from slvs_phase.decode import decode
    from slvs_phase.extraction import extract
    from slvs_phase.features import pose_from_features
    from slvs_phase.patterns import default_pattern_set
    from slvs_sim.render import Renderer
    from slvs_sim.scene import PipeScene

    run_dir = tempfile.mkdtemp(prefix='slvs-bench-path-')
    sim = SimRun(ns.variant, run_dir, ns.points, ns.seed, camera_binning=ns.binning,
                 composed=ns.composed, overrides=overrides or None, log=lambda *a, **k: None,
                 world=ns.world)
    # compute baseline: decode + extract of one rendered sequence of this size, in-process
    rig = sim.scenario.rig_nominal
    ps = default_pattern_set()
    frames = Renderer(rig, PipeScene(), ps).render(
        pose_from_features([0.05, 0.0, 0.45, 0.0, 0.0]), np.random.default_rng(0))[1]
    decode(frames, ps)
    t = []
    for _ in range(3):
        t0 = time.perf_counter()
        extract(decode(frames, ps).up, rig)
        t.append(time.perf_counter() - t0)
    compute = min(t)
    sim.start()
    try:
        sim.teach()
        caps = []
        for _ in range(3):
            t0 = time.monotonic()
            sim.capture_features()
            caps.append(time.monotonic() - t0)
        capture = statistics.median(caps)
        from slvs_msgs.msg import ServoStatus
        status = []
        sim.peer.node.create_subscription(
            ServoStatus, 'servo/status',
            lambda m: status.append((time.monotonic(), m.state, m.message)), 100)
        store = PointResultStore(f'{run_dir}/points', sim.path.fingerprint(), ns.points)
        opt = sim.optimizer(store, out=lambda *a, **k: None)
        recs = []
        for k in range(ns.points):
            t0 = time.monotonic()
            recs.append(opt.run_point(k))
            recs[-1]['captures'] = capture_intervals(status, t0, time.monotonic())
    finally:
        sim.close()
    servo = sim.specs[[s.name for s in sim.specs].index('servo_controller')].params
    fixed = servo['step_time'] + servo['settle_time']
    at60 = 20 / 60 + compute
    w, h = rig.camera.width, rig.camera.height
    mode = 'composed' if ns.composed else 'separate processes'
    print(f'world {ns.world}, {w} x {h}, {mode}; baselines: capture -> features '
          f'{capture:.2f} s (sim), decode + extract {1e3 * compute:.0f} ms, servo step + '
          f'settle {fixed:.2f} s, 60 fps capture + compute {at60:.2f} s')
    print('captures: measured in the run (servo/status \'capturing\' to the next move or '
          'end); at 60 fps: cycle - their sum + their count x (20 / 60 s + decode + extract)')
    print(f'{"point":>6} {"conv":>5} {"iter":>5} {"cycle s":>8} {"move":>6} {"servo":>6} '
          f'{"store":>6} {"capt":>5} {"capt s":>7} {"at 60 fps s":>12} {"goal":>5}')
    if ns.trace:
        for r in recs:
            print(f'{r["name"]}: |e| per iteration (mm, mm, mm, mrad, mrad of x_o y_s z_o u w)')
            for it, e, tw in zip(r['trace']['iteration'], r['trace']['error'],
                                 r['trace']['twist']):
                print(f'   {it:3d}  ' + ' '.join(f'{1e3 * v:8.4f}' for v in e)
                      + '   twist mm/s, mrad/s ' + ' '.join(f'{1e3 * v:7.3f}' for v in tw))
    for r in recs:
        caps = r['captures']
        proj = r['duration'] - sum(caps) + len(caps) * at60
        tm = r['timing']
        print(f'{r["name"]:>6} {str(r["converged"]):>5} {r["iterations"]:5d} '
              f'{r["duration"]:8.2f} {tm["move"]:6.2f} {tm["servo"]:6.2f} {tm["finish"]:6.2f} '
              f'{len(caps):5d} {sum(caps):7.2f} {proj:12.2f} {3.0:5.1f}')


if __name__ == '__main__':
    main()
