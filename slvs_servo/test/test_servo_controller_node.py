"""servo_controller node: closed loop through a fake rig, invalid features, cancel, teach.

The fake rig (in this test's own rclpy context) plays the trigger driver and the robot: it
integrates the Twists on cmd_vel (holding each for at most 0.1 s, like sim_camera and
egm_bridge) and answers `capture` by publishing the exact features of the current pose.
"""

import math
import threading
import time

from geometry_msgs.msg import Twist
import numpy as np
import pytest
import rclpy
from rclpy.action import ActionClient
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.parameter import Parameter
from scipy.linalg import expm
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe, wait_until
from slvs_msgs.action import ServoTo
from slvs_msgs.msg import ServoFeatures, ServoStatus
from slvs_msgs.srv import Capture, TeachFeatures
from slvs_phase.features import features_from_pose, pose_from_features

S_STAR = [0.05, 0.0, 0.45, 0.8, 1.0]
S_0 = [0.03, 0.0, 0.5, 0.5, -0.2]
# lambda dt = 0.5: a late step timer under load (a longer move) must not destabilise it;
# settle_time: under load the zero Twist can reach the rig after the capture request, and
# features of a still-moving rig are a delay that destabilises the loop
FAST = {'gain': 2.0, 'step_time': 0.25, 'max_linear_speed': 0.5, 'max_angular_speed': 2.0,
        'max_linear_acceleration': 0.0, 'max_angular_acceleration': 0.0,
        'settle_time': 0.15, 'position_tolerance': 2e-4,
        'angle_tolerance': math.radians(0.05), 'interaction': 'mean'}


def _features_msg(s, stamp, valid=True, reason=''):
    msg = ServoFeatures()
    msg.header.stamp = stamp
    msg.header.frame_id = 'camera_optical_frame'
    msg.x_o, msg.y_s, msg.z_o, msg.u, msg.w = (float(v) for v in s)
    msg.valid = valid
    msg.reason = reason
    return msg


def _twist(msg):
    return np.array([msg.linear.x, msg.linear.y, msg.linear.z,
                     msg.angular.x, msg.angular.y, msg.angular.z])


