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
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe, wait_until, WaitTimeout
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
        self.mutate = None           # callable(msg) changing each published feature set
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
        if self.mutate is not None:
            self.mutate(msg)
        if self.latency > 0.0:   # a slow pipeline: stamped at the capture, published later
            threading.Timer(self.latency, self.pub.publish, (msg,)).start()
        else:
            self.pub.publish(msg)

    def _on_capture(self, request, response):
        self.captures += 1

        def stopped():
            # a zero Twist, or the rig's own command timeout (_advance: 0.1 s after the
            # last one) when the zero Twist is late or lost: re-checked every 20 ms, not
            # only on a Twist's notify
            self._advance(time.time())
            return not np.any(self.twist)
        deadline = time.monotonic() + 2.0
        with self.lock:
            while not stopped() and time.monotonic() < deadline:
                self.lock.wait(0.02)
        self.publish(at_rest=True)
        response.success = True
        response.frames = 20
        return response


@pytest.fixture
def peer():
    # four threads: two captures waiting for the robot to stop must leave the Twist
    # subscription a thread (with two, both could wait out their 2 s bound)
    p = RosPeer('servo_test_peer', threads=4)
    yield p
    p.close()


def _goal(desired=S_STAR, **kw):
    goal = ServoTo.Goal()
    goal.desired = _features_msg(desired, rclpy.time.Time().to_msg())
    for k, v in kw.items():
        setattr(goal, k, v)
    return goal


class _LockedActionClient(ActionClient):
    """rclpy's ActionClient without its send/response race.

    rclpy (Jazzy) registers a request's future only after sending the request: when the
    executor thread takes the response in between (a loaded machine, a fast server), the
    response is dropped ('Ignoring unexpected goal response') and the future never
    completes. One lock around sending and taking closes the window.
    """

    def __init__(self, *args, **kwargs):
        self._race_lock = threading.RLock()
        super().__init__(*args, **kwargs)

    def send_goal_async(self, *args, **kwargs):
        with self._race_lock:
            return super().send_goal_async(*args, **kwargs)

    def _cancel_goal_async(self, *args, **kwargs):
        with self._race_lock:
            return super()._cancel_goal_async(*args, **kwargs)

    def _get_result_async(self, *args, **kwargs):
        with self._race_lock:
            return super()._get_result_async(*args, **kwargs)

    async def execute(self, taken_data):
        with self._race_lock:
            return await super().execute(taken_data)


def _send(peer, goal, feedback=None, timeout=20.0, client=None):
    """Send `goal` (through `client`, or a new client); returns (client, accepted handle)."""
    new = client is None
    if new:
        client = _LockedActionClient(peer.node, ServoTo, 'servo/servo_to')
    assert client.wait_for_server(timeout_sec=timeout), 'servo/servo_to not available'
    if new:   # the node has discovered the rig's publishers too (RosPeer.sync_with)
        assert peer.sync_with('servo_controller', '/slvs', timeout), 'no parameter services'
    handle = peer.wait_future(client.send_goal_async(goal, feedback_callback=feedback),
                              timeout, 'goal acceptance')
    assert handle.accepted
    return client, handle


