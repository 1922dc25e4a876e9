"""Helpers shared by the simulator's nodes: pose messages, parameter declaration and ranges.

The pose maths is slvs_phase.geometry's; `pose_from_vector` is imported here so that the
nodes can take it from one place with the message helpers.
"""

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from slvs_phase.geometry import matrix_to_quaternion, pose_from_vector


def pose_from_msg(pose, what):
    """A 4 x 4 pose from a geometry_msgs/Pose; ValueError if malformed."""
    p, o = pose.position, pose.orientation
    return pose_from_vector([p.x, p.y, p.z, o.x, o.y, o.z, o.w], what)


def pose_to_msg(T, msg):
    """Fill a geometry_msgs/Pose from a 4 x 4 pose; returns it."""
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    q = matrix_to_quaternion(T[:3, :3])
    o = msg.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


def float_range(lo, hi):
    """A ParameterDescriptor floating_point_range [lo, hi]."""
    return [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]


class ParameterHelpers:
    """Mixin for rclpy Nodes: declare a parameter with its descriptor, read its value."""

    def _declare(self, name, default, description, read_only=False, **ranges):
        self.declare_parameter(name, default, ParameterDescriptor(
            description=description, read_only=read_only, **ranges))

    def _p(self, name):
        return self.get_parameter(name).value
