"""The servo_controller node (placeholder until its issue lands): starts, spins, exits cleanly."""

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class ServoController(Node):
    """servo_controller: see the package README for its topics and parameters."""

    def __init__(self, **kwargs):
        super().__init__('servo_controller', namespace='slvs', **kwargs)


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = ServoController()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