class _Streaming:
    """Publish the rig's feature sets every 50 ms, as a streaming camera does, meanwhile.

    Started before the goal is sent: a continuous-mode goal iterates on sets newer than its
    start and counts a lost set each `feature_max_age` without one, so the sets must be
    flowing when the node's execute callback starts it (after the client has seen the
    acceptance), however late that is on a loaded machine.
    """

    def __init__(self, rig):
        self.rig, self.stop = rig, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop.is_set():
            self.rig.publish()
            self.stop.wait(0.05)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5.0)

    def wait_moving(self, node, timeout=10.0):
        """Until the rig gets a non-zero twist; the node's log in the failure."""
        try:
            wait_until(lambda: any(np.any(t) for t in self.rig.twists), timeout,
                       what='a non-zero twist')
        except WaitTimeout as exc:
            raise AssertionError(f'{exc}; node log: {node.output()[-4000:]}') from None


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
        # + 1: the teach-free first capture; a capture whose set came after capture_timeout
        # is asked again without an iteration (seen after the other servo modules: 13 for
        # 11, not understood yet; issue 17)
        assert result.iterations + 1 <= rig.captures <= result.iterations + 3, (
            rig.captures, result.iterations, node.output()[-4000:])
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
    # capture_timeout: long where features do come (a loaded machine delays them past a
    # short window, which would read as 'no features'), short where none ever counts
    params = dict(FAST, max_lost_features=3, feature_max_age=0.1,
                  capture_timeout=0.5 if case == 'older_than_stop' else 5.0)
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
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000)
    with NodeProcess('slvs_servo', 'servo_controller', params=params) as node:
        teach = peer.node.create_client(TeachFeatures, 'servo/teach')
        # nothing received yet: teaching from the current features must fail
        req = TeachFeatures.Request(from_current=True)
        assert not peer.call(teach, req, 20.0).success
        with _Streaming(rig) as stream:
            resp = wait_until(lambda: (lambda r: r if r.success else None)(
                peer.call(teach, req)), 10.0, what='teach from current features')
            np.testing.assert_allclose([resp.features.x_o, resp.features.z_o], [0.03, 0.5],
                                       atol=1e-3)
            bad = TeachFeatures.Request(from_current=False, features=_features_msg(
                [0.0, 0.0, 0.45, 50.0, 0.0], rclpy.time.Time().to_msg()))
            resp = peer.call(teach, bad)
            assert not resp.success and 'camera y axis' in resp.message

            _, handle = _send(peer, _goal())
            stream.wait_moving(node)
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
        with _Streaming(rig) as stream:
            _, handle = _send(peer, _goal())
            stream.wait_moving(node)
            # the execute callback blocks a pool thread: shutdown must release it
            assert node.stop() == 0


# -- issue 17: bad stamps, bad goals, latched status, memory ---------------------------------

def _far_future(msg):
    msg.header.stamp.sec += 3600


def _nanosec_overflow(msg):
    msg.header.stamp.nanosec = 4294967295


def _negative_sec(msg):
    msg.header.stamp.sec = -1


@pytest.mark.process
def test_bad_stamps_never_move_never_crash_and_later_goals_work(peer):
    """One far-future / nanosec-overflow / sec = -1 stamp per goal: no motion, no exit."""
    rig, client = FakeRig(peer, S_0), None
    # capture_timeout: the valid goal at the end must not time out under load (3 s did
    # twice in a row in a no-rerun suite)
    params = dict(FAST, max_lost_features=2, capture_timeout=5.0)
    with TopicProbe(ServoStatus, 'servo/status', peer=peer) as status, \
            NodeProcess('slvs_servo', 'servo_controller', params=params) as node:
        captures = []
        for mutate in (_far_future, _nanosec_overflow, _negative_sec):
            rig.mutate = mutate
            n, c = len(rig.twists), rig.captures
            client, handle = _send(peer, _goal(), timeout=60.0, client=client)
            result = peer.wait_future(handle.get_result_async(), 30.0, 'the result').result
            captures.append(rig.captures - c)
            assert not result.converged and 'no features within capture_timeout' in \
                result.message, (mutate.__name__, result.message)
            assert all(not np.any(t) for t in rig.twists[n:]), mutate.__name__
            assert node.alive(), node.output()[-3000:]
        # the rejections were counted and logged once per burst, with the reason
        out = node.output()
        for text in ('in the future', 'nanosec = 4294967295', 'negative'):
            assert text in out, (text, 'captures served per goal', captures, out[-6000:])
        status.wait_for(lambda m: m.rejected_features >= 6, 10.0)
        # the controller still serves goals
        rig.mutate = None
        client, handle = _send(peer, _goal(), timeout=60.0, client=client)
        result = peer.wait_future(handle.get_result_async(), 60.0, 'the good result').result
        assert result.converged, (result.message, rig.captures, node.output()[-4000:])
        assert node.stop() == 0


