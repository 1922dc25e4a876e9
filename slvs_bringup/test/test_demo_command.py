"""`slvs demo --composed`, started the way `./slvs demo` starts it (issue 15: composed end to end).

One path point of the realistic world through the EGM emulator, every node in one process:
the command exits 0, every point converges, and the corrected torch beats the offline
program of the same world; the report folder is complete and says how the graph ran.
"""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.process

# s: a bound, not a figure (one point took 2.3 min at load 20 on 2 cores); pytest.ini's is 900
TIMEOUT = 840.0


def test_composed_demo_corrects_the_offline_program(tmp_path):
    out = tmp_path / 'demo'
    cmd = [sys.executable, '-m', 'slvs_bringup.cli', 'demo', '--composed', '--points', '1',
           '--out', str(out)]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=TIMEOUT, env=dict(os.environ, PYTHONUNBUFFERED='1'))
    assert proc.returncode == 0, proc.stdout[-4000:]
    assert 'composed' in proc.stdout
    with open(out / 'report.json') as f:
        report = json.load(f)
    meta, summary = report['meta'], report['summary']
    assert meta['composed'] is True and meta['world'] == 'realistic' and meta['points'] == 1
    assert meta['converged_points'] == 1, proc.stdout[-4000:]
    assert summary['corrected_points'] == 1
    olp, cor = summary['olp'], summary['corrected']
    # the injected errors are ~1 mm / ~1 deg; the corrected path must be far better
    assert olp['distance']['mean'] > 0.5e-3
    assert cor['distance']['mean'] < 0.2 * olp['distance']['mean']
    assert cor['angle']['mean'] < 0.2 * olp['angle']['mean']
    for name in ('summary.md', 'fig15_errors.png', 'run/path.yaml'):
        assert (out / name).is_file(), name
