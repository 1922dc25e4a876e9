"""Style checks of slvs_phase (ament_flake8, ament_pep257), as `colcon test` runs them."""

import os
import subprocess
import sys

import pytest

PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# numpydoc layout: summary on the first line, sections without trailing blank lines.
PEP257_IGNORE = ['D213', 'D401', 'D407', 'D413', 'D417']


def _run(module, *args):
    # A fresh interpreter: flake8 forks worker processes, which is unsafe in a test
    # process that already runs rclpy and numba threads.
    return subprocess.run([sys.executable, '-m', module, *args], capture_output=True,
                          text=True, timeout=600)


@pytest.mark.lint
def test_flake8():
    out = _run('ament_flake8.main', PACKAGE_DIR)
    assert out.returncode == 0, 'flake8 errors:\n' + out.stdout + out.stderr


@pytest.mark.lint
def test_pep257():
    out = _run('ament_pep257.main', '--add-ignore', *PEP257_IGNORE, '--', PACKAGE_DIR)
    assert out.returncode == 0, 'docstring style errors:\n' + out.stdout + out.stderr