@pytest.mark.process
def test_continuous_mode_holds_still_on_one_future_stamp_then_serves_the_next_goal(peer):
    rig, client = FakeRig(peer, S_0), None
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000,
                  feature_max_age=0.3, max_lost_features=2)
    with NodeProcess('slvs_servo', 'servo_controller', params=params) as node:
        client, handle = _send(peer, _goal(), timeout=60.0, client=client)
        rig.mutate = _far_future
        rig.publish()
        try:
            result = peer.wait_future(handle.get_result_async(), 30.0, 'the result').result
        except Exception:
            print('NODE OUTPUT', node.output())
            raise
        # held still; the normal stale stop counted the lost sets and aborted
        assert not result.converged and 'no new features' in result.message
        assert not any(np.any(t) for t in rig.twists)
        for mutate in (_nanosec_overflow, _negative_sec):
            client, handle = _send(peer, _goal(), timeout=60.0, client=client)
            rig.mutate = mutate
            rig.publish()
            try:
                result = peer.wait_future(handle.get_result_async(), 30.0, 'the result').result
            except Exception:
                print('NODE OUTPUT', node.output())
                raise
            assert 'no new features' in result.message and node.alive()
        assert not any(np.any(t) for t in rig.twists)
        # a valid stream moves again
        rig.mutate = None
        with _Streaming(rig) as stream:
            client, handle = _send(peer, _goal(), timeout=60.0, client=client)
            stream.wait_moving(node)
            peer.wait_future(handle.cancel_goal_async(), 10.0, 'the cancel response')
        assert node.stop() == 0


@pytest.mark.process
def test_bad_goals_and_teach_say_why_status_is_latched_with_a_heartbeat(peer):
    from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         reliability=ReliabilityPolicy.RELIABLE)
    params = dict(FAST, status_period=3600.0)
    client = None
    with NodeProcess('slvs_servo', 'servo_controller', params=params) as node:
        teach = peer.node.create_client(TeachFeatures, 'servo/teach')
        assert teach.wait_for_service(timeout_sec=20.0)
        # a late joiner gets the last status at once (no heartbeat within the hour)
        with TopicProbe(ServoStatus, 'servo/status', qos=latched, peer=peer) as late:
            first = late.wait_for(timeout=10.0, what='the latched status')
            assert first.state == ServoStatus.IDLE and first.message == 'ready'
            assert first.position_error == ServoStatus.UNKNOWN_ERROR
        # goals with NaN / absurd values are aborted with a reason the client reads
        for kw, text in (({'position_tolerance': math.nan}, 'position_tolerance'),
                         ({'angle_tolerance': -1.0}, 'angle_tolerance'),
                         ({'max_iterations': 4294967295}, 'max_iterations'),
                         ({'desired': [1e30, 0.0, 0.45, 0.8, 1.0]}, 'working volume')):
            desired = kw.pop('desired', S_STAR)
            client, handle = _send(peer, _goal(desired, **kw), timeout=60.0, client=client)
            res = peer.wait_future(handle.get_result_async(), 20.0, 'the refusal')
            assert res.status == 6  # GoalStatus.STATUS_ABORTED
            assert res.result.message.startswith('goal refused') and text in \
                res.result.message, res.result.message
        # teach refuses absurd features; what it stores carries stamps
        resp = peer.call(teach, TeachFeatures.Request(from_current=False, features=_features_msg(
            [1e30, 0.0, 0.45, 0.8, 1.0], rclpy.time.Time().to_msg())), 20.0)
        assert not resp.success and 'working volume' in resp.message
        resp = peer.call(teach, TeachFeatures.Request(from_current=False, features=_features_msg(
            S_STAR, rclpy.time.Time().to_msg())), 20.0)
        assert resp.success
        for stamp in (resp.features.header.stamp, resp.features.axis_stamp,
                      resp.features.seam_stamp):
            assert stamp.sec > 0
        rig = FakeRig(peer, S_0)
        msg = _features_msg(S_0, peer.node.get_clock().now().to_msg())
        msg.axis_stamp.sec, msg.axis_stamp.nanosec = 1234, 5
        msg.seam_stamp.sec, msg.seam_stamp.nanosec = 1234, 6
        rig.pub.publish(msg)
        resp = wait_until(lambda: (lambda r: r if r.success else None)(peer.call(
            teach, TeachFeatures.Request(from_current=True))), 10.0, what='teach from current')
        assert (resp.features.axis_stamp.sec, resp.features.axis_stamp.nanosec) == (1234, 5)
        assert (resp.features.seam_stamp.sec, resp.features.seam_stamp.nanosec) == (1234, 6)
        assert resp.features.header.stamp == msg.header.stamp
        # the first status after a goal carries a defined error, not NaN
        with TopicProbe(ServoStatus, 'servo/status', peer=peer) as status:
            client, handle = _send(peer, _goal(), timeout=60.0, client=client)
            accepted = status.wait_for(lambda m: m.message == 'goal accepted', 10.0)
            assert accepted.position_error == ServoStatus.UNKNOWN_ERROR
            assert accepted.angle_error == ServoStatus.UNKNOWN_ERROR
            peer.wait_future(handle.cancel_goal_async(), 10.0, 'the cancel response')
            peer.wait_future(handle.get_result_async(), 10.0, 'the canceled result')
        # a heartbeat while idle, once status_period is short
        setp = peer.node.create_client(SetParameters, 'servo_controller/set_parameters')
        req = SetParameters.Request(parameters=[ParameterMsg(
            name='status_period', value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                       double_value=0.2))])
        assert peer.call(setp, req, 20.0).results[0].successful
        with TopicProbe(ServoStatus, 'servo/status', peer=peer) as beats:
            # (a fourth beat may come before the probe is read)
            got = beats.wait_count(3, 10.0)
            assert len(got) >= 3 and all(m.state == ServoStatus.IDLE for m in got)
            assert len({(m.header.stamp.sec, m.header.stamp.nanosec) for m in got}) == len(got)
        assert node.stop() == 0


