"""Soak: the simulated graph serves servo goals for a long time; every node's RSS sampled.

Run: python bench/bench_soak.py [--minutes 30] [--warmup 5] [--binning 4]
(or ./slvs bench soak). The sim_twist graph (every node in its own process, 640 x 512
camera at binning 4) is taught point 0, then, goal after goal, the camera is put back at
an offline-programming pose and servoed to the taught features. After each goal the RSS
of every node process is read from /proc. At the end it prints, per node, the RSS after
warm-up and at the end and the growth (goal of issue 17: flat within 5 % after warm-up),
and how many goals were answered (every one must be: converged or aborted with a reason).
Exit code 1 when a node grew more than 5 % or a goal went unanswered.
"""

import argparse
import os
import tempfile
import time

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


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--minutes', type=float, default=30.0)
    ap.add_argument('--warmup', type=float, default=5.0, help='minutes before the baseline')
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
    base = next((s for t, s in samples if t >= a.warmup), samples[0][1] if samples else {})
    last = samples[-1][1] if samples else {}
    print(f'\n{answered + unanswered} goals in {samples[-1][0] if samples else 0:.1f} min: '
          f'{answered} answered ({converged} converged), {unanswered} unanswered')
    print('| node | RSS after warm-up (MB) | RSS at the end (MB) | growth |')
    print('|---|---|---|---|')
    bad = unanswered > 0
    for n in sorted(last):
        b, e = base.get(n), last.get(n)
        if not b or not e:
            print(f'| {n} | {b} | {e} | process gone |')
            bad = True
            continue
        g = (e - b) / b
        bad |= g > 0.05
        print(f'| {n} | {b / 1024:.1f} | {e / 1024:.1f} | {100 * g:+.1f} % |')
    print(f'run folder: {run_dir} (pid {os.getpid()})')
    return 1 if bad else 0


if __name__ == '__main__':
    raise SystemExit(main())
