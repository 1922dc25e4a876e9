"""The Fast DDS profile env.sh installs: loopback only, large images in one piece.

Process-level: a 2560 x 2048 32FC1 Image (21 MB, larger than Fast DDS's default shared
memory segment) is sent to another process, which answers with its digest; the bytes must
arrive intact, several times in a row (buffers are reused).
"""

import hashlib
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from slvs_bringup.testing import RosPeer, TopicProbe, wait_until

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
CONFIG = os.path.join(ROOT, 'slvs_bringup', 'config')
NS = '{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}'

_DIGEST_ECHO = r"""
import hashlib, rclpy
from sensor_msgs.msg import Image
from std_msgs.msg import String
rclpy.init()
n = rclpy.create_node('digest_echo', namespace='slvs')
pub = n.create_publisher(String, 'test/digest', 10)
n.create_subscription(Image, 'test/big_image', lambda m: pub.publish(
    String(data=f'{m.width}x{m.height}:{hashlib.sha256(bytes(m.data)).hexdigest()}')), 10)
try:
    rclpy.spin(n)
except KeyboardInterrupt:
    pass
"""


def _transports(path):
    root = ET.parse(path).getroot()
    return {d.find(NS + 'transport_id').text: d
            for d in root.iter(NS + 'transport_descriptor')}


def test_env_points_fastdds_at_the_localhost_profile():
    env = {k: v for k, v in os.environ.items() if k != 'FASTRTPS_DEFAULT_PROFILES_FILE'}
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    out = subprocess.run(['bash', '-c', 'source scripts/env.sh >/dev/null 2>&1; '
                          'echo "$FASTRTPS_DEFAULT_PROFILES_FILE"'], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == os.path.join(ROOT, 'slvs_bringup', 'config', 'fastdds_localhost.xml')
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = ''
    out = subprocess.run(['bash', '-c', 'source scripts/env.sh >/dev/null 2>&1; '
                          'echo "[$FASTRTPS_DEFAULT_PROFILES_FILE]"'], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == '[]', 'a profile variable set (even empty) by the user must be kept'


@pytest.mark.parametrize('name', ['fastdds_localhost.xml', 'fastdds_network.xml'])
def test_profiles_use_a_large_shm_segment_and_no_builtin_transports(name):
    path = os.path.join(CONFIG, name)
    tr = _transports(path)
    shm = [d for d in tr.values() if d.find(NS + 'type').text == 'SHM']
    assert len(shm) == 1
    assert int(shm[0].find(NS + 'segment_size').text) >= 2560 * 2048 * 4
    assert int(shm[0].find(NS + 'maxMessageSize').text) >= 1 << 20
    root = ET.parse(path).getroot()
    assert root.find(f'.//{NS}useBuiltinTransports').text == 'false'


def test_localhost_profile_udp_is_loopback_only():
    udp = [d for d in _transports(os.path.join(CONFIG, 'fastdds_localhost.xml')).values()
           if d.find(NS + 'type').text == 'UDPv4']
    assert len(udp) == 1
    addresses = [a.text for a in udp[0].iter(NS + 'address')]
    assert addresses == ['127.0.0.1']


@pytest.mark.process
def test_a_full_resolution_phase_map_crosses_processes_intact():
    from sensor_msgs.msg import Image
    from std_msgs.msg import String
    assert os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', '').endswith('.xml')
    proc = subprocess.Popen([sys.executable, '-c', _DIGEST_ECHO], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    peer = RosPeer('dds_profile_test')
    try:
        with TopicProbe(String, 'test/digest', peer=peer) as probe:
            pub = peer.node.create_publisher(Image, 'test/big_image', 10)
            peer.wait_for_subscribers(pub, timeout=30)
            wait_until(lambda: peer.node.count_publishers('test/digest') > 0, 30,
                       what='the digest publisher')
            rng = np.random.default_rng(3)
            for k in range(3):
                data = rng.random((2048, 2560), dtype=np.float32).tobytes()
                msg = Image(height=2048, width=2560, encoding='32FC1', step=4 * 2560,
                            data=data)
                pub.publish(msg)
                want = f'2560x2048:{hashlib.sha256(data).hexdigest()}'
                probe.wait_for(lambda m, w=want: m.data == w, timeout=30,
                               what=f'the digest of image {k}')
    finally:
        peer.close()
        proc.send_signal(2)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out.decode(errors='replace')
