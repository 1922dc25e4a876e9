"""Integration, variant (a): every node in its own process, Twist straight to sim_camera.

One path point converges; killing the feature extractor mid-servo stops the camera and the
servo action aborts with a reason. A 640 x 512 camera keeps the captures quick; the world
is `pixel_area` (the ideal one with pixel-area integration at edges): at pixel centres
(0.57 mm a row at this size) the seam is a staircase with ~0.25 mm dead zones, and the
servo hunted across one of its steps for its 0.02 mm tolerance until its divergence stop
(slvs_sim/config/world_pixel_area.yaml).
"""

import threading
import time

from action_msgs.msg import GoalStatus
from geometry_msgs.msg import PoseStamped, Twist
import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from slvs_bringup.result_store import PointResultStore
from slvs_bringup.simrun import SimRun
from slvs_bringup.testing import TopicProbe, wait_until
from slvs_msgs.msg import ServoFeatures

CAPTURE_TIMEOUT = 20.0


@pytest.fixture
def twist_run(tmp_path):
    """A fresh graph per test (the kill test leaves it without a feature extractor)."""
    run = SimRun('sim_twist', tmp_path / 'twist', n_points=1, seed=3, camera_binning=4,
                 log=lambda *a, **k: None, world='pixel_area',
                 overrides={'servo_controller': {'capture_timeout': CAPTURE_TIMEOUT,
                                                 'max_lost_features': 1,
                                                 # no idle heartbeat: the bag test counts
                                                 'status_period': 0.0}})
    run.start()
    try:
        run.teach()
        yield run
    finally:
        codes = run.close()
        survivors = {n: c for n, c in codes.items() if n != 'feature_extractor'}
        assert all(c == 0 for c in survivors.values()), (codes,
                                                         run.supervisor.forced_stops)


RECORDED = {'features': 'slvs_msgs/msg/ServoFeatures', 'cmd_vel': 'geometry_msgs/msg/Twist',
            'servo/status': 'slvs_msgs/msg/ServoStatus',
            'sim/camera_pose': 'geometry_msgs/msg/PoseStamped',
            'phase/map': 'sensor_msgs/msg/Image'}


@pytest.mark.process
def test_one_path_point_converges(twist_run, tmp_path):
    """The point converges; a bag of the servo run reads back complete."""
    from rosbags.rosbag2 import Reader
    from slvs_bringup.recorder import BagRecorder
    from slvs_bringup.rosutil import GraphPeer
    from slvs_msgs.msg import ServoStatus
    store = PointResultStore(tmp_path / 'points', twist_run.path.fingerprint(), 1)
    bag = str(tmp_path / 'servo_bag')
    peer = GraphPeer('servo_run_recorder')
    rec_node = BagRecorder(peer.node, bag, dict(RECORDED), chunk_period=0.5)
    status = TopicProbe(ServoStatus, 'servo/status')
    try:
        wait_until(lambda: len(rec_node.counts) == len(RECORDED), 20.0)
        wait_until(lambda: status.sub.get_publisher_count() > 0, 20.0)
        # the recorder re-makes a subscription whose QoS its publishers refuse; the goal
        # must not run while it does (the bag then misses or reorders statuses)
        wait_until(lambda: rec_node.settled('/slvs/servo/status'), 20.0,
                   what='the recorder matching the servo status publisher')
        rec = twist_run.optimizer(store, out=lambda *a, **k: None).run_point(0)
        assert rec['converged'], rec['message']     # first: a failed point says why
        # the goal's last status, then stop recording
        status.wait_for(lambda m: m.state == ServoStatus.CONVERGED, 10.0)
        status.wait_for(lambda m: m.state == ServoStatus.IDLE and 'converged' in m.message,
                        10.0)
        # + 1: the recorder (transient local) also got the latched status it joined on
        wait_until(lambda: rec_node.counts['/slvs/servo/status'] >= len(status.messages) + 1,
                   30.0, what='the recorder to catch up with the status probe')
    finally:
        rec_node.close()
        peer.close()
        status.close()
    with Reader(bag) as r:
        conns = {c.topic: c for c in r.connections}
        assert set(conns) == {'/slvs/' + t for t in RECORDED}
        for t, ty in RECORDED.items():
            c = conns['/slvs/' + t]
            assert c.msgtype == ty and c.msgdef.data.strip() and c.digest.startswith('RIHS01_')
            assert c.msgcount > 0, t
        got = [bytes(d) for c, _, d in r.messages([conns['/slvs/servo/status']])]
    # every status message of the goal the probe saw, in order, is in the bag (compared as
    # plain data). The goal's window: from 'goal accepted' to the IDLE after it; before it
    # the two subscriptions differ on purpose: the status is latched (the recorder, transient
    # local, got the last one on joining; the probe is volatile).
    from slvs_bringup.graph import message_to_plain

    def goal_window(msgs):
        plain = [message_to_plain(m) for m in msgs]
        start = next(i for i, m in enumerate(plain) if m['message'] == 'goal accepted')
        end = next(i for i in range(start, len(plain)) if plain[i]['state'] == ServoStatus.IDLE)
        return plain[start:end + 1]
    assert goal_window([deserialize_message(d, ServoStatus) for d in got]) == \
        goal_window(status.messages)
    assert ServoStatus.CONVERGED in [deserialize_message(d, ServoStatus).state for d in got]
    assert rec['converged'], rec['message']
    assert store.done_indices() == [0]
    rows, summary = twist_run.evaluate(store.results())
    # the corrected torch is far better than the offline program (1 mm / 1 deg errors)
    assert rows[0]['olp_distance'] > 0.5e-3
    assert rows[0]['corrected_distance'] < 0.1 * rows[0]['olp_distance']
    assert rows[0]['corrected_angle'] < 0.1 * rows[0]['olp_angle']
    assert len(rec['trace']['error']) == rec['iterations']


