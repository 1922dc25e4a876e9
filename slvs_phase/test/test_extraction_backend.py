"""The extraction backend: chosen once, kernels at the bottom, warm-up covering extraction."""

import ast
from pathlib import Path

import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.cylinder import render_phase_map
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.extraction_backend import backend, NUMPY
from slvs_phase.features import pose_from_features

PKG = Path(__file__).resolve().parents[1] / 'slvs_phase'
STAGES = ('generatrix', 'seam', 'cylinder_fit', 'extraction')


def imported_modules(path):
    """Top-level and slvs_phase module names imported anywhere in a source file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add(node.module)
            if node.module == 'slvs_phase':
                names.update(f'slvs_phase.{a.name}' for a in node.names)
    return names


def test_kernels_import_nothing_of_their_callers():
    allowed = {'contextlib', 'functools', 'math', 'types', 'numba', 'numpy',
               'slvs_phase.parallel'}
    assert imported_modules(PKG / 'extraction_kernels.py') <= allowed
    # the backend module imports the kernels and geometry, never the stages it serves
    mods = imported_modules(PKG / 'extraction_backend.py')
    assert not {f'slvs_phase.{m}' for m in STAGES} & mods


def test_stages_never_touch_the_kernels_directly():
    for m in STAGES:
        mods = imported_modules(PKG / f'{m}.py')
        assert 'slvs_phase.extraction_kernels' not in mods, m


def test_backend_is_chosen_once_and_cached():
    assert backend('numpy') is NUMPY
    assert backend('auto') is backend('auto')
    assert backend(NUMPY) is NUMPY
    with pytest.raises(ValueError, match='backend'):
        backend('cuda')
    with pytest.raises(ValueError, match='backend'):
        ExtractionParams(backend='cuda')


def test_numpy_backend_gives_the_features():
    rig = default_rig(2)
    T = pose_from_features((0.05, 0.0, 0.45, 0.8, 1.0))
    res = extract(render_phase_map(rig, T), rig, ExtractionParams(backend='numpy'))
    assert res.valid, res.reason


def test_warm_up_compiles_every_signature_extraction_uses():
    """After warm_up, extraction (both dtypes, both methods) compiles nothing more."""
    pytest.importorskip('numba')
    from numba.core.registry import CPUDispatcher
    from slvs_phase import extraction_kernels as K
    dispatchers = []
    for v in vars(K).values():
        if isinstance(v, CPUDispatcher):
            dispatchers.append(v)
        elif isinstance(v, K._RowKernel):
            dispatchers.append(v.serial)
    assert len(dispatchers) >= 8
    backend('numba').warm_up()
    before = {d: len(d.signatures) for d in dispatchers}
    rig = default_rig(2)
    up = render_phase_map(rig, pose_from_features((0.03, 0.0, 0.5, 0.5, -0.2)))
    for dtype in (np.float32, np.float64):
        for method in ('generatrix', 'cylinder_fit'):
            res = extract(up.astype(dtype), rig, ExtractionParams(method=method,
                                                                  backend='numba'))
            assert res.valid, res.reason
    after = {d: len(d.signatures) for d in dispatchers}
    assert after == before, [d.py_func.__name__ for d in dispatchers if after[d] != before[d]]
