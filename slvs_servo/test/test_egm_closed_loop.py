"""Closed loop through the EGM bridge against the direct Twist path (processes).

Both graphs start as the bringup starts them (slvs_bringup.bringup.node_specs +
Supervisor, one process per node):

- direct (variant sim_twist): servo_controller -> cmd_vel -> sim_camera;
- EGM (variant sim_egm): servo_controller -> cmd_vel -> egm_bridge <-UDP/EGM->
  sim_egm_robot -> sim/flange_pose -> sim_camera.

The same ServoTo goal (the paper's s*, from a start about 2-3 mm and 2 deg away: the size
of the offline-programming error the cell corrects) runs in both; each must converge, and
the EGM path must need about as many iterations (within 50 %: the steps are timed by wall
clock, which a loaded machine stretches) and end about as close as the direct one.
The figures are printed (pytest -s) for the report.
"""

import math
import os
import time

import numpy as np
import pytest
from slvs_bringup.rosutil import GraphPeer, wait_future
from slvs_bringup.testing import TopicProbe, wait_until

pytestmark = pytest.mark.process

S_STAR = [0.05, 0.0, 0.45, 0.8, 1.0]
S_0 = [0.052, 0.001, 0.453, 0.83, 0.97]
POSITION_TOLERANCE = 5e-5            # m
ANGLE_TOLERANCE = math.radians(0.05)
# gain x step_time = 0.3: the error shrinks by 0.7 per iteration (about 12 iterations here);
# generous feature ages and capture timeouts because a capture (render 20 frames, decode,
# extract) takes seconds on a loaded machine
SERVO = {'gain': 1.5, 'step_time': 0.2, 'feature_max_age': 60.0, 'capture_timeout': 60.0}


