# Variant (c): the real cell. GenICam camera (JAI GO-5000M-USB), LightCrafter 4500 in
# pattern mode (its TRIG_OUT_1 triggers the camera), ABB controller over EGM.
# Set the controller's address (UdpUc device) and the calibration files for your cell.
/slvs/trigger_driver:
  ros__parameters:
    backend: genicam
    projector: lightcrafter
    lightcrafter.mode: pattern
    genicam.pixel_format: Mono8
    genicam.trigger_mode: hardware
    genicam.trigger_source: Line0
/slvs/egm_bridge:
  ros__parameters:
    bind_address: 192.168.125.100      # the PC on the controller network (not 0.0.0.0)
    port: 6511
    controller_address: 192.168.125.1
    rig_calibration: ''                  # your rig calibration YAML (hand-eye e_T_c, torch e_T_t)
    tool_from_rig: true                  # EGM runs with \Tool:=tSlvsTorch (docs/rapid/SLVS_PathOpt.mod)
    command_timeout: 0.1