def test_state_values_and_defaults_match_the_messages_and_parameters():
    from slvs_servo.nodes.servo_controller import ServoController
    from slvs_servo.sequencer import ServoParams, ServoState
    for s in ServoState:
        assert getattr(ServoStatus, s.name) == s.value
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--disable-rosout-logs'])
    try:
        node = ServoController(context=ctx)
        try:
            defaults = ServoParams()
            names = [n for n in node.parameters.specs if hasattr(defaults, n)]
            assert len(names) == len(node.parameters.specs) == 24
            for name in names:
                assert node.get_parameter(name).value == getattr(defaults, name), name
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.process
def test_finished_goals_are_not_kept_for_ever(monkeypatch):
    """The soak grew ~37 KB per goal: rclpy kept every result for 900 s. Now RESULT_TIMEOUT."""
    import slvs_servo.nodes.servo_controller as sc
    monkeypatch.setattr(sc, 'RESULT_TIMEOUT', 1.0)
    p = RosPeer('servo_memory_peer', threads=3)
    node = sc.ServoController(context=p.context)
    p.executor.add_node(node)
    try:
        client = _LockedActionClient(p.node, ServoTo, 'servo/servo_to')
        assert client.wait_for_server(timeout_sec=20.0)
        for _ in range(40):      # refused at once: the cheapest full goal round trip
            handle = p.wait_future(client.send_goal_async(_goal(position_tolerance=math.nan)),
                                   20.0, 'acceptance')
            res = p.wait_future(handle.get_result_async(), 20.0, 'the result')
            assert 'position_tolerance' in res.result.message
        assert node._goal is None and not node._seq.busy
        wait_until(lambda: len(node._action._goal_handles) <= 3, 20.0,
                   what='the action server to drop expired goals')
        assert len(node._action._result_futures) <= 3
        assert not node._capture._pending_requests
    finally:
        p.executor.remove_node(node)
        node.destroy_node()
        p.close()


def test_the_wake_timer_is_parked_never_cancelled():
    """cancel() from one thread while another takes the timer raises out of spin (rclpy#1485)."""
    import slvs_servo.nodes.servo_controller as sc
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--disable-rosout-logs'])
    try:
        node = sc.ServoController(context=ctx)
        try:
            def no_cancel():
                raise AssertionError('the wake timer was cancelled')
            node._wake.cancel = no_cancel
            node._wake_at = node._now() + 10**9     # armed for a deadline that went away
            node._arm_wake()                         # idle: no deadline -> parked
            assert node._wake_at is None
            assert node._wake.timer_period_ns == sc._WAKE_PARKED_NS
            assert not node._wake.is_canceled()
            node._on_wake()
            assert node._wake.timer_period_ns == sc._WAKE_PARKED_NS
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
