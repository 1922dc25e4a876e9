"""Decoding from several threads at once: correct maps, no crash, kept results never reused.

numba's workqueue threading layer (the one numba falls back to without TBB or OpenMP)
aborts the process when two threads launch parallel kernels at the same time, so every
launch holds `slvs_phase.parallel.PARALLEL_LOCK`; the kernels release the GIL (nogil=True),
so other Python threads run meanwhile. The concurrent scenario runs in this process (with
whatever layer numba picked) and in a child process forced onto the workqueue layer.
"""

import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from slvs_phase import decode as D
from slvs_phase import patterns as P
from slvs_phase.parallel import PARALLEL_LOCK

nb = pytest.importorskip('numba')
K = pytest.importorskip('slvs_phase.decode_kernels')

PS = P.default_pattern_set()
H, W = 192, 256
#: bound on every wait of these tests, s (a decode of this size takes about a millisecond)
TIMEOUT = 120.0


@pytest.fixture(scope='module', autouse=True)
def _warm_kernels():
    K.warm_up()


def scene(seed):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    up = np.clip(911.0 * xx / (W - 1) + 3.0 * np.sin(yy / 9.0 + seed), 0.0, 911.0)
    amp = rng.uniform(0.0, 100.0, (H, W))
    frames = P.render_frames(PS, up, 120.0, amp, 2.0, rng, np.uint8)
    frames[3, ::11, ::7] = 255
    return frames


@nb.njit(parallel=True, nogil=True, cache=False)
def _row_sums(a, out):
    for i in nb.prange(a.shape[0]):
        s = 0.0
        for j in range(a.shape[1]):
            s += a[i, j]
        out[i] = s


def stream(dec, frames):
    for k, f in enumerate(frames):
        dec.add(k, f)
    return dec.finish()


def same_map(res, ref):
    np.testing.assert_array_equal(res.reason, ref.reason)
    np.testing.assert_array_equal(res.up, ref.up)
    np.testing.assert_array_equal(res.modulation, ref.modulation)
    assert res.n_valid == ref.n_valid and res.thresholds_dn == ref.thresholds_dn


def test_entry_kernels_release_the_gil():
    for kernel in (K._decode_batch, K._subsample_modulation, K._accumulate,
                   K._complete_group):
        assert kernel.targetoptions.get('nogil') is True, kernel.__name__
    for kernel in (K._decode_batch, K._accumulate, K._complete_group):
        assert kernel.targetoptions.get('parallel') is True, kernel.__name__


def concurrent_scenario():
    """Two batch decoders, a streaming decoder and a foreign parallel kernel, in 4 threads."""
    params = D.DecoderParams(backend='numba')
    frames = [scene(1), scene(2)]
    # references, one thread at a time
    refs = [D.decode(f, PS, params) for f in frames]
    stream_ref = stream(D.StreamingDecoder(PS, H, W, params), frames[1])
    a = np.random.default_rng(0).uniform(size=(256, 256))
    sums_ref = np.empty(a.shape[0])
    _row_sums(a, sums_ref)
    rounds = 12
    barrier = threading.Barrier(4, timeout=TIMEOUT)
    errors = []
    decoders_done = threading.Semaphore(0)

    def batch(i):
        for _ in range(rounds):
            same_map(D.decode(frames[i], PS, params), refs[i])

    def streaming():
        dec = D.StreamingDecoder(PS, H, W, params)
        for _ in range(rounds):
            dec.reset()
            same_map(stream(dec, frames[1]), stream_ref)

    def foreign():
        # launches until the three decoders are done, so that they overlap all of them
        out = np.empty(a.shape[0])
        done = wrong = 0
        while done < 3:
            with PARALLEL_LOCK:
                _row_sums(a, out)
            wrong += not np.array_equal(out, sums_ref)
            done += decoders_done.acquire(blocking=False)
        assert wrong == 0, f'{wrong} wrong results of the foreign kernel'

    def run(fn, *args):
        try:
            barrier.wait()
            fn(*args)
        except BaseException as e:       # reported below, in the test's thread
            errors.append(e)
        finally:
            if fn is not foreign:
                decoders_done.release()

    threads = [threading.Thread(target=run, args=(batch, 0)),
               threading.Thread(target=run, args=(batch, 1)),
               threading.Thread(target=run, args=(streaming,)),
               threading.Thread(target=run, args=(foreign,))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(TIMEOUT)
    assert not any(t.is_alive() for t in threads), 'a decoding thread did not finish'
    if errors:
        raise errors[0]


def test_two_decoders_and_a_foreign_kernel_concurrently():
    concurrent_scenario()


@pytest.mark.process
def test_concurrent_decoding_on_the_workqueue_layer():
    env = dict(os.environ, NUMBA_THREADING_LAYER='workqueue')
    out = subprocess.run([sys.executable, __file__], env=env, capture_output=True, text=True,
                         timeout=TIMEOUT * 3)
    assert out.returncode == 0, out.stdout + out.stderr
    assert 'workqueue: ok' in out.stdout


def test_kept_results_are_never_overwritten_and_dropped_ones_are_reused():
    params = D.DecoderParams(backend='numba')
    f1, f2 = scene(4), scene(5)
    r1 = D.decode(f1, PS, params)
    up1, reason1 = r1.up.copy(), r1.reason.copy()
    view = r1.up[10:20]                 # a view alone keeps the memory too
    r1_ptr = r1.up.ctypes.data
    del r1
    r2 = D.decode(f2, PS, params)
    assert r2.up.ctypes.data != r1_ptr
    np.testing.assert_array_equal(view, up1[10:20])
    r3 = D.decode(f1, PS, params)
    np.testing.assert_array_equal(r3.up, up1)
    np.testing.assert_array_equal(r3.reason, reason1)
    assert not np.shares_memory(r3.up, r2.up)
    # once nothing holds a result, its arrays serve the next call
    ptr = r3.up.ctypes.data
    del r3
    r4 = D.decode(f2, PS, params)
    assert r4.up.ctypes.data == ptr
    same_map(r4, r2)


if __name__ == '__main__':
    K.warm_up()
    concurrent_scenario()
    print(f'{nb.threading_layer()}: ok')
