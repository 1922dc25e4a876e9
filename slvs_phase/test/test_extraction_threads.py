"""Serial and parallel extraction kernels: results independent of threads and concurrency.

Every row is computed as by a serial loop, so the features from threads=1 (the default:
serial builds), 0 (all cores) or 2, 3 and from extractions running at once in two Python
threads (parallel launches serialised by slvs_phase.parallel.PARALLEL_LOCK, serial ones
beside them) are the same to rounding.
"""

import threading

import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.cylinder import render_phase_map
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features

pytest.importorskip('numba')

DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)
INITIAL = (0.03, 0.0, 0.5, 0.5, -0.2)


def noisy_map(rig, s, seed):
    rng = np.random.default_rng(seed)
    up = render_phase_map(rig, pose_from_features(s))
    up = (up + rng.normal(0.0, 0.1, up.shape)).astype(np.float32)
    up[rng.random(up.shape) < 0.01] = np.nan
    return up


def same(a, b):
    """Equal features to rounding: the serial and parallel builds vectorise sums apart."""
    assert a.valid and b.valid, (a.reason, b.reason)
    np.testing.assert_allclose(a.s, b.s, rtol=0, atol=1e-12)
    assert a.points_used == b.points_used and a.seam_points_used == b.seam_points_used
    assert a.fit_residual == pytest.approx(b.fit_residual, rel=1e-9)
    assert a.seam_width == pytest.approx(b.seam_width, rel=1e-9)


@pytest.mark.parametrize('method', ['generatrix', 'cylinder_fit'])
def test_thread_count_does_not_change_the_result(method):
    rig = default_rig(2)
    up = noisy_map(rig, DESIRED, 3)
    serial = extract(up, rig, ExtractionParams(method=method, threads=1))
    for threads in (0, 2, 3):
        same(extract(up, rig, ExtractionParams(method=method, threads=threads)), serial)


def test_concurrent_extractions_match_serial():
    rig = default_rig(2)
    maps = [noisy_map(rig, s, seed) for seed, s in enumerate((DESIRED, INITIAL))]
    expected = [extract(up, rig, ExtractionParams(threads=1)) for up in maps]
    results = [[] for _ in maps]
    errors = []
    start = threading.Barrier(len(maps))

    def work(i):
        try:
            start.wait(timeout=30.0)
            for j in range(4):
                results[i].append(extract(maps[i], rig, ExtractionParams(threads=(i + j) % 2)))
        except Exception as e:  # noqa: B902 (reported by the main thread)
            errors.append(e)

    workers = [threading.Thread(target=work, args=(i,)) for i in range(len(maps))]
    for t in workers:
        t.start()
    for t in workers:
        t.join(timeout=60.0)
    assert not any(t.is_alive() for t in workers), 'an extraction thread did not finish'
    assert not errors, errors
    for i, res in enumerate(results):
        assert len(res) == 4
        for r in res:
            same(r, expected[i])


def test_threads_is_checked():
    for bad in (-1, 1.5, True, 1000):
        with pytest.raises(ValueError, match='threads'):
            ExtractionParams(threads=bad)