class FakeRig:
    """Robot + camera + trigger driver stand-in.

    Motion is integrated on the Twists' source timestamps (system time), so a lagging
    test process does not change how far the rig moves; a capture waits (bounded) for the
    robot to stop, as a real exposure after the stop would.
    """

    def __init__(self, peer, s0, valid=True, stamp_age=0.0, latency=0.0):
        self.peer = peer
        self.c_T_pipe = pose_from_features(s0)
        self.valid = valid
        self.stamp_age = stamp_age
        self.latency = latency
        self.lock = threading.Condition()
        self.twist = np.zeros(6)
        self.t_twist = self.t_last = None
        self.twists = []
        self.times = []
        self.captures = 0
        node = peer.node
        self.pub = node.create_publisher(ServoFeatures, 'features', 10)
        self.sub = node.create_subscription(Twist, 'cmd_vel', self._on_twist, 100)
        # its own group: the capture waits for the zero Twist, which must still get through
        self.srv = node.create_service(Capture, 'capture', self._on_capture,
                                       callback_group=ReentrantCallbackGroup())

    def _advance(self, now):
        """Integrate up to `now`; a twist is held for at most 0.1 s after it arrived."""
        if self.t_last is not None and np.any(self.twist):
            dt = max(0.0, min(now, self.t_twist + 0.1) - self.t_last)
            v, w = self.twist[:3], self.twist[3:]
            M = np.zeros((4, 4))
            M[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
            M[:3, 3] = v
            self.c_T_pipe = expm(-dt * M) @ self.c_T_pipe
            if now >= self.t_twist + 0.1:
                self.twist = np.zeros(6)     # the downstream command timeout
        self.t_last = now

    def _on_twist(self, msg, info):
        with self.lock:
            now = info['source_timestamp'] * 1e-9
            self._advance(now)
            self.twist = _twist(msg)
            self.t_twist = now
            self.twists.append(self.twist)
            self.times.append(now)
            self.lock.notify_all()

    def features(self, at_rest=False):
        """The exact features now, or (at_rest) once the robot has stopped.

        The capture callback may run before a queued zero Twist under load (two entities
        of one executor); a real capture exposes after the stop, so it measures where the
        robot stops at the latest: 0.1 s after the last Twist.
        """
        with self.lock:
            now = time.time()
            if at_rest and np.any(self.twist):
                now = max(now, self.t_twist + 0.1)
            self._advance(now)
            return features_from_pose(self.c_T_pipe)

    def publish(self, at_rest=False):
        stamp = self.peer.node.get_clock().now() - rclpy.duration.Duration(
            seconds=self.stamp_age)
        msg = _features_msg(self.features(at_rest), stamp.to_msg(), self.valid,
                            '' if self.valid else 'axis fit failed')
        if self.latency > 0.0:   # a slow pipeline: stamped at the capture, published later
            threading.Timer(self.latency, self.pub.publish, (msg,)).start()
        else:
            self.pub.publish(msg)

    def _on_capture(self, request, response):
        self.captures += 1
        with self.lock:
            self.lock.wait_for(lambda: not np.any(self.twist), timeout=2.0)
        self.publish(at_rest=True)
        response.success = True
        response.frames = 20
        return response


@pytest.fixture
def peer():
    p = RosPeer('servo_test_peer')
    yield p
    p.close()


def _goal(desired=S_STAR, **kw):
    goal = ServoTo.Goal()
    goal.desired = _features_msg(desired, rclpy.time.Time().to_msg())
    for k, v in kw.items():
        setattr(goal, k, v)
    return goal


def _send(peer, goal, feedback=None, timeout=20.0):
    client = ActionClient(peer.node, ServoTo, 'servo/servo_to')
    assert client.wait_for_server(timeout_sec=timeout), 'servo/servo_to not available'
    handle = peer.wait_future(client.send_goal_async(goal, feedback_callback=feedback),
                              timeout, 'goal acceptance')
    assert handle.accepted
    return client, handle


@pytest.mark.process
def test_step_mode_converges_through_capture(peer):
    rig = FakeRig(peer, S_0)
    feedback = []
    with TopicProbe(ServoStatus, 'servo/status', peer=peer) as status, \
            NodeProcess('slvs_servo', 'servo_controller', params=FAST) as node:
        _, handle = _send(peer, _goal(), feedback.append)
        result = peer.wait_future(handle.get_result_async(), 60.0, 'the servo result').result
        moves, start = [], None
        for tt, tw in zip(rig.times, rig.twists):
            if np.any(tw) and start is None:
                start = tt
            elif not np.any(tw) and start is not None:
                moves.append(round(tt - start, 3))
                start = None
        assert result.converged, (result.message, moves, [
            round(float(np.linalg.norm(f.feedback.error)), 4) for f in feedback],
            node.output()[-3000:])
        # each iteration: one capture, one feedback; the exact plant converges in a few
        assert 2 <= result.iterations <= 30
        assert len(feedback) == result.iterations
        assert rig.captures == result.iterations + 1
        s = rig.features()
        assert np.max(np.abs(s[:3] - S_STAR[:3])) < 2e-4
        np.testing.assert_allclose(result.final_error, np.asarray(
            [result.final_features.x_o, result.final_features.y_s, result.final_features.z_o,
             result.final_features.u, result.final_features.w]) - S_STAR, atol=1e-12)
        # the last command is an explicit zero, and moves were republished between stops
        wait_until(lambda: rig.twists and not np.any(rig.twists[-1]), 5.0,
                   what='a zero twist last')
        assert len(rig.twists) > 3 * result.iterations
        for t in rig.twists:
            assert np.linalg.norm(t[:3]) <= FAST['max_linear_speed'] + 1e-12
            assert np.linalg.norm(t[3:]) <= FAST['max_angular_speed'] + 1e-12
        states = {m.state for m in status.wait_count(1)}
        status.wait_for(lambda m: m.state == ServoStatus.CONVERGED, 5.0)
        assert {ServoStatus.MOVING, ServoStatus.WAITING_FEATURES} <= states | {
            m.state for m in status.messages}
        # A later goal that aborts, in the same process: rclpy refuses one call site that
        # logs at info and then at warning, which once killed the node here.
        rig.valid = False
        _, handle = _send(peer, _goal())
        result = peer.wait_future(handle.get_result_async(), 60.0, 'the second result').result
        assert not result.converged and 'features lost' in result.message
        assert node.alive(), node.output()[-3000:]
        assert node.stop() == 0


@pytest.mark.process
@pytest.mark.parametrize('case', ['invalid', 'stale', 'older_than_stop'])
def test_invalid_or_stale_features_never_move(peer, case):
    # invalid: flagged invalid; stale: stamped after the stop but 0.3 s old on arrival
    # (feature_max_age 0.1 s); older_than_stop: stamped before the capture request
    rig = FakeRig(peer, S_0, valid=(case != 'invalid'),
                  stamp_age=30.0 if case == 'older_than_stop' else 0.0,
                  latency=0.3 if case == 'stale' else 0.0)
    params = dict(FAST, max_lost_features=3, feature_max_age=0.1, capture_timeout=0.5)
    expected = {'invalid': 'axis fit failed', 'stale': 'stale features',
                'older_than_stop': 'no features within capture_timeout'}[case]
    with NodeProcess('slvs_servo', 'servo_controller', params=params) as node:
        _, handle = _send(peer, _goal())
        result = peer.wait_future(handle.get_result_async(), 30.0, 'the servo result').result
        assert not result.converged
        assert 'features lost' in result.message
        assert expected in result.message
        assert rig.captures == 3
        assert result.iterations == 0
        assert all(not np.any(t) for t in rig.twists)
        assert node.stop() == 0


@pytest.mark.process
def test_continuous_mode_cancel_stops_at_once_and_teach(peer):
    rig = FakeRig(peer, S_0)
    stop = threading.Event()

    def stream():
        while not stop.is_set():
            rig.publish()
            stop.wait(0.05)

    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000)
    with NodeProcess('slvs_servo', 'servo_controller', params=params) as node:
        teach = peer.node.create_client(TeachFeatures, 'servo/teach')
        # nothing received yet: teaching from the current features must fail
        req = TeachFeatures.Request(from_current=True)
        assert not peer.call(teach, req, 20.0).success
        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        try:
            resp = wait_until(lambda: (lambda r: r if r.success else None)(
                peer.call(teach, req)), 10.0, what='teach from current features')
            np.testing.assert_allclose([resp.features.x_o, resp.features.z_o], [0.03, 0.5],
                                       atol=1e-3)
            bad = TeachFeatures.Request(from_current=False, features=_features_msg(
                [0.0, 0.0, 0.45, 50.0, 0.0], rclpy.time.Time().to_msg()))
            resp = peer.call(teach, bad)
            assert not resp.success and 'camera y axis' in resp.message

            _, handle = _send(peer, _goal())
            wait_until(lambda: any(np.any(t) for t in rig.twists), 10.0,
                       what='a non-zero twist')
            n_before = len(rig.twists)
            cancel = handle.cancel_goal_async()
            t0 = time.monotonic()
            wait_until(lambda: len(rig.twists) > n_before and not np.any(rig.twists[-1]),
                       5.0, what='a zero twist after the cancel')
            assert time.monotonic() - t0 < 1.0
            peer.wait_future(cancel, 10.0, 'the cancel response')
            result = peer.wait_future(handle.get_result_async(), 10.0, 'the result')
            assert result.status == 5  # GoalStatus.STATUS_CANCELED
            n_after = len(rig.twists)
            # features keep streaming, the goal is over: nothing moves any more
            time_limit = time.monotonic() + 0.5
            wait_until(lambda: time.monotonic() > time_limit, 2.0)
            assert all(not np.any(t) for t in rig.twists[n_after:])
        finally:
            stop.set()
            streamer.join(5.0)
        assert node.stop() == 0


