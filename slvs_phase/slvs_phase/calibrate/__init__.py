"""Calibration procedures: rig (camera, projector, p_T_c) and hand-eye (e_T_c).

Pure modules (no rclpy): board, phase, checks, rig, hand_eye, capture, workflow.
"""
