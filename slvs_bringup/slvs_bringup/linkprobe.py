"""Image transfer probe between two processes (or PCs): per-frame time and loss.

`python -m slvs_bringup.linkprobe sub --count N --topic T` waits for a publisher, then
prints one JSON line {"received", "latency_ms": [...], "bytes"} after N frames or its
timeout; `... pub --size 1280x1024 --count N --period 0.05` publishes N mono8 frames
(reliable, keep last 64: a whole fringe sequence, as trigger_driver sends them) stamped
with the wall clock once a subscriber matched. Both PCs must share a clock for the
latency (one machine here; PTP or chrony in a cell).
"""

import argparse
import json
import sys
import time

import numpy as np


def _qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=64,
                      reliability=ReliabilityPolicy.RELIABLE)


def _node(name):
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, namespace='slvs', context=context,
                             start_parameter_services=False)
    return context, node


def publish(size, count, period, topic, wait):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image
    w, h = (int(v) for v in size.split('x'))
    context, node = _node('linkprobe_pub')
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    pub = node.create_publisher(Image, topic, _qos())
    deadline = time.monotonic() + wait
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    if pub.get_subscription_count() < 1:
        print(json.dumps({'error': f'no subscriber on {topic} within {wait} s'}))
        return 1
    data = np.random.default_rng(0).integers(0, 256, w * h, dtype=np.uint8).tobytes()
    msg = Image(height=h, width=w, encoding='mono8', step=w, data=data)
    msg.header.frame_id = 'camera_optical_frame'
    for k in range(count):
        t = time.time()
        msg.header.stamp.sec, msg.header.stamp.nanosec = int(t), int((t % 1.0) * 1e9)
        pub.publish(msg)
        ex.spin_once(timeout_sec=period)
    # give the reliable writer time to deliver its last fragments (bounded)
    end = time.monotonic() + 5.0
    while time.monotonic() < end and pub.get_subscription_count() > 0:
        ex.spin_once(timeout_sec=0.1)
    node.destroy_node()
    rclpy.try_shutdown(context=context)
    print(json.dumps({'sent': count, 'bytes': len(data)}))
    return 0


def subscribe(count, topic, timeout):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image
    context, node = _node('linkprobe_sub')
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    lat, size = [], [0]

    def on(m):
        lat.append((time.time() - (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)) * 1e3)
        size[0] = len(m.data)
    node.create_subscription(Image, topic, on, _qos())
    print(json.dumps({'ready': True}), flush=True)
    deadline = time.monotonic() + timeout
    while len(lat) < count and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.1)
    node.destroy_node()
    rclpy.try_shutdown(context=context)
    print(json.dumps({'received': len(lat), 'latency_ms': lat, 'bytes': size[0]}))
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog='python -m slvs_bringup.linkprobe', description=__doc__)
    sub = ap.add_subparsers(dest='cmd', required=True)
    p = sub.add_parser('pub')
    p.add_argument('--size', default='1280x1024')
    p.add_argument('--count', type=int, default=20)
    p.add_argument('--period', type=float, default=0.05)
    p.add_argument('--topic', default='linkprobe/image')
    p.add_argument('--wait', type=float, default=30.0)
    s = sub.add_parser('sub')
    s.add_argument('--count', type=int, default=20)
    s.add_argument('--topic', default='linkprobe/image')
    s.add_argument('--timeout', type=float, default=60.0)
    a = ap.parse_args(argv)
    if a.cmd == 'pub':
        return publish(a.size, a.count, a.period, a.topic, a.wait)
    return subscribe(a.count, a.topic, a.timeout)


if __name__ == '__main__':
    sys.exit(main())
