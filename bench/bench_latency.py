"""End-to-end latency from the last fringe frame to the Twist on cmd_vel.

The path: phase_decoder -> feature_extractor -> servo_controller, the nodes in separate
processes vs composed in one.

    python bench/bench_latency.py [--sizes 1280 2560] [--sequences 8]

For each camera size the simulator renders two fringe sequences once (two camera poses a
few millimetres apart, so consecutive Twists differ). This process publishes them
alternately on fringe/frames as the trigger driver would and times, for each sequence,
from publishing its last frame to the first cmd_vel Twist whose value changed (the
servo_controller runs a goal in continuous mode: one iteration per feature set, no
acceleration limit). The start includes the transport of that last frame (one mono8
image) in both set-ups; the Twist's way back is a few hundred bytes.

Beside each figure, measured in the same run: the pure compute of the same work
(slvs_phase.decode + slvs_phase.extraction.extract on the same frames, in-process,
warm), and the transport of one phase map (a 32FC1 Image of that size) between two
processes, the copy the composed set-up saves. Goals (issue 15): 1280 x 1024 <= 35 ms
separate, <= 15 ms composed; 2560 x 2048 <= 100 ms separate, <= 40 ms composed.

The graph runs with its defaults: the decoder hands the extractor the region of interest
around the pipe (phase/roi/*, predicted from the previous map's features; the first maps
go in full). `--full-frame` turns the route off (decoder roi_margin 0) for a comparison;
the crop each set-up ended with is printed (the decoder's diagnostics), and the CPU time
the graph spent per timed sequence (all node processes, or this process when composed:
the whole sequence's work, its 20 frames included), which depends less on the machine's
load than the latency does.
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from machine import print_machine  # bench/machine.py (beside this script)


def render_sequences(binning):
    from slvs_phase.calibration import default_rig
    from slvs_phase.features import pose_from_features
    from slvs_phase.patterns import default_pattern_set
    from slvs_sim.render import Renderer
    from slvs_sim.scene import PipeScene
    rig = default_rig(binning)
    ps = default_pattern_set()
    renderer = Renderer(rig, PipeScene(), ps)
    rng = np.random.default_rng(1)
    s_a = np.array([0.050, 0.0, 0.450, 0.0, 0.0])
    s_b = s_a + [0.002, 0.001, -0.002, 0.01, -0.01]
    seqs = []
    for s in (s_a, s_b):
        _, frames = renderer.render(pose_from_features(s), rng)
        seqs.append(frames)
    return rig, ps, seqs, s_a


def pure_compute_ms(rig, ps, frames, repeats=5):
    from slvs_phase.decode import decode
    from slvs_phase.extraction import extract
    decode(frames, ps)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = decode(frames, ps)
        out = extract(res.up, rig)
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times), out


_ECHO = r'''
import sys, time, rclpy
from rclpy.node import Node
from sensor_msgs.msg import Image
rclpy.init()
n = rclpy.create_node('bench_echo', namespace='slvs')
pub = n.create_publisher(Image, 'bench/back', 10)
n.create_subscription(Image, 'bench/out', lambda m: pub.publish(Image(header=m.header)), 10)
try:
    rclpy.spin(n)
except KeyboardInterrupt:
    pass
'''


def map_transport_ms(width, height, n=8):
    """One 32FC1 Image of the size to another process (echoed back empty), median ms."""
    from sensor_msgs.msg import Image
    from slvs_bringup.rosutil import GraphPeer
    proc = subprocess.Popen([sys.executable, '-c', _ECHO], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    peer = GraphPeer('bench_map_transport')
    try:
        back = []
        ev = threading.Event()
        peer.node.create_subscription(Image, 'bench/back',
                                      lambda m: (back.append(time.perf_counter()), ev.set()), 10)
        pub = peer.node.create_publisher(Image, 'bench/out', 10)
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() == 0 or \
                peer.node.count_publishers('bench/back') == 0:
            if time.monotonic() > deadline:
                raise RuntimeError('echo process did not connect')
            time.sleep(0.05)
        msg = Image(height=height, width=width, encoding='32FC1', step=4 * width)
        msg.data = np.zeros(width * height * 4, np.uint8).tobytes()
        times = []
        for _ in range(n + 1):
            ev.clear()
            t0 = time.perf_counter()
            pub.publish(msg)
            if not ev.wait(10):
                raise RuntimeError('no echo')
            times.append(back[-1] - t0)
        return 1e3 * statistics.median(times[1:])
    finally:
        peer.close()
        proc.terminate()
        proc.wait(10)


def cpu_seconds(pids):
    """User + system CPU time of the processes `pids` (and their threads), s."""
    tick = os.sysconf('SC_CLK_TCK')
    total = 0
    for pid in pids:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
        total += int(fields[11]) + int(fields[12])     # utime, stime (clock ticks)
    return total / tick


def graph_latency_ms(rig, ps, seqs, s_ref, composed, n_seq, run_dir, roi_margin=None):
    from geometry_msgs.msg import Twist
    from slvs_bringup.bringup import NODES
    from slvs_bringup.servo_client import ServoClient
    from slvs_bringup.rosutil import GraphPeer
    from slvs_bringup.supervisor import NodeSpec, Supervisor
    from slvs_msgs.msg import FringeFrame, FringePattern, ServoFeatures
    from slvs_phase.calibration import save_rig
    rig_file = os.path.join(run_dir, 'rig.yaml')
    save_rig(rig, rig_file)
    params = {
        'phase_decoder': {} if roi_margin is None else {'roi_margin': int(roi_margin)},
        'feature_extractor': {'calibration_file': rig_file},
        'servo_controller': {'mode': 'continuous', 'gain': 0.5, 'max_linear_acceleration': 0.0,
                             'max_angular_acceleration': 0.0, 'max_linear_speed': 1.0,
                             'max_angular_speed': 3.0, 'feature_max_age': 60.0,
                             'max_iterations': 1000000, 'divergence_iterations': 1000},
    }
    specs = [NodeSpec(*NODES[n], n, p) for n, p in params.items()]
    sup = Supervisor(specs, os.path.join(run_dir, 'composed' if composed else 'separate'),
                     composed=composed, echo=False, log=lambda *a: None)
    sup.start()
    peer = servo = None
    try:
        sup.wait_for_nodes(60)
        peer = GraphPeer('bench_latency')
        node = peer.node
        pub = node.create_publisher(FringeFrame, 'fringe/frames', 50)
        twists = []
        cond = threading.Condition()

        def on_twist(m):
            with cond:
                twists.append((time.perf_counter(), (m.linear.x, m.linear.y, m.linear.z,
                                                     m.angular.x, m.angular.y, m.angular.z)))
                cond.notify_all()
        node.create_subscription(Twist, 'cmd_vel', on_twist, 100)
        from diagnostic_msgs.msg import DiagnosticArray
        rois = []
        node.create_subscription(
            DiagnosticArray, 'phase/diagnostics',
            lambda m: rois.extend(kv.value for st in m.status for kv in st.values
                                  if kv.key == 'roi'), 10)
        servo = ServoClient(node, peer.executor)
        servo.wait_ready(60)
        target = s_ref + [0.003, 0.002, 0.004, 0.02, 0.02]
        servo.teach(ServoFeatures(x_o=target[0], y_s=target[1], z_o=target[2], u=target[3],
                                  w=target[4], valid=True))
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                raise RuntimeError('phase_decoder does not subscribe to fringe/frames')
            time.sleep(0.05)
        # the goal ends by itself (max_iterations) after one more sequence than timed, so
        # that no action future is left pending when the graph peer shuts down (a pending
        # one died there with "'NoneType' object has no attribute 'trigger'")
        n_total = n_seq + 2
        goal_thread = threading.Thread(target=lambda: servo.servo(
            position_tolerance=1e-9, angle_tolerance=1e-9, max_iterations=n_total,
            timeout=600, accept_timeout=10), daemon=True)
        goal_thread.start()
        msgs = []
        for k, frames in enumerate(seqs):
            seq = []
            for p in ps.patterns():
                m = FringeFrame(sequence_id=0, index=p.index, count=ps.count)
                m.header.frame_id = rig.camera_frame
                m.pattern = FringePattern(group=p.group, period_px=float(p.period_px),
                                          steps=p.steps, step=p.step,
                                          phase_shift=float(p.phase_shift),
                                          width_px=ps.width, height_px=ps.height)
                m.group_periods_px = [float(g.period_px) for g in ps.groups]
                m.group_steps = [int(g.steps) for g in ps.groups]
                img = frames[p.index]
                m.image.height, m.image.width = img.shape
                m.image.encoding = 'mono8'
                m.image.step = img.shape[1]
                m.image.data = img.tobytes()
                seq.append(m)
            msgs.append(seq)
        lat = []
        last_value = None
        # CPU time of the graph per timed sequence (less sensitive to the machine's load
        # than the latency): the node processes, or this process when composed
        pids = [os.getpid()] if composed else [ch.proc.pid for ch in sup.children.values()]
        cpu = []
        for i in range(n_total + 1):
            if i in (2, n_total):       # around the timed sequences
                cpu.append(cpu_seconds(pids))
            seq = msgs[i % 2]
            stamp = node.get_clock().now().to_msg()
            for m in seq:
                m.sequence_id = i + 1
                m.header.stamp = stamp
                m.image.header = m.header
            for m in seq[:-1]:
                pub.publish(m)
            time.sleep(0.3)        # let the decoder take the first frames (not timed)
            with cond:
                n0 = len(twists)
            t0 = time.perf_counter()
            pub.publish(seq[-1])
            if i == n_total:        # ends the goal: no Twist comes for it
                break
            with cond:
                # the first sequences may wait for numba to compile (a fresh cache: ~30 s CPU)
                ok = cond.wait_for(lambda: any(v != last_value for _, v in twists[n0:]),
                                   180 if i < 2 else 30)
                if not ok:
                    raise RuntimeError(f'no new Twist after sequence {i + 1}')
                t1, last_value = next((t, v) for t, v in twists[n0:] if v != last_value)
            if i >= 2:           # the first sequences warm the kernels up
                lat.append(1e3 * (t1 - t0))
            time.sleep(0.2)
        goal_thread.join(30)
        if goal_thread.is_alive():
            print('warning: the servo goal did not end after its last iteration')
        cpu_ms = 1e3 * (cpu[1] - cpu[0]) / max(1, len(lat))
        return (statistics.median(lat), min(lat), max(lat), (rois[-1] if rois else 'none'),
                cpu_ms)
    finally:
        if servo is not None:
            servo.close()
        if peer is not None:
            peer.close()
        sup.shutdown()


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--sizes', type=int, nargs='*', default=[1280, 2560])
    ap.add_argument('--sequences', type=int, default=8)
    ap.add_argument('--full-frame', action='store_true',
                    help='the decoder sends the full map (roi_margin 0), no ROI route')
    ns = ap.parse_args()
    goals = {1280: (35, 15), 2560: (100, 40)}
    run_dir = tempfile.mkdtemp(prefix='slvs-bench-latency-')
    print(f'{"size":>11} {"set-up":>9} {"median":>8} {"min":>7} {"max":>7} {"goal":>6}  '
          f'baselines (same run)')
    for width in ns.sizes:
        binning = 2560 // width
        rig, ps, seqs, s_ref = render_sequences(binning)
        h = rig.camera.height
        compute, res = pure_compute_ms(rig, ps, seqs[0])
        transport = map_transport_ms(width, h)
        if not res.valid:
            print(f'warning: the rendered frames give no valid features: {res.reason}')
        for composed in (False, True):
            med, lo, hi, roi, cpu_ms = graph_latency_ms(
                rig, ps, seqs, s_ref, composed, ns.sequences, run_dir,
                0 if ns.full_frame else None)
            goal = goals.get(width, (0, 0))[1 if composed else 0]
            name = 'composed' if composed else 'separate'
            print(f'{width:>5} x {h:<4} {name:>9} {med:7.1f}  {lo:6.1f}  {hi:6.1f}  '
                  f'{goal:5d}  compute {compute:.1f} ms, one phase map between processes '
                  f'{transport:.1f} ms; graph CPU {cpu_ms:.0f} ms per sequence; crop '
                  f'(x y w h) {roi}', flush=True)


if __name__ == '__main__':
    main()
