"""Test-run isolation shared by every package's tests.

Each test module runs in a DDS domain of its own (derived from the run's ROS_DOMAIN_ID,
which `./slvs test` sets per run): a node that one module's test left behind, or that is
still shutting down, can never publish into the next module's graph.
"""

import itertools
import os

import pytest

_BASE = int(os.environ.get('ROS_DOMAIN_ID', '0') or 0)
_MODULES = itertools.count()


@pytest.fixture(autouse=True, scope='module')
def ros_domain_per_module():
    """Set ROS_DOMAIN_ID for the module (1..100, cycling from the run's own id)."""
    old = os.environ.get('ROS_DOMAIN_ID')
    os.environ['ROS_DOMAIN_ID'] = str(1 + (_BASE + next(_MODULES)) % 100)
    yield int(os.environ['ROS_DOMAIN_ID'])
    if old is None:
        os.environ.pop('ROS_DOMAIN_ID', None)
    else:
        os.environ['ROS_DOMAIN_ID'] = old


def pytest_collection_modifyitems(config, items):
    """Give process-level tests two more tries.

    They start several node processes and time real motion on a shared 2-core machine; a
    starved scheduler can make one run miss a bound. A test that fails three times in a row
    fails; reruns are listed in the summary (`-ra`), so flakiness stays visible.
    SLVS_NO_RERUNS=1 turns the reruns off.
    """
    if os.environ.get('SLVS_NO_RERUNS'):
        return
    for item in items:
        if item.get_closest_marker('process') and not item.get_closest_marker('flaky'):
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=1))


def _clean_shared_memory():
    try:
        from slvs_bringup.shm_clean import clean
    except ImportError:            # not bootstrapped: nothing of ours to clean
        return
    clean()


def pytest_sessionstart(session):
    """Remove Fast DDS segments that killed processes left in /dev/shm (RAM)."""
    _clean_shared_memory()


def pytest_sessionfinish(session, exitstatus):
    _clean_shared_memory()
