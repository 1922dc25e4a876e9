"""Every package.xml lists what its modules import (ast walk; function-level imports too).

Each third-party or cross-package import of a package's modules (not its tests) needs an
`exec_depend` with the rosdep key a ROS user would install. ROSDEP_KEYS maps import names
to keys; pip-only packages use the rosdep pip convention `python3-<name>-pip`.
"""

import os
import sys
import xml.etree.ElementTree as ET

import pytest
from test_architecture_imports import imports_of, PACKAGES, project_modules, ROOT

#: import name -> rosdep key
ROSDEP_KEYS = {
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'yaml': 'python3-yaml',
    'cv2': 'python3-opencv',
    'numba': 'python3-numba',
    'pygame': 'python3-pygame',
    'google': 'python3-protobuf',
    'rosbags': 'python3-rosbags-pip',
    'abb_robot_client': 'python3-abb-robot-client-pip',
    'harvesters': 'python3-harvesters-pip',
    'pycrafter4500': 'python3-pycrafter4500-pip',
    'matplotlib': 'python3-matplotlib',
    'genicam': 'python3-harvesters-pip',
    'hidapi': 'python3-hid-pip',
    'hid': 'python3-hid-pip',
    'usb': 'python3-usb',
    'serial': 'python3-serial',
    'psutil': 'python3-psutil',
    'mcap': 'python3-mcap-pip',
    'ament_index_python': 'ament_index_python',
    'launch': 'launch',
    'launch_ros': 'launch_ros',
}


def exec_depends(pkg):
    root = ET.parse(os.path.join(ROOT, pkg, 'package.xml')).getroot()
    return {e.text.strip() for e in root if e.tag in ('exec_depend', 'depend')}


def required(pkg):
    """{rosdep key: [importing modules]} of package `pkg`'s modules."""
    stdlib = set(sys.stdlib_module_names)
    out = {}
    for m, path in project_modules().items():
        if m.split('.')[0] != pkg:
            continue
        for name in imports_of(path, m):
            top = name.split('.')[0]
            if top in stdlib or top == pkg or top == '__future__':
                continue
            if top in PACKAGES or top == 'slvs_msgs' or top == 'rclpy' or \
                    top.endswith(('_msgs', '_srvs', '_interfaces')):
                key = top
            elif top in ROSDEP_KEYS:
                key = ROSDEP_KEYS[top]
            else:
                key = f'<unknown import {top}: add it to ROSDEP_KEYS>'
            out.setdefault(key, set()).add(m)
    return out


@pytest.mark.parametrize('pkg', PACKAGES)
def test_every_import_has_an_exec_depend(pkg):
    have = exec_depends(pkg)
    missing = {k: sorted(v) for k, v in required(pkg).items() if k not in have}
    assert not missing, f'{pkg}/package.xml lacks exec_depend for {missing}'


def test_the_walk_finds_the_known_third_party_imports():
    assert 'python3-numba' in required('slvs_phase')
    assert 'python3-scipy' in required('slvs_sim')
    assert 'python3-abb-robot-client-pip' in required('slvs_sim')
