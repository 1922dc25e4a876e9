# Variant (a): simulation, the servo's Twist goes straight to sim_camera, which integrates
# it into the camera pose (no robot, no EGM). sim/set_camera_pose places the camera.
/slvs/trigger_driver:
  ros__parameters:
    backend: sim
    timing.frame_timeout: 10.0           # the simulator's first frame ray-traces the scene
/slvs/sim_camera:
  ros__parameters:
    motion_source: twist
