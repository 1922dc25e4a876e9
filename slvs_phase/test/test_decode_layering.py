"""The decoder's modules import downwards only: kernels and reference never import callers.

Layers, bottom first: patterns, parallel, parameters -> decode_layout -> decode_numpy,
decode_kernels -> decode -> hdr (the fusion of decoded exposures) -> decode_sequence ->
nodes. Read from the sources (ast), so nothing is imported.
"""

import ast
import os

import pytest

PKG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'slvs_phase')

#: what each decoder module may import from slvs_phase (anywhere in the module)
ALLOWED = {
    'decode_layout': {'patterns'},
    'decode_numpy': {'decode_layout'},
    'decode_kernels': {'decode_layout', 'parallel', 'patterns'},
    'decode': {'decode_layout', 'decode_numpy', 'decode_kernels', 'parameters'},
    'hdr': {'decode'},
    'decode_sequence': {'decode', 'hdr', 'parameters', 'patterns'},
    'warmup': set(),
}


def slvs_phase_imports(module):
    """Names of the slvs_phase modules `module` imports (top level or inside functions)."""
    with open(os.path.join(PKG, module + '.py')) as f:
        tree = ast.parse(f.read())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == 'slvs_phase':
                found.update(a.name for a in node.names)
            elif node.module.startswith('slvs_phase.'):
                found.add(node.module.split('.')[1])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith('slvs_phase.'):
                    found.add(a.name.split('.')[1])
    return found


@pytest.mark.parametrize('module', list(ALLOWED))
def test_imports_go_downwards_only(module):
    extra = slvs_phase_imports(module) - ALLOWED[module]
    assert not extra, f'{module} imports {sorted(extra)}, above it or beside it'


def test_no_module_level_kernel_state():
    # the backend is chosen by a cached factory, never kept in a `global`
    for module in ('decode', 'decode_kernels', 'decode_numpy', 'decode_layout'):
        with open(os.path.join(PKG, module + '.py')) as f:
            tree = ast.parse(f.read())
        assert not any(isinstance(n, ast.Global) for n in ast.walk(tree)), module


def test_warmup_lists_modules_it_does_not_import():
    from slvs_phase import warmup
    assert 'slvs_phase.decode_kernels' in warmup.KERNEL_MODULES
    assert 'slvs_phase.extraction_kernels' in warmup.KERNEL_MODULES
