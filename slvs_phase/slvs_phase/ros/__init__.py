"""The node layer's shared mechanics: parameters, message conversions, the entry helper.

`slvs_phase.ros` and the `*/nodes/*` modules are the only project modules that import
rclpy or message packages; every other module is a pure core (docs/MODULES.md).
"""
