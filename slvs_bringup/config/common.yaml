# Parameters shared by every SLVS graph (ROS 2 params-file format; namespace /slvs).
# Variant files (sim_twist.yaml, sim_egm.yaml, real.yaml) and user files given with
# --params-file override these, later files winning.
/slvs/trigger_driver:
  ros__parameters:
    mode: on_demand
    pattern.frequencies: 3               # patterns.default_pattern_set(): orders hold at 8 DN
    pattern.steps: [6, 6, 8]
    pattern.fringes: [4.0, 24.0]
/slvs/servo_controller:
  ros__parameters:
    # step mode as in the paper, but lambda * step_time = 0.9 (the paper: 0.5 * 0.2 = 0.1):
    # from ~1 mm / 1 deg a path point converges in 3 moves and 4 captures instead of ~45
    # (bench/bench_path.py: 0.8 needed 4 moves; the first move of a point falls short)
    mode: step
    interaction: mean
    gain: 4.5
    step_time: 0.2
    settle_time: 0.15                    # the EGM emulator settles in ~0.15 s (gain 20 /s)
    # m: the robot's pose repeatability (ISO 9283, 0.02 mm for the cell's arm and the
    # realistic world's): a step cannot place the camera closer, so a tighter stop only
    # waits for a lucky capture (the paper: |e_x| < 0.01 mm; with the sub-pixel seam the
    # realistic demo then took 9-29+ iterations a point)
    position_tolerance: 2.0e-5
    angle_tolerance: 0.00017453292519943 # rad (0.01 deg)
    max_iterations: 200
    feature_max_age: 10.0                # s; a capture + decode + extraction takes seconds in simulation
    max_linear_speed: 0.02
    max_angular_speed: 0.15              # rad/s (8.6 deg/s; egm_bridge limits at 10 deg/s)
    max_linear_acceleration: 0.5
    max_angular_acceleration: 2.0
