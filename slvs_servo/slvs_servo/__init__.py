"""SLVS servo: interaction matrix and IBVS control law, EGM link.

Nodes: servo_controller, egm_bridge (slvs_servo.nodes).
"""
