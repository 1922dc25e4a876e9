"""Closed loop through the EGM bridge against the direct Twist path (processes).

Both graphs start as the bringup starts them (slvs_bringup.bringup.node_specs +
Supervisor, one process per node):

- direct (variant sim_twist): servo_controller -> cmd_vel -> sim_camera;
- EGM (variant sim_egm): servo_controller -> cmd_vel -> egm_bridge <-UDP/EGM->
  sim_egm_robot -> sim/flange_pose -> sim_camera.

The same ServoTo goal (the paper's s*, from a start about 2-3 mm and 2 deg away: the size
of the offline-programming error the cell corrects) runs in both; each must converge, and
the EGM path must need about as many iterations and end about as close as the direct one.
The figures are printed (pytest -s) for the report.
"""

import math
import os
import time

import numpy as np
import pytest
from slvs_bringup.testing import RosPeer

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
    from slvs_msgs.msg import ServoFeatures
    overrides = {'sim_camera': {'initial_pose_from': 'features', 'initial_features': S_0},
                 'servo_controller': SERVO}
    if variant == 'sim_egm':
        overrides['sim_egm_robot'] = {'initial_pose_from': 'features', 'initial_features': S_0}
    specs = bringup.node_specs(variant, overrides=overrides)
    sup = Supervisor(specs, run_dir, echo=False)
    sup.start()
    try:
        sup.wait_for_nodes(60.0)
        with RosPeer('slvs_test_closed_loop') as peer:
            client = ActionClient(peer.node, ServoTo, 'servo/servo_to')
            assert client.wait_for_server(timeout_sec=30.0), 'no servo/servo_to'
            goal = ServoTo.Goal(use_taught=False, position_tolerance=POSITION_TOLERANCE,
                                angle_tolerance=ANGLE_TOLERANCE, max_iterations=150)
            goal.desired = ServoFeatures(x_o=S_STAR[0], y_s=S_STAR[1], z_o=S_STAR[2],
                                         u=S_STAR[3], w=S_STAR[4], valid=True)
            t0 = time.monotonic()
            handle = peer.wait_future(client.send_goal_async(goal), 20.0, 'goal acceptance')
            assert handle.accepted
            result = peer.wait_future(handle.get_result_async(), timeout, 'the servo result')
            elapsed = time.monotonic() - t0
            client.destroy()
    finally:
        codes = sup.shutdown()
    res = result.result
    print(f'\n{variant}: converged={res.converged} iterations={res.iterations} final error '
          f'[mm, mm, mm, 1, 1]={np.round(np.asarray(res.final_error) * [1e3, 1e3, 1e3, 1, 1], 5)}'
          f' ({elapsed:.1f} s) {res.message}; exit codes {codes}', flush=True)
    return res, elapsed, codes


def test_servo_through_egm_converges_like_the_direct_twist_path(tmp_path):
    results = {}
    for variant in ('sim_twist', 'sim_egm'):
        res, elapsed, codes = _run_goal(variant, os.fspath(tmp_path / variant))
        results[variant] = (res, np.asarray(res.final_error), codes)
    direct, egm = results['sim_twist'], results['sim_egm']
    assert direct[0].converged, direct[0].message
    assert egm[0].converged, egm[0].message
    assert np.max(np.abs(egm[1][:3])) <= POSITION_TOLERANCE
    assert abs(egm[0].iterations - direct[0].iterations) <= max(3, 0.2 * direct[0].iterations)
    assert egm[2]['egm_bridge'] == 0 and egm[2]['sim_egm_robot'] == 0, egm[2]
