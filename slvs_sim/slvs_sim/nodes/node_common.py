"""Helpers shared by the simulator's nodes: poses, parameter declaration and ranges."""

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from scipy.spatial.transform import Rotation


def pose_from_vector(values, what):
    """A 4 x 4 pose from [x, y, z, qx, qy, qz, qw] (m); ValueError if malformed."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.shape != (7,) or not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) < 1e-9:
        raise ValueError(f'{what} must be 7 finite numbers [x, y, z, qx, qy, qz, qw] (m, '
                         f'non-zero quaternion), got {list(values)!r}')
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(v[3:] / np.linalg.norm(v[3:])).as_matrix()
    T[:3, 3] = v[:3]
    return T


def pose_from_msg(pose, what):
    """A 4 x 4 pose from a geometry_msgs/Pose; ValueError if malformed."""
    p, o = pose.position, pose.orientation
    return pose_from_vector([p.x, p.y, p.z, o.x, o.y, o.z, o.w], what)


def pose_to_msg(T, msg):
    """Fill a geometry_msgs/Pose from a 4 x 4 pose; returns it."""
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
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
