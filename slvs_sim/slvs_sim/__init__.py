"""SLVS simulator: rig and pipe model, fringe renderer, robot motion, EGM emulator.

Nodes: sim_camera, sim_egm_robot (slvs_sim.nodes).
"""
