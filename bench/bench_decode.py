"""Benchmark of slvs_phase.decode: fused kernel vs a naive per-frame numpy loop vs the floor.

For each image size, prints (best of several runs, ms):
- floor: reading every frame once (a parallel max over all frames, numba), the memory bound;
- decode: `decode()` with the numba backend (whole sequence, batch); each result is dropped
  before the next call, so its output arrays are re-used (decode_kernels.OutputPool: fresh
  47 MB of outputs per call cost 5 to 8 ms of page faults, measured in-process);
- stream/frame: `StreamingDecoder.add` of a frame that is not the last of its group;
- stream/last: `add` of the last frame (completes the map: latency after the last exposure);
- naive: a per-frame numpy loop (float64 running sums, np.arctan2, Eq. 5), same process;
- reference: `decode()` with the numpy backend (float64).
and the ratios naive / decode and decode / floor. Run: python bench/bench_decode.py [--quick]
[--threads N] [--passes] (or ./slvs bench decode).

--passes adds, per width, the arithmetic of the batch kernel alone: each pass over a row
(sums of all frames, group 0, group 1, last group with the outputs) timed on one thread
with its rows in L1/L2, ns a pixel, and what it adds up to on the threads of the run beside
the same-run floor: the bound below which no memory layout brings the batch decode on
this CPU (issue 15).

Issue 3 goals at 2560 x 2048 on 2 cores: decode <= 15 ms, >= 40 x naive, <= 2.5 x floor;
streaming <= 1.5 ms per frame. Measured 2026-12-13 (load average 1.3, 2 cores, best wall):
floor 4.5 ms, decode 8.9 ms (1.96 x floor, naive 754 ms = 85 x), stream/frame 0.84 ms;
1280 x 1024: floor 0.9 ms, decode 2.6 ms. The kernels of before: decode 21.9 ms at
2560 x 2048 on a quiet machine (floor 4.9 ms).
"""

import argparse
import time

import numba as nb
import numpy as np

from slvs_phase import decode as dec
from slvs_phase import decode_kernels
from slvs_phase.decode_layout import layout_of
from slvs_phase.patterns import default_pattern_set, render_frames

from machine import print_machine  # bench/machine.py (beside this script)


@nb.njit(parallel=True, cache=True)
def _read_all(frames, out):
    n, h, w = frames.shape
    for y in nb.prange(h):
        acc = np.zeros(w, frames.dtype)
        for k in range(n):
            for x in range(w):
                acc[x] = max(acc[x], frames[k, y, x])
        m = acc[0]
        for x in range(w):
            m = max(m, acc[x])
        out[y] = m


@nb.njit(cache=True)
def _passes(which, n, frames, sins, coss, group_start, periods, thr2, tol, wrap, top, sa, ca,
            u, r, mx, up, mod, reason, counts):
    """Run one pass of the batch kernel n times over row 0 of `frames` (rows stay cached)."""
    k = decode_kernels
    lo = np.float32(-0.5)
    g_last = periods.shape[0] - 1
    for _ in range(n):
        if which == 0:
            mx[:] = 0
            for g in range(periods.shape[0]):
                k._row_group(frames, sins, coss, group_start[g], group_start[g + 1], 0, sa,
                             ca, mx)
        elif which == 1:
            k._row_unit(sa, ca, periods[0], lo, thr2, u, r)
        elif which == 2:
            k._row_step(sa, ca, periods[1], thr2, tol, u, r)
        else:
            k._row_final(sa, ca, False, np.float32(0.25), periods[g_last], lo, thr2, tol,
                         wrap, top, u, r, mx, up, mod, reason, counts)


