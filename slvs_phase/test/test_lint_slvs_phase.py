"""Style checks of slvs_phase (ament_flake8, ament_pep257), as `colcon test` runs them."""

import os

import pytest

PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# numpydoc layout: summary on the first line, sections without trailing blank lines.
PEP257_IGNORE = ['D213', 'D401', 'D407', 'D413', 'D417']


@pytest.mark.lint
def test_flake8():
    from ament_flake8.main import main_with_errors
    rc, errors = main_with_errors(argv=[PACKAGE_DIR])
    assert rc == 0, f'{len(errors)} flake8 errors:\n' + '\n'.join(errors)


@pytest.mark.lint
def test_pep257():
    from ament_pep257.main import main
    assert main(argv=['--add-ignore', *PEP257_IGNORE, '--', PACKAGE_DIR]) == 0, \
        'docstring style errors (see the output above)'
