"""The compute PC's client of test_two_pcs.py: one ServoTo goal, its twists and outcome.

Run inside the compute namespace: waits until one capture through the link succeeds,
prints 'accepted <t>' when the goal is accepted and 'moving <t>' at the first non-zero
twist (wall clock s), then one JSON line: converged, iterations, message, final error and every
cmd_vel twist the servo published ([t, |v|, |w|]) and every map the decoder published.
"""

import json
import sys
import threading
import time

import rclpy
from rclpy.action import ActionClient
from rclpy.executors import MultiThreadedExecutor
from slvs_bringup.rosutil import spin_until_shutdown


def main():
    desired = [float(v) for v in sys.argv[1].split(',')]
    timeout = float(sys.argv[2])
    from geometry_msgs.msg import Twist
    from sensor_msgs.msg import Image
    from slvs_msgs.action import ServoTo
    from slvs_msgs.srv import Capture
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('two_pcs_client', namespace='slvs', context=context)
    ex = MultiThreadedExecutor(context=context)
    ex.add_node(node)
    spinner = threading.Thread(target=spin_until_shutdown, args=(ex, context), daemon=True)
    spinner.start()
    twists, maps = [], []

    def on_twist(m):
        v = (m.linear.x ** 2 + m.linear.y ** 2 + m.linear.z ** 2) ** 0.5
        w = (m.angular.x ** 2 + m.angular.y ** 2 + m.angular.z ** 2) ** 0.5
        if (v > 0 or w > 0) and not any(t[1] > 0 or t[2] > 0 for t in twists):
            print(f'moving {time.time():.6f}', flush=True)
        twists.append([time.time(), v, w])
    node.create_subscription(Twist, 'cmd_vel', on_twist, 50)
    node.create_subscription(Image, 'phase/map', lambda m: maps.append(
        [time.time(), m.header.stamp.sec + m.header.stamp.nanosec * 1e-9]), 5)
    client = ActionClient(node, ServoTo, 'servo/servo_to')
    out = {'error': None}
    try:
        if not client.wait_for_server(timeout_sec=60.0):
            raise RuntimeError('servo/servo_to not available within 60 s')
        # the whole graph, both PCs, discovered: who listens where
        need = {'/slvs/projector/pattern': 'sub', '/slvs/fringe/frames': 'sub',
                '/slvs/phase/map': 'sub', '/slvs/camera/camera_info': 'pub',
                '/slvs/cmd_vel': 'sub'}
        deadline = time.monotonic() + 60.0
        missing = list(need)
        while missing and time.monotonic() < deadline:
            missing = [t for t, k in need.items()
                       if (node.count_subscribers(t) if k == 'sub' else node.count_publishers(t))
                       < 1]
            time.sleep(0.1)          # polling the graph: rclpy has no graph-change event here
        if missing:
            raise RuntimeError(f'graph not complete after 60 s: nobody on {missing}')
        # ready end to end: one capture through the link succeeds. The graph above is what
        # this client has discovered; trigger_driver may match sim_camera's pattern
        # subscription later than that and refuses a capture at once until it has, so
        # tries go on until one succeeds (bounded by a deadline, not a count of tries).
        cap = node.create_client(Capture, 'capture')
        if not cap.wait_for_service(timeout_sec=30.0):
            raise RuntimeError('capture service not available within 30 s')
        deadline = time.monotonic() + 60.0
        while True:
            ev = threading.Event()
            cf = cap.call_async(Capture.Request(timeout=10.0))
            cf.add_done_callback(lambda _: ev.set())
            if ev.wait(20.0) and cf.result().success:
                break
            if time.monotonic() > deadline:
                raise RuntimeError('no capture succeeded within 60 s: '
                                   f'{cf.result().message if cf.done() else "no answer"}')
            time.sleep(0.2)          # pacing between refused tries
        goal = ServoTo.Goal()
        goal.use_taught = False
        goal.desired.x_o, goal.desired.y_s, goal.desired.z_o, goal.desired.u, \
            goal.desired.w = desired
        goal.desired.valid = True
        done = threading.Event()
        fut = client.send_goal_async(goal)
        fut.add_done_callback(lambda _: done.set())
        if not done.wait(30.0) or not fut.result().accepted:
            raise RuntimeError('goal not accepted')
        print(f'accepted {time.time():.6f}', flush=True)
        res_done = threading.Event()
        rfut = fut.result().get_result_async()
        rfut.add_done_callback(lambda _: res_done.set())
        if not res_done.wait(timeout):
            raise RuntimeError(f'no result within {timeout} s')
        r = rfut.result().result
        out.update(converged=bool(r.converged), iterations=int(r.iterations),
                   message=r.message, final_error=list(r.final_error))
    except Exception as exc:         # reported to the test, which fails with it
        out['error'] = repr(exc)
    out['twists'] = twists
    out['maps'] = maps
    print(json.dumps(out), flush=True)
    ex.shutdown(timeout_sec=2.0)
    spinner.join(10.0)
    node.destroy_node()
    rclpy.try_shutdown(context=context)


if __name__ == '__main__':
    main()
