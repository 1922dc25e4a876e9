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
    # The emulator's MoveL jumps and restarts the EGM session in the same cycle, unseen by
    # egm_bridge, which would pull the robot back to its old reference. So sessions end
    # when the robot rests (tight bounds for cond_time, as EGMRunPose's \CondTime) and
    # restart restart_delay later; the emulated RAPID program (SimRapidController) starts
    # each MoveL while the session is stopped, and the bridge anchors the new session at
    # the new point. The bounds are tight so that no moving step ever ends a session.
    cond_time: 0.3
    restart_delay: 0.05
    convergence_linear: 1.0e-7           # m
    convergence_angular: 1.0e-6          # rad
    auto_restart: true
