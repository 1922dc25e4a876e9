"""The phase_decoder node (placeholder until its issue lands): starts, spins, exits cleanly."""

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class PhaseDecoder(Node):
    """phase_decoder: see the package README for its topics and parameters."""

    def __init__(self, **kwargs):
        super().__init__('phase_decoder', namespace='slvs', **kwargs)


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = PhaseDecoder()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
