"""The MCAP bag recorder: raw subscriptions -> rosbags Writer, read back, interrupted bags."""

import glob
import json
import os
import signal
import subprocess
import sys

from ament_index_python.packages import get_package_share_directory
from geometry_msgs.msg import Twist
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image
from slvs_bringup import recorder
from slvs_bringup.testing import RosPeer, wait_until
from slvs_msgs.msg import ServoFeatures


def _features(k):
    return ServoFeatures(x_o=0.01 * k, y_s=-0.002 * k, z_o=0.45, u=0.1, w=-0.2,
                         valid=k % 2 == 0, reason='' if k % 2 == 0 else f'bad {k}')


def _image(k):
    return Image(height=2, width=3, encoding='mono8', step=3, data=bytes(range(k, k + 6)))


class _RecorderContext:
    """A BagRecorder on its own Context, spun in the test thread."""

    def __init__(self, bag, topics):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=['--ros-args', '--disable-rosout-logs'])
        self.node = rclpy.create_node('rec_under_test', namespace='slvs',
                                      context=self.context, start_parameter_services=False)
        self.ex = SingleThreadedExecutor(context=self.context)
        self.ex.add_node(self.node)
        self.rec = recorder.BagRecorder(self.node, bag, topics, chunk_period=0.2)

    def spin_until(self, predicate, timeout):
        return wait_until(lambda: self.ex.spin_once(timeout_sec=0.02) or predicate(), timeout)

    def close(self):
        self.rec.close()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.mark.process
def test_record_and_read_back_every_message_with_definitions(tmp_path):
    bag = str(tmp_path / 'bag')
    n = 12
    with RosPeer('bag_pub') as peer:
        pubs = {'features': peer.node.create_publisher(ServoFeatures, 'features', 50),
                'cmd_vel': peer.node.create_publisher(Twist, 'cmd_vel', 50),
                'camera/image_raw': peer.node.create_publisher(Image, 'camera/image_raw', 50)}
        rc = _RecorderContext(bag, {'features': 'slvs_msgs/msg/ServoFeatures',
                                    'cmd_vel': None, 'camera/image_raw': None})
        try:
            rc.spin_until(lambda: len(rc.rec.counts) == 3, 10.0)
            for p in pubs.values():
                rc.spin_until(lambda p=p: p.get_subscription_count() >= 1, 10.0)
            for k in range(n):
                pubs['features'].publish(_features(k))
                pubs['cmd_vel'].publish(Twist())
                pubs['camera/image_raw'].publish(_image(k))
            rc.spin_until(lambda: all(c == n for c in rc.rec.counts.values()), 10.0)
        finally:
            rc.close()
    assert recorder.bag_is_complete(bag)
    from rosbags.rosbag2 import Reader
    import yaml
    with open(os.path.join(bag, 'metadata.yaml')) as f:
        meta = yaml.safe_load(f)['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == 'mcap' and meta['version'] == 9
    assert meta['message_count'] == 3 * n
    with Reader(bag) as r:
        conns = {c.topic: c for c in r.connections}
        assert set(conns) == {'/slvs/features', '/slvs/cmd_vel', '/slvs/camera/image_raw'}
        for c in conns.values():
            assert c.msgcount == n
            assert c.msgdef.data.strip()
        assert 'float64 x_o' in conns['/slvs/features'].msgdef.data
        assert 'MSG: std_msgs/Header' in conns['/slvs/features'].msgdef.data
        # the type hash equals what rosidl generated for slvs_msgs
        share = get_package_share_directory('slvs_msgs')
        with open(os.path.join(share, 'msg', 'ServoFeatures.json')) as f:
            want = json.load(f)['type_hashes'][0]['hash_string']
        assert conns['/slvs/features'].digest == want
        got = {'features': [], 'images': []}
        for c, _, data in r.messages():
            if c.topic == '/slvs/features':
                got['features'].append(deserialize_message(bytes(data), ServoFeatures))
            elif c.topic == '/slvs/camera/image_raw':
                got['images'].append(deserialize_message(bytes(data), Image))
    assert got['features'] == [_features(k) for k in range(n)]
    assert [bytes(m.data) for m in got['images']] == [bytes(_image(k).data) for k in range(n)]


@pytest.mark.process
def test_killed_recorder_leaves_a_bag_readable_up_to_the_last_chunk(tmp_path):
    bag = str(tmp_path / 'killed')
    cmd = [sys.executable, '-m', 'slvs_bringup.recorder', 'record', '-o', bag,
           'features:slvs_msgs/msg/ServoFeatures', '--chunk-period', '0.2']
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        with RosPeer('bag_pub2') as peer:
            pub = peer.node.create_publisher(ServoFeatures, 'features', 100)
            peer.wait_for_subscribers(pub, 1, 20.0)
            first = 20
            for k in range(first):
                pub.publish(_features(k))
            mcap = os.path.join(bag, 'killed.mcap')

            def flushed():
                try:
                    return len(recorder.scan_mcap(mcap)[2]) >= first
                except (OSError, ValueError):
                    return False
            wait_until(flushed, 20.0, what='the first chunk on disk')
            for k in range(first, first + 30):
                pub.publish(_features(k))
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert not recorder.bag_is_complete(bag)
    out = subprocess.run([sys.executable, '-m', 'slvs_bringup.recorder', 'info', bag],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert 'interrupted bag' in out.stdout and '/slvs/features' in out.stdout
    assert recorder.bag_is_complete(bag)
    assert glob.glob(os.path.join(bag, '*.mcap.interrupted'))
    msgs = [deserialize_message(bytes(d), ServoFeatures)
            for _, _, _, d in recorder.read_bag(bag)]
    assert first <= len(msgs) <= first + 30
    assert msgs == [_features(k) for k in range(len(msgs))]
    out = subprocess.run([sys.executable, '-m', 'slvs_bringup.recorder', 'echo', bag,
                          '/slvs/features', '--count', '2'],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and 'x_o: 0.01' in out.stdout, out.stderr
