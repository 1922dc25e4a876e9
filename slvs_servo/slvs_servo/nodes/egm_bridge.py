"""The egm_bridge node (placeholder until its issue lands): starts, spins, exits cleanly."""

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class EgmBridge(Node):
    """egm_bridge: see the package README for its topics and parameters."""

    def __init__(self, **kwargs):
        super().__init__('egm_bridge', namespace='slvs', **kwargs)


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = EgmBridge()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
