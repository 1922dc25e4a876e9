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
(or ./slvs bench decode).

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


def bench_size(h, w, repeat, ps):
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


def main():
    print_machine()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='fewer repetitions')
    ap.add_argument('--threads', type=int, default=0, help='numba threads (default: all)')
    a = ap.parse_args()
    if a.threads:
        nb.set_num_threads(a.threads)
    decode_kernels.warm_up()
    ps = default_pattern_set()
    repeat = 5 if a.quick else 25
    for h, w in ((2048, 2560), (1024, 1280)):
        bench_size(h, w, repeat, ps)


if __name__ == '__main__':
    main()
