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
    status_rate: 100.0                   # Hz: the path optimizer watches for a stopped session
/slvs/sim_egm_robot:
  ros__parameters:
    bridge_address: 127.0.0.1
    local_address: 127.0.0.1
    cycle: 0.004
    # As SLVS_PathOpt.mod (EGMRunPose \NoWaitCond \CondTime:=1000): a session never ends
    # on convergence; the emulated RAPID program ends it with EGMStop (sim/egm_stop) when
    # the PC reports the servo done, then MoveL's to the next point, after which the next
    # session starts. auto_restart stands for the RAPID loop retrying after an error.
    cond_time: 0.0
    restart_delay: 0.05
    auto_restart: true
