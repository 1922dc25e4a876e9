# Parameters shared by every SLVS graph (ROS 2 params-file format; namespace /slvs).
# Variant files (sim_twist.yaml, sim_egm.yaml, real.yaml) and user files given with
# --params-file override these, later files winning.
/slvs/trigger_driver:
  ros__parameters:
    mode: on_demand
    pattern.frequencies: 2
    pattern.steps: [10]
    pattern.fringes: [16.0]
/slvs/servo_controller:
  ros__parameters:
    mode: step
    interaction: mean
    gain: 0.5
    step_time: 0.2
    settle_time: 0.05
    position_tolerance: 1.0e-5           # m (the paper: |e_x| < 0.01 mm)
    angle_tolerance: 0.00017453292519943 # rad (0.01 deg)
    max_iterations: 200
    max_linear_speed: 0.02
    max_angular_speed: 0.0872664626      # 5 deg/s
