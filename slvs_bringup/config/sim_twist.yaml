# Variant (a): simulation, the servo's Twist goes straight to sim_camera, which integrates
# it into the camera pose (no robot, no EGM). sim/set_camera_pose places the camera.
/slvs/trigger_driver:
  ros__parameters:
    backend: sim
/slvs/sim_camera:
  ros__parameters:
    motion_source: twist
