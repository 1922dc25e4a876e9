"""The bootstrap is idempotent: a rerun with nothing changed installs and builds nothing."""

import os
import subprocess
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_bootstrap_rerun_does_nothing():
    env = dict(os.environ)
    env.pop('SLVS_QUIET', None)
    t0 = time.monotonic()
    out = subprocess.run(['bash', os.path.join(ROOT, 'scripts', 'bootstrap.sh')],
                         capture_output=True, text=True, timeout=600, env=env)
    elapsed = time.monotonic() - t0
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith('[bootstrap]')]
    assert lines == ['[bootstrap] ready'], out.stderr
    # The bound for a no-change rerun is 20 s; it takes well under one.
    assert elapsed < 20.0, f'no-change bootstrap took {elapsed:.1f} s'


def test_ci_entry_point_runs_the_readme_test_command():
    with open(os.path.join(ROOT, '.ci', 'run')) as f:
        ci = f.read()
    with open(os.path.join(ROOT, 'README.md')) as f:
        readme = f.read()
    assert './slvs test' in ci and './slvs test' in readme and './slvs demo' in readme
    assert 'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST' in ci and 'ROS_DOMAIN_ID' in ci
    assert '"$rc" -eq 5' in ci