def test_parameters_are_validated_in_process():
    from slvs_servo.nodes.servo_controller import ServoController
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--disable-rosout-logs'])
    try:
        with pytest.raises(ValueError, match='mode'):
            ServoController(context=ctx, parameter_overrides=[Parameter('mode', value='jog')])
        with pytest.raises(ValueError, match='gain_at_infinity'):
            ServoController(context=ctx, parameter_overrides=[
                Parameter('gain_at_infinity', value=2.0)])
        node = ServoController(context=ctx)
        try:
            assert not node.set_parameters([Parameter('interaction', value='avg')])[0].successful
            assert not node.set_parameters([Parameter('gain', value=-1.0)])[0].successful
            assert not node.set_parameters([Parameter('gain_at_infinity', value=5.0)])[0] \
                .successful
            assert not node.set_parameters([Parameter('republish_rate', value=20.0)])[0] \
                .successful
            assert node.set_parameters([Parameter('interaction', value='desired')])[0] \
                .successful
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.process
def test_ctrl_c_during_a_goal_exits_cleanly(peer):
    rig = FakeRig(peer, S_0)
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000)
    with NodeProcess('slvs_servo', 'servo_controller', params=params) as node:
        _, handle = _send(peer, _goal())
        for _ in range(3):
            rig.publish()
        wait_until(lambda: any(np.any(t) for t in rig.twists), 10.0, what='a non-zero twist')
        # the execute callback blocks a pool thread: shutdown must release it
        assert node.stop() == 0
