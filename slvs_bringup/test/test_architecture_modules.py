"""docs/MODULES.md lists every project module, and only modules that exist.

A new module: `python slvs_bringup/test/test_architecture_modules.py` adds its row (the
first line of its docstring, its project imports); edit the row if it needs more.
"""

import os
import re

from test_architecture_imports import project_modules, ROOT


def listed():
    with open(os.path.join(ROOT, 'docs', 'MODULES.md')) as f:
        return re.findall(r'^\| `([\w.]+)` \|', f.read(), re.M)


def test_every_listed_module_exists():
    missing = sorted(set(listed()) - set(project_modules()))
    assert not missing, f'docs/MODULES.md lists modules that do not exist: {missing}'


def test_every_project_module_is_listed_once():
    names = listed()
    unlisted = sorted(set(project_modules()) - set(names))
    assert not unlisted, f'docs/MODULES.md does not list: {unlisted}'
    twice = sorted({n for n in names if names.count(n) > 1})
    assert not twice, f'docs/MODULES.md lists twice: {twice}'


def add_missing():
    """Append rows for unlisted modules (first docstring line, project imports)."""
    import ast
    from test_architecture_imports import graph
    mods, g = project_modules(), graph()
    path = os.path.join(ROOT, 'docs', 'MODULES.md')
    with open(path) as f:
        text = f.read()
    have = set(listed())
    rows = []
    for m in sorted(set(mods) - have):
        with open(mods[m]) as f:
            doc = (ast.get_docstring(ast.parse(f.read())) or '').split('\n')[0]
        pkg = m.split('.')[0]
        deps = sorted({d.split('.')[0] if d.split('.')[0] != pkg else d[len(pkg) + 1:]
                       for d in g[m]})
        rows.append(f'| `{m}` | {doc} | {", ".join(deps)} |')
    lines = text.rstrip('\n').split('\n') + rows
    head = [ln for ln in lines if not ln.startswith('| `')]
    table = sorted((ln for ln in lines if ln.startswith('| `')),
                   key=lambda ln: ln.split('`')[1])
    with open(path, 'w') as f:
        f.write('\n'.join(head + table) + '\n')
    print('\n'.join(rows) or 'nothing to add')


if __name__ == '__main__':
    import sys
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    add_missing()