def _run_goal(variant, run_dir, timeout=240.0):
    from rclpy.action import ActionClient
    from slvs_bringup import bringup
    from slvs_bringup.supervisor import Supervisor
    from slvs_msgs.action import ServoTo
    from slvs_msgs.msg import EgmStatus, ServoFeatures
    from slvs_msgs.srv import Capture
    overrides = {'sim_camera': {'initial_pose_from': 'features', 'initial_features': S_0},
                 'servo_controller': SERVO}
    if variant == 'sim_egm':
        overrides['sim_egm_robot'] = {'initial_pose_from': 'features', 'initial_features': S_0}
    specs = bringup.node_specs(variant, overrides=overrides)
    sup = Supervisor(specs, run_dir, echo=False)
    sup.start()
    try:
        sup.wait_for_nodes(60.0)
        # GraphPeer: its spin thread tolerates the context shutting down under a loaded wait
        with GraphPeer('slvs_test_closed_loop', threads=2) as peer:
            truth = TopicProbe(ServoFeatures, 'sim/ground_truth', peer=peer)
            status = TopicProbe(EgmStatus, 'robot/egm_status', peer=peer)
            client = ActionClient(peer.node, ServoTo, 'servo/servo_to')
            assert client.wait_for_server(timeout_sec=30.0), 'no servo/servo_to'
            # the nodes are on the graph; wait until the links between them are matched too
            links = ['/slvs/projector/pattern', '/slvs/cmd_vel', '/slvs/fringe/frames',
                     '/slvs/phase/map', '/slvs/features']
            if variant == 'sim_egm':
                links.append('/slvs/sim/flange_pose')
            wait_until(lambda: all(peer.node.count_subscribers(t) >= 1 for t in links), 60.0,
                       what=f'subscribers on {links}')
            # and until the driver itself sees the camera and the pipeline has warmed up
            # (numba kernels compiled): one capture must come out as valid features
            features = TopicProbe(ServoFeatures, 'features', peer=peer)
            capture = peer.node.create_client(Capture, 'capture')

            assert capture.wait_for_service(timeout_sec=30.0), 'no capture service'

            def captured():
                res = wait_future(capture.call_async(Capture.Request(timeout=30.0)), 60.0)
                return res is not None and res.success
            wait_until(captured, 90.0, interval=0.5, what='a successful capture')
            features.wait_for(lambda m: m.valid, timeout=180.0,
                              what='valid features from the warm-up capture')
            goal = ServoTo.Goal(use_taught=False, position_tolerance=POSITION_TOLERANCE,
                                angle_tolerance=ANGLE_TOLERANCE, max_iterations=150)
            goal.desired = ServoFeatures(x_o=S_STAR[0], y_s=S_STAR[1], z_o=S_STAR[2],
                                         u=S_STAR[3], w=S_STAR[4], valid=True)
            t0 = time.monotonic()
            history = []

            def on_feedback(msg):
                e = np.asarray(msg.feedback.error)
                history.append((msg.feedback.iteration, np.max(np.abs(e[:3])) * 1e3))
            handle = wait_future(client.send_goal_async(goal, feedback_callback=on_feedback),
                                 20.0)
            assert handle is not None and handle.accepted, 'goal not accepted'
            # ask again now and then: on a loaded machine a result response can be lost
            # (service discovery race); the server keeps the result of a finished goal
            result = None
            deadline = time.monotonic() + timeout
            while result is None and time.monotonic() < deadline:
                result = wait_future(handle.get_result_async(), 20.0)
            assert result is not None, f'no servo result within {timeout} s'
            elapsed = time.monotonic() - t0
            gt = truth.wait_for(start=len(truth.messages), timeout=10.0,
                                what='ground truth after the goal')
            true_error = np.array([gt.x_o, gt.y_s, gt.z_o, gt.u, gt.w]) - S_STAR
            egm = status.wait_for(start=len(status.messages), timeout=5.0) \
                if variant == 'sim_egm' else None
            client.destroy()
    finally:
        codes = sup.shutdown()
    res = result.result
    scale = np.array([1e3, 1e3, 1e3, 1, 1])
    print(f'\n{variant}: converged={res.converged} iterations={res.iterations} ({elapsed:.1f} s)'
          f'\n  measured final error [mm, mm, mm, 1, 1] = '
          f'{np.round(np.asarray(res.final_error) * scale, 4)}; {res.message}'
          f'\n  true final error (sim/ground_truth)   = {np.round(true_error * scale, 4)}'
          f'\n  max position error per iteration, mm: '
          f'{" ".join(f"{i}:{e:.3f}" for i, e in history)}'
          f'\n  exit codes {codes}', flush=True)
    if egm is not None:
        print(f'  egm_status: received {egm.packets_received} lost {egm.packets_lost} '
              f'foreign {egm.packets_foreign} malformed {egm.packets_malformed} '
              f'latency {egm.latency * 1e3:.2f} ms cycle {egm.cycle_time * 1e3:.2f} ms '
              f'clipped {egm.clipped}', flush=True)
    return res, true_error, codes


def test_servo_through_egm_converges_like_the_direct_twist_path(tmp_path):
    results = {}
    for variant in ('sim_twist', 'sim_egm'):
        results[variant] = _run_goal(variant, os.fspath(tmp_path / variant))
    (direct, direct_true, _), (egm, egm_true, codes) = results['sim_twist'], results['sim_egm']
    assert direct.converged, direct.message
    assert egm.converged, egm.message
    assert np.max(np.abs(np.asarray(egm.final_error)[:3])) <= POSITION_TOLERANCE
    # the step length is step_time of wall time on both paths, so a loaded machine (late
    # timers) changes the iteration count by a few either way (seen: 8 to 12 for both)
    assert abs(egm.iterations - direct.iterations) <= max(4, 0.5 * direct.iterations)
    # both end about as close to the truth (the noise of the features sets the floor)
    assert np.max(np.abs(egm_true[:3])) <= max(2 * np.max(np.abs(direct_true[:3])), 1e-4)
    assert codes['egm_bridge'] == 0 and codes['sim_egm_robot'] == 0, codes
