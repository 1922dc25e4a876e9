"""docs/MODULES.md lists every project module, and only modules that exist."""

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