@pytest.mark.process
def test_killing_the_feature_extractor_stops_the_robot_and_aborts_the_servo(twist_run):
    run = twist_run
    start = run.olp[0].copy()
    start[:3, 3] += [0.004, -0.003, 0.002]       # several iterations of work
    run.place(start)
    with TopicProbe(Twist, 'cmd_vel') as cmd, TopicProbe(PoseStamped, 'sim/camera_pose') as cam, \
            TopicProbe(ServoFeatures, 'features') as feats:
        out = []
        first_feedback = threading.Event()

        def servo():
            # the outcome or the exception: nothing escapes the thread into a later test
            try:
                out.append(run.servo.servo(on_feedback=lambda fb: first_feedback.set(),
                                           timeout=CAPTURE_TIMEOUT + 50.0))
            except Exception as exc:  # noqa: B902 - reported by the assertions below
                out.append(exc)
            first_feedback.set()
        th = threading.Thread(target=servo, daemon=True)
        th.start()
        assert first_feedback.wait(60.0) and not out, f'the servo never started: {out}'
        run.supervisor.children['feature_extractor'].proc.kill()
        t_kill = time.monotonic()
        th.join(CAPTURE_TIMEOUT + 60.0)
        assert not th.is_alive(), 'the servo goal did not end after the extractor died'
        assert not isinstance(out[0], Exception), f'the servo call failed: {out[0]!r}'
        result, _, status = out[0]
        t_end = time.monotonic()
        assert status == GoalStatus.STATUS_ABORTED
        assert not result.converged and result.message
        # stopped: the last command is zero, and after the last features the extractor sent
        # (a set in flight at the kill is valid and may start one more step) at most one
        # step starts, lasting one step (0.2 s) + the command timeout (0.1 s) + 0.1 s;
        # when it starts depends on the machine's load, not on the servo
        wait_until(lambda: cmd.messages and cmd.messages[-1] == Twist(), 5.0)
        last_features = max(feats.stamps, default=t_kill)
        bursts, moving = [], False        # [first, last] probe time of each non-zero run
        for m, t in zip(cmd.messages, cmd.stamps):
            if m == Twist():
                moving = False
            elif bursts and moving:
                bursts[-1][1] = t
            else:
                bursts.append([t, t])
                moving = True
        after = [(b0 - last_features, b1 - b0) for b0, b1 in bursts
                 if b1 > max(t_kill, last_features)]
        assert len(after) <= 1 and all(d <= 0.2 + 0.1 + 0.1 for _, d in after), \
            f'non-zero Twist runs after the last features (start s after them, length s): {after}'
        # the camera still from the command timeout (0.1 s) after the last non-zero Twist,
        # as stamped by this process; + 1 s for the sim_camera (another process) to have
        # received it and this process its poses on a loaded machine
        stop_by = max([t_kill, last_features] + [b[1] for b in bursts]) + 0.1 + 1.0
        cam.wait_for(lambda m: True, 5.0)
        poses = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                          for m, t in zip(cam.messages, cam.stamps) if stop_by < t < t_end])
        assert len(poses) > 5
        assert np.ptp(poses, axis=0).max() < 1e-7
    assert 'feature_extractor' in run.supervisor.poll()
