"""Soak: the simulated graph serves servo goals for a long time; every node's RSS sampled.

Run: python bench/bench_soak.py [--minutes 30] [--warmup 5] [--binning 4]
(or ./slvs bench soak). The sim_twist graph (every node in its own process, 640 x 512
camera at binning 4) is taught point 0, then, goal after goal, the camera is put back at
an offline-programming pose and servoed to the taught features. After each goal the RSS
of every node process is read from /proc. At the end it prints, per node, the peak RSS of
the first and of the last window after warm-up, the growth between them and the slope
(goal of issue 17: flat within 5 % after warm-up),
and how many goals were answered (every one must be: converged or aborted with a reason).
Exit code 1 when a node grew more than 5 % or a goal went unanswered.
"""

import argparse
import os
import tempfile
import time

import numpy as np

from slvs_bringup.simrun import SimRun

from machine import print_machine  # bench/machine.py (beside this script)


def rss_kib(pid):
    """Resident set size of process `pid`, KiB (None when it is gone)."""
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def report_growth(samples, warmup, window):
    """Print per node the peak RSS of the first and the last `window` minutes after warm-up.

    A node's RSS swings with its caches from goal to goal (sim_camera by ~15 MB); a leak
    is a rising peak, so the first window's peak is compared with the last one's, and the
    least-squares slope over all samples after warm-up is printed beside it. Returns True
    when a node grew more than 5 % or its process is gone.
    """
    after = [(t, s) for t, s in samples if t >= warmup]
    if not after:
        print('no samples after the warm-up')
        return True
    t_end = after[-1][0]
    first = [s for t, s in after if t < warmup + window]
    last = [s for t, s in after if t > t_end - window]
    print(f'| node | peak RSS, minutes {warmup:g}-{warmup + window:g} (MB) | peak RSS, last '
          f'{window:g} min (MB) | growth | slope (MB/h) |')
    print('|---|---|---|---|---|')
    bad = False
    for n in sorted(after[-1][1]):
        b = max((s.get(n) or 0) for s in first)
        e = max((s.get(n) or 0) for s in last)
        pts = [(t, s[n]) for t, s in after if s.get(n)]
        if not b or not e or after[-1][1].get(n) is None:
            print(f'| {n} | {b} | {e} | process gone | |')
            bad = True
            continue
        ts, vs = np.array(pts, dtype=float).T
        slope = np.polyfit(ts / 60.0, vs / 1024.0, 1)[0] if len(ts) > 2 else float('nan')
        g = (e - b) / b
        bad |= g > 0.05
        print(f'| {n} | {b / 1024:.1f} | {e / 1024:.1f} | {100 * g:+.1f} % | {slope:+.1f} |')
    return bad


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--minutes', type=float, default=30.0)
    ap.add_argument('--warmup', type=float, default=5.0, help='minutes before the baseline')
    ap.add_argument('--window', type=float, default=5.0,
                    help='minutes of the first and last windows whose peak RSS is compared')
    ap.add_argument('--binning', type=int, default=4)
    ap.add_argument('--points', type=int, default=4, help='OLP poses the goals start from')
    a = ap.parse_args()
    run_dir = tempfile.mkdtemp(prefix='slvs-soak-')
    run = SimRun('sim_twist', run_dir, n_points=a.points, seed=5, camera_binning=a.binning,
                 log=lambda *x, **k: None)
    run.start()
    samples = []           # (t_min, {node: rss KiB})
    answered = unanswered = converged = 0
    try:
        run.teach()
        pids = {name: child.proc.pid for name, child in run.supervisor.children.items()}
        t0 = time.monotonic()
        k = 0
        while (time.monotonic() - t0) / 60.0 < a.minutes:
            run.place(run.olp[k % a.points])
            try:
                result, _, _ = run.servo.servo()
                answered += 1
                converged += bool(result.converged)
            except Exception as exc:          # a goal without an answer: reported below
                unanswered += 1
                print(f'goal {k}: no answer: {exc}', flush=True)
            t = (time.monotonic() - t0) / 60.0
            samples.append((t, {n: rss_kib(p) for n, p in pids.items()}))
            if k % 10 == 0:
                print(f'{t:6.1f} min goal {k}: ' + ', '.join(
                    f'{n} {v / 1024:.0f} MB' for n, v in samples[-1][1].items() if v),
                    flush=True)
            k += 1
    finally:
        run.close()
    print(f'\n{answered + unanswered} goals in {samples[-1][0] if samples else 0:.1f} min: '
          f'{answered} answered ({converged} converged), {unanswered} unanswered')
    bad = unanswered > 0
    bad |= report_growth(samples, a.warmup, a.window)
    print(f'run folder: {run_dir} (pid {os.getpid()})')
    return 1 if bad else 0


if __name__ == '__main__':
    raise SystemExit(main())
