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


def _latched_qos():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      reliability=ReliabilityPolicy.RELIABLE)


def _info(k):
    from sensor_msgs.msg import CameraInfo
    return CameraInfo(height=1024, width=1280 + k, distortion_model='plumb_bob',
                      d=[0.0] * 5, k=[1.0] * 9)


def _metadata_topics(bag):
    import yaml
    with open(os.path.join(bag, 'metadata.yaml')) as f:
        meta = yaml.safe_load(f)['rosbag2_bagfile_information']
    return {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}, meta


@pytest.mark.process
@pytest.mark.parametrize('order', ['graph_first', 'recorder_first'])
def test_record_all_gets_latched_topics_and_their_offered_qos(tmp_path, order):
    """`--all` records a transient-local topic whichever starts first (issue 17)."""
    from sensor_msgs.msg import CameraInfo
    bag = str(tmp_path / 'latched')
    with RosPeer('bag_latched') as peer:
        rc = None
        if order == 'recorder_first':
            rc = _RecorderContext(bag, {})
            # a subscriber alone makes the topic known before any publisher exists
            peer.node.create_subscription(CameraInfo, 'camera/camera_info', lambda m: None, 1)
            rc.spin_until(lambda: '/slvs/camera/camera_info' in rc.rec.counts, 10.0)
        pub = peer.node.create_publisher(CameraInfo, 'camera/camera_info', _latched_qos())
        pub.publish(_info(0))
        vel = peer.node.create_publisher(Twist, 'cmd_vel', 10)
        try:
            if rc is None:
                rc = _RecorderContext(bag, {})
            rc.spin_until(lambda: rc.rec.counts.get('/slvs/camera/camera_info', 0) >= 1
                          and '/slvs/cmd_vel' in rc.rec.counts, 15.0)
            rc.spin_until(lambda: vel.get_subscription_count() >= 1, 10.0)
            vel.publish(Twist())
            rc.spin_until(lambda: rc.rec.counts.get('/slvs/cmd_vel', 0) >= 1, 10.0)
            # more graph polls (every 0.2 s here): a re-made subscription must not record
            # the latched message twice
            polls = [0]
            rc.node.create_timer(0.2, lambda: polls.__setitem__(0, polls[0] + 1))
            rc.spin_until(lambda: polls[0] >= 5, 10.0)
        finally:
            if rc is not None:
                rc.close()
    topics, meta = _metadata_topics(bag)
    info = topics['/slvs/camera/camera_info']
    assert info['message_count'] == 1
    profiles = info['topic_metadata']['offered_qos_profiles']
    assert profiles and profiles[0]['durability'] == 'transient_local'
    assert profiles[0]['reliability'] == 'reliable'
    assert topics['/slvs/cmd_vel']['topic_metadata']['offered_qos_profiles'][0][
        'durability'] == 'volatile'
    assert meta['custom_data'] == {'slvs.stopped_by': 'close'}
    # the MCAP channel carries the same profiles (what ros2 bag play reads to re-latch)
    _, channels, msgs = recorder.scan_mcap(glob.glob(os.path.join(bag, '*.mcap'))[0])
    chan = {c[1]: c[3] for c in channels.values()}
    assert 'transient_local' in chan['/slvs/camera/camera_info']['offered_qos_profiles']
    got = [deserialize_message(d, CameraInfo) for cid, _, d in msgs
           if channels[cid][1] == '/slvs/camera/camera_info']
    assert got == [_info(0)]


def test_action_types_match_what_rosidl_generated():
    """Action feedback can be recorded: its types hash as rosidl hashed them."""
    store = recorder.build_typestore()
    share = get_package_share_directory('slvs_msgs')
    with open(os.path.join(share, 'action', 'ServoTo.json')) as f:
        want = {t['type_name']: t['hash_string'] for t in json.load(f)['type_hashes']}
    for part in ('Goal', 'Result', 'Feedback', 'FeedbackMessage'):
        name = f'slvs_msgs/action/ServoTo_{part}'
        msgdef, rihs01 = recorder.message_definition(store, name)
        assert rihs01 == want[name]
        assert msgdef.strip()
    msgdef, _ = recorder.message_definition(store, 'slvs_msgs/action/ServoTo_FeedbackMessage')
    assert msgdef.startswith('unique_identifier_msgs/UUID goal_id\n'
                             'slvs_msgs/action/ServoTo_Feedback feedback')
    assert 'MSG: slvs_msgs/action/ServoTo_Feedback' in msgdef
    assert 'MSG: geometry_msgs/Twist' in msgdef
    with pytest.raises(ValueError, match='3 parts'):
        recorder.action_types('int32 a\n---\nint32 b', 'p', 'Bad')


@pytest.mark.process
def test_action_feedback_and_status_are_recorded(tmp_path):
    from action_msgs.msg import GoalStatusArray
    from slvs_msgs.action import ServoTo
    bag = str(tmp_path / 'action')
    topic = '/slvs/servo/servo_to/_action/feedback'
    with RosPeer('bag_action') as peer:
        fb = peer.node.create_publisher(ServoTo.Impl.FeedbackMessage, topic, 10)
        st = peer.node.create_publisher(GoalStatusArray, '/slvs/servo/servo_to/_action/status',
                                        _latched_qos())
        st.publish(GoalStatusArray())
        rc = _RecorderContext(bag, {})
        try:
            rc.spin_until(lambda: topic in rc.rec.counts, 15.0)
            rc.spin_until(lambda: fb.get_subscription_count() >= 1, 10.0)
            msg = ServoTo.Impl.FeedbackMessage()
            msg.feedback.iteration = 7
            msg.feedback.twist.linear.x = 0.001
            fb.publish(msg)
            rc.spin_until(lambda: rc.rec.counts.get(topic, 0) >= 1
                          and rc.rec.counts.get('/slvs/servo/servo_to/_action/status', 0), 10.0)
        finally:
            rc.close()
    got = [deserialize_message(bytes(d), ServoTo.Impl.FeedbackMessage)
           for t, _, _, d in recorder.read_bag(bag, [topic])]
    assert [m.feedback.iteration for m in got] == [7]
    assert got[0].feedback.twist.linear.x == 0.001


@pytest.mark.process
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_recorder_started_in_the_background_stops_on_signal(tmp_path, sig):
    """A script's background job gets SIGINT ignored; the recorder still closes its bag."""
    bag = str(tmp_path / 'bg')
    cmd = [sys.executable, '-m', 'slvs_bringup.recorder', 'record', '-o', bag,
           'features:slvs_msgs/msg/ServoFeatures']

    def ignore_sigint():            # what a non-interactive shell does for `cmd &`
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            preexec_fn=ignore_sigint)
    try:
        with RosPeer('bag_pub_bg') as peer:
            pub = peer.node.create_publisher(ServoFeatures, 'features', 10)
            peer.wait_for_subscribers(pub, 1, 20.0)
            pub.publish(_features(2))
            mcap = os.path.join(bag, 'bg.mcap')
            # the recorder flushes a chunk every second: wait for the message on disk

            def flushed():
                try:
                    return len(recorder.scan_mcap(mcap)[2]) >= 1
                except (OSError, ValueError):      # not created or not flushed yet
                    return False
            wait_until(flushed, 20.0, what='the message on disk')
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0
    assert f'stopped by {sig.name}' in out
    assert recorder.bag_is_complete(bag)
    info = subprocess.run([sys.executable, '-m', 'slvs_bringup.recorder', 'info', bag],
                          capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert f'stopped:  {sig.name}' in info.stdout
    assert 'offered QoS: reliable/volatile' in info.stdout
