# Variant (b): simulation through the EGM bridge and the ABB controller emulator:
# servo_controller -> cmd_vel -> egm_bridge <-UDP/EGM-> sim_egm_robot -> sim/flange_pose
# -> sim_camera (motion_source flange_pose). sim/move_flange emulates RAPID's MoveL.
# The UDP port is chosen free at start-up by the bringup (egm_bridge.port =
# sim_egm_robot.bridge_port) unless set here.
/slvs/trigger_driver:
  ros__parameters:
    backend: sim
    timing.frame_timeout: 10.0           # the simulator's first frame ray-traces the scene
/slvs/sim_camera:
  ros__parameters:
    motion_source: flange_pose
/slvs/egm_bridge:
  ros__parameters:
    bind_address: 127.0.0.1
    controller_address: 127.0.0.1
    command_timeout: 0.1
/slvs/sim_egm_robot:
  ros__parameters:
    bridge_address: 127.0.0.1
    local_address: 127.0.0.1
    cycle: 0.004
    # MoveL between points takes time (v250, as on the robot): the EGM session is stopped
    # while it runs, so egm_bridge sees the next session start and re-anchors its
    # reference at the new point. (A jump MoveL restarts the session in the same cycle,
    # unseen by the bridge, which then drives the robot back to its old reference.)
    cond_time: 0.0
    move_linear_speed: 0.25              # m/s
    move_angular_speed: 1.0              # rad/s
    auto_restart: true
