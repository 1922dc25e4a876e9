"""Cycle time of one path point (MoveL + servo to convergence + store), variant (b).

    python bench/bench_path.py [--points 3] [--binning 2] [--composed] [--world ideal]
                               [--set NODE.PARAM=V] [--trace]

Runs the simulated cell through EGM (slvs_bringup.simrun), every node in its own process,
and reports per point: the cycle time (PathOptimizer record: MoveL, servo, store), the
iterations, the captures (servo/status 'capturing' until the next move or the end) and the
rest of the servo time (motion: steps, settles), and where each capture's time went
(`capture_stages`, from the stamps of small topics: shutter = request -> last frame,
publish, decode, extract, react). sim_camera paces its frames at its `frame_rate` (60 fps,
the GO-5000M), never faster, so the shutter stage is at least 19 / 60 s. Baselines of the
same run: capture -> features with the robot at rest (the `capture` service then the next
`features`), decode + extract of one sequence in this process, the servo's fixed time per
step (step_time + settle_time), a 60 fps camera's 20 frames. Goal (issue 15): <= 3 s a point.
"""

import argparse
import statistics
import tempfile
import time

import numpy as np

from machine import print_machine  # bench/machine.py (beside this script)


def capture_intervals(status, t0, t1):
    """The servo's captures in [t0, t1] as (start, end), s: 'capturing' until the next move/end.

    From servo/status (header stamps, system clock): a capture starts with the
    WAITING_FEATURES status 'capturing' and ends with the next MOVING, CONVERGED or ABORTED
    status (features arrived and were used).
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
            out.append((start, t))
            start = None
    return out


STAGES = ('shutter', 'publish', 'decode', 'extract', 'react')


def capture_stages(start, end, events):
    """Where one capture's time went, s per stage of STAGES (None if a stamp is missing).

    All times are system-clock stamps: `start` / `end` of the capture (servo/status);
    events['features']: (arrival, stamp) of each feature set (its stamp is the last
    frame's camera stamp); events['trigger'] / events['decode']: header stamps of the
    trigger_driver's 'sequence published' and the decoder's 'map published' diagnostics.
    shutter: request -> last frame's stamp; publish: -> the sequence's frames published by
    the trigger_driver; decode: -> map published; extract: -> features arrive; react: ->
    the servo's next status (its move or its end). The simulated rig requests a sequence's
    frames all at its first one (`slvs_phase.acquisition.sim_backend`, sequence mode) and
    a frame's stamp is its request's, so shutter is ~0 there and publish holds the frames'
    rendering, pacing and transport up to the published sequence.
    """
    feats = [f for f in events['features'] if start <= f[0] <= end]
    if not feats:
        return None
    t_feat, t_last = feats[-1]
    trig = [t for t in events['trigger'] if t_last <= t <= t_feat]
    dec = [t for t in events['decode'] if trig and trig[-1] <= t <= t_feat]
    if not (trig and dec):
        return None
    marks = (start, t_last, trig[-1], dec[-1], t_feat, end)
    return dict(zip(STAGES, (b - a for a, b in zip(marks, marks[1:]))))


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
        events = watch(sim.peer.node)
        sim.teach()
        caps, at_rest = [], []
        for _ in range(3):
            t0 = time.time()
            sim.capture_features()
            t1 = time.time()
            caps.append(t1 - t0)
            at_rest.append(capture_stages(t0, t1, events))
        capture = statistics.median(caps)
        store = PointResultStore(f'{run_dir}/points', sim.path.fingerprint(), ns.points)
        opt = sim.optimizer(store, out=lambda *a, **k: None)
        recs = []
        for k in range(ns.points):
            t0 = time.time()
            recs.append(opt.run_point(k))
            recs[-1]['captures'] = capture_intervals(events['status'], t0, time.time())
    finally:
        sim.close()
    servo = sim.specs[[s.name for s in sim.specs].index('servo_controller')].params
    fixed = servo['step_time'] + servo['settle_time']
    w, h = rig.camera.width, rig.camera.height
    mode = 'composed' if ns.composed else 'separate processes'
    fps = 60.0
    print(f'world {ns.world}, {w} x {h}, {mode}; baselines: capture -> features at rest '
          f'{capture:.2f} s (sim, median of 3; {_stages_text([at_rest])}), decode + extract '
          f'in-process {1e3 * compute:.0f} ms, servo step + settle {fixed:.2f} s, a '
          f'{fps:g} fps camera: 20 frames in {20 / fps:.2f} s')
    print("captures: from servo/status ('capturing' to the next move or end); stages, mean "
          'ms per capture: ' + ', '.join(STAGES) + ' (see capture_stages); motion = servo - '
          'captures (steps, settles, the last status)')
    print(f'{"point":>6} {"conv":>5} {"iter":>5} {"cycle s":>8} {"MoveL":>6} {"servo":>6} '
          f'{"store":>6} {"capt":>5} {"capt s":>7} {"motion s":>8} {"goal":>5}  stages')
    if ns.trace:
        for r in recs:
            print(f'{r["name"]}: |e| per iteration (mm, mm, mm, mrad, mrad of x_o y_s z_o u w)')
            for it, e, tw in zip(r['trace']['iteration'], r['trace']['error'],
                                 r['trace']['twist']):
                print(f'   {it:3d}  ' + ' '.join(f'{1e3 * v:8.4f}' for v in e)
                      + '   twist mm/s, mrad/s ' + ' '.join(f'{1e3 * v:7.3f}' for v in tw))
    every = []
    for r in recs:
        caps = r['captures']
        stages = [capture_stages(a, b, events) for a, b in caps]
        every.append(stages)
        tm = r['timing']
        spent = sum(b - a for a, b in caps)
        print(f'{r["name"]:>6} {str(r["converged"]):>5} {r["iterations"]:5d} '
              f'{r["duration"]:8.2f} {tm["move"]:6.2f} {tm["servo"]:6.2f} {tm["finish"]:6.2f} '
              f'{len(caps):5d} {spent:7.2f} {tm["servo"] - spent:8.2f} {3.0:5.1f}  '
              f'{_stages_text([stages])}')
    print(f'all points: {_stages_text(every)}')


def watch(node):
    """Subscribe the small topics capture_stages reads; returns their event lists."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from slvs_msgs.msg import ServoFeatures, ServoStatus
    events = {'status': [], 'trigger': [], 'decode': [], 'features': []}

    def diag(key):
        def on(msg):
            if msg.status and msg.status[0].level == DiagnosticStatus.OK:
                events[key].append(_s(msg.header.stamp))
        return on
    node.create_subscription(ServoStatus, 'servo/status', lambda m: events['status'].append(
        (_s(m.header.stamp), m.state, m.message)), 100)
    node.create_subscription(DiagnosticArray, 'trigger_driver/diagnostics', diag('trigger'), 100)
    node.create_subscription(DiagnosticArray, 'phase/diagnostics', diag('decode'), 100)
    node.create_subscription(ServoFeatures, 'features', lambda m: events['features'].append(
        (time.time(), _s(m.header.stamp))), 100)
    return events


def _s(stamp):
    from slvs_phase.ros.conversions import stamp_to_ns
    return 1e-9 * stamp_to_ns(stamp)


def _stages_text(groups):
    """'shutter 350 publish 40 ...' ms, the mean over every capture of the groups."""
    got = [st for g in groups for st in g if st is not None]
    missed = sum(1 for g in groups for st in g if st is None)
    if not got:
        return 'stages: no capture matched'
    text = ' '.join(f'{k} {1e3 * statistics.mean(st[k] for st in got):.0f}' for k in STAGES)
    return text + (f' ({missed} unmatched)' if missed else '')


if __name__ == '__main__':
    main()
