"""Long fuzz run: >= 1000 malformed inputs per node input, the table of issue 17.

Run: python bench/bench_fuzz.py [--per-input 1000] [--seed 0] [--only DecoderFrames ...]
(or ./slvs bench fuzz). Prints the machine line, then node x mutation kind: inputs, crashes,
hangs, recovered, unsafe events, and the wall time per target.
"""

import argparse
import time

from slvs_bringup import fuzz

from machine import print_machine  # bench/machine.py (beside this script)


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--per-input', type=int, default=1000,
                    help='inputs per node input, spread over its mutation kinds')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--only', nargs='*', help='target class names')
    a = ap.parse_args()
    rows = []
    for target in fuzz.all_targets():
        name = type(target).__name__
        if a.only and name not in a.only:
            continue
        t0 = time.monotonic()
        got = fuzz.run_target(target, per_input=a.per_input, seed=a.seed,
                              log=lambda s: print('  ' + s, flush=True))
        print(f'{name}: {sum(r.inputs for r in got)} inputs in '
              f'{time.monotonic() - t0:.1f} s', flush=True)
        rows += got
    print(fuzz.format_table(rows))
    return 1 if any(r.crashes or r.hangs or r.unsafe for r in rows) else 0


if __name__ == '__main__':
    raise SystemExit(main())