def bench_passes(w, ps, floor, h):
    """Print the hot-cache time of each pass of the batch kernel at width w, ns a pixel.

    floor: (best wall, median wall, best cpu) ms of the same run's floor at w x h.
    """
    lay = layout_of(ps)
    rng = np.random.default_rng(1)
    frames = rng.integers(20, 200, (ps.count, 1, w)).astype(np.uint8)
    sa = rng.normal(0.0, 100.0, w).astype(np.float32)
    ca = rng.normal(0.0, 100.0, w).astype(np.float32)
    u = rng.uniform(0.0, 900.0, w).astype(np.float32)
    r = np.zeros(w, np.uint8)
    mx = np.zeros(w, np.uint8)
    up, mod = np.empty(w, np.float32), np.empty(w, np.float32)
    reason, counts = np.empty(w, np.uint8), np.zeros(4, np.int64)
    periods = lay.periods.astype(np.float32)
    args = (frames, lay.sin, lay.cos, lay.group_start, periods, np.float32(1.0),
            np.float32(0.25), np.float32(lay.wrap), np.uint8(254), sa, ca, u, r, mx, up, mod,
            reason, counts)
    names = ('sums of all frames', 'group 0 (unit)', 'group 1 (Eq. 5)',
             'last group + outputs')
    n = max(1, 4_000_000 // w)
    total = 0.0
    print(f'  passes at {w} px, one thread, rows in cache (ns a pixel):', end='')
    for which, name in enumerate(names):
        _passes(which, 2, *args)
        best = min(_timed(lambda: _passes(which, n, *args)) for _ in range(5))
        ns = 1e9 * best / (n * w)
        total += ns
        print(f'  {name} {ns:.2f}', end='')
    threads = nb.get_num_threads()
    cpu_ms = 1e-6 * total * w * h
    print(f'\n  arithmetic alone: {total:.2f} ns a pixel = {cpu_ms / threads:.2f} ms at {w} x {h} '
          f'on {threads} threads = {cpu_ms / threads / floor[0]:.2f} x the floor (best wall); '
          f'cpu {cpu_ms:.2f} ms = {cpu_ms / floor[2]:.2f} x the floor cpu')


def _timed(fn):
    c0 = time.process_time()
    fn()
    return time.process_time() - c0


def naive_decode(frames, ps, min_mod=4.0):
    """A plain per-frame numpy loop (float64, numpy's default): sums, arctan2, mask, Eq. 5."""
    up = None
    mask = np.ones(frames.shape[1:], bool)
    for g, group in enumerate(ps.groups):
        s = np.zeros(frames.shape[1:])
        c = np.zeros(frames.shape[1:])
        k0 = sum(gg.steps for gg in ps.groups[:g])
        for n in range(group.steps):
            f = frames[k0 + n].astype(np.float64)
            d = 2 * np.pi * n / group.steps
            s += f * np.sin(d)
            c += f * np.cos(d)
        phase = np.arctan2(s, c)
        mask &= (2.0 / group.steps) * np.hypot(s, c) >= min_mod
        if up is None:
            up = np.mod(phase / (2 * np.pi) * group.period_px + 0.5, group.period_px) - 0.5
        else:
            t = phase / (2 * np.pi)
            up = (np.round(up / group.period_px - t) + t) * group.period_px
    mask &= (frames < 255).all(axis=0)
    up[~mask] = np.nan
    return up


def interleaved(fns, repeat):
    """Best and median wall ms, and best process CPU ms, of each function.

    Runs are interleaved so that load from other processes hits all alike; the CPU time
    (all threads of this process) is robust to that load: on idle cores the wall time of a
    kernel that scales is about CPU / threads.
    """
    times = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (1e3 * min(v), 1e3 * float(np.median(v)), 1e3 * min(cpu[k]))
            for k, v in times.items()}


def bench_size(h, w, repeat, ps, passes=False):
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    up = 20.0 + 870.0 * xx / w + 5.0 * np.sin(yy / 50.0)
    frames = render_frames(ps, up, 110.0, 90.0, 2.0, rng, np.uint8)
    params = dec.DecoderParams(backend='numba')
    out = np.empty(h, np.uint8)
    _read_all(frames, out)
    dec.decode(frames, ps, params)
    rows = interleaved({
        'floor (read all frames once)': lambda: _read_all(frames, out),
        'decode (numba, batch)': lambda: dec.decode(frames, ps, params),
    }, repeat)

    sd = dec.StreamingDecoder(ps, h, w, params)
    per_frame, last, per_frame_cpu, last_cpu = [], [], [], []
    for _ in range(repeat):
        sd.reset()
        for i in range(ps.count):
            c0 = time.process_time()
            t0 = time.perf_counter()
            sd.add(i, frames[i])
            dt = time.perf_counter() - t0
            dc = time.process_time() - c0
            (last if i == ps.count - 1 else per_frame).append(dt)
            (last_cpu if i == ps.count - 1 else per_frame_cpu).append(dc)
        sd.finish()
    g0_last = ps.groups[0].steps - 1

    def accumulate_only(values):
        return np.delete(1e3 * np.array(values).reshape(repeat, -1), g0_last, axis=1)

    acc_ms = accumulate_only(per_frame)
    rows['stream/frame (accumulate)'] = (float(acc_ms.min()), float(np.median(acc_ms)),
                                         float(accumulate_only(per_frame_cpu).min()))
    rows['stream/last (map ready)'] = (1e3 * min(last), 1e3 * float(np.median(last)),
                                       1e3 * min(last_cpu))
    rows.update(interleaved({'naive numpy per-frame loop': lambda: naive_decode(frames, ps)},
                            max(1, repeat // 5)))
    rows.update(interleaved({'reference (numpy backend)': lambda: dec.decode(
        frames, ps, dec.DecoderParams(backend='numpy'))}, 1))

    print(f'\n{w} x {h}, {ps.count} frames ({" + ".join(str(g.steps) for g in ps.groups)}), '
          f'uint8, {nb.get_num_threads()} threads')
    for name, (b, med, c) in rows.items():
        print(f'  {name:32s} best {b:9.2f} ms   median {med:9.2f} ms   cpu {c:9.2f} ms')
    d = rows['decode (numba, batch)'][0]
    c = rows['decode (numba, batch)'][2]
    print(f'  naive / decode = {rows["naive numpy per-frame loop"][0] / d:6.1f} x   '
          f'decode / floor = {d / rows["floor (read all frames once)"][0]:5.2f} x   (best wall)')
    print(f'  naive / decode = {rows["naive numpy per-frame loop"][2] / c:6.1f} x   '
          f'decode / floor = {c / rows["floor (read all frames once)"][2]:5.2f} x   (cpu)')
    if passes:
        bench_passes(w, ps, rows['floor (read all frames once)'], h)


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='fewer repetitions')
    ap.add_argument('--threads', type=int, default=0, help='numba threads (default: all)')
    ap.add_argument('--passes', action='store_true',
                    help='also time each pass of the batch kernel with its rows in cache')
    a = ap.parse_args()
    if a.threads:
        nb.set_num_threads(a.threads)
    decode_kernels.warm_up()
    ps = default_pattern_set()
    repeat = 5 if a.quick else 25
    for h, w in ((2048, 2560), (1024, 1280)):
        bench_size(h, w, repeat, ps, a.passes)


if __name__ == '__main__':
    main()
