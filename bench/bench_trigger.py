"""Trigger driver overheads beside baselines measured in the same run.

1. FringeFrame image fill (the node's one-copy path) for a full-resolution 2560 x 2048 mono8
   frame, against a plain numpy copy of the same bytes and against the naive
   array.array('B', tobytes()) path.
2. Sequencer overhead per frame with an instant in-memory frame source, against the bare
   loop calling the same source.

Run: python bench/bench_trigger.py
"""

import array
import time

import numpy as np
from slvs_msgs.msg import FringeFrame

from slvs_phase.acquisition.base import Frame, FrameSource, Projector
from slvs_phase.acquisition.sequencer import Sequencer, SequencerConfig
from slvs_phase.patterns import default_pattern_set

from machine import print_machine  # bench/machine.py (beside this script)


def best(fn, repeat=7):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def fill_one_copy(image):
    msg = FringeFrame()
    data = array.array('B')
    data.frombytes(np.ascontiguousarray(image).data.cast('B'))
    msg.image.data = data
    return msg


def fill_naive(image):
    msg = FringeFrame()
    msg.image.data = array.array('B', image.tobytes())
    return msg


class Instant(Projector, FrameSource):
    def __init__(self, image):
        self.frame = Frame(image, 1)

    def show(self, pattern):
        pass

    def grab(self, timeout):
        return self.frame


def main():
    print_machine()
    image = np.random.default_rng(0).integers(0, 255, (2048, 2560), dtype=np.uint8)
    base = best(lambda: image.copy())
    one = best(lambda: fill_one_copy(image))
    naive = best(lambda: fill_naive(image))
    print('FringeFrame image fill, 2560 x 2048 mono8 (best of 7):')
    print(f'  baseline numpy copy      {base * 1e3:8.2f} ms  1.00x')
    print(f'  node one-copy fill       {one * 1e3:8.2f} ms  {one / base:5.2f}x')
    print(f'  array.array(tobytes())   {naive * 1e3:8.2f} ms  {naive / base:5.2f}x')

    ps = default_pattern_set()
    small = image[:64, :64].copy()
    src = Instant(small)
    seq = Sequencer(src, src, ps, SequencerConfig())
    patterns = ps.patterns()

    def bare():
        for p in patterns:
            src.show(p)
            src.trigger()
            src.grab(1.0)

    t_bare = best(bare, 50) / ps.count
    t_seq = best(lambda: seq.run(1), 50) / ps.count
    print(f'Sequencer per frame ({ps.count} frames, instant source, best of 50):')
    print(f'  baseline bare loop       {t_bare * 1e6:8.2f} us  1.00x')
    print(f'  Sequencer.run            {t_seq * 1e6:8.2f} us  {t_seq / t_bare:5.2f}x')


if __name__ == '__main__':
    main()
