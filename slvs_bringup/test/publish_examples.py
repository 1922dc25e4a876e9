"""Publish `graph.example_message` of every slvs_msgs type, each on /slvs_test/<Type>, at 10 Hz.

Run as a separate process by the foundation tests; stops on SIGINT with exit code 0.
"""

import sys

import rclpy
from rclpy.executors import ExternalShutdownException

from slvs_bringup import graph


def main():
    rclpy.init(args=sys.argv)
    node = rclpy.create_node('slvs_example_publisher')
    pubs = [(node.create_publisher(t, f'/slvs_test/{t.__name__}', 10), graph.example_message(t))
            for t in graph.interface_types('slvs_msgs')]
    node.create_timer(0.1, lambda: [p.publish(m) for p, m in pubs])
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
