# trigger_driver parameters (ros2 run slvs_phase trigger_driver --ros-args --params-file this).
# SI units: seconds, pixels where named. Read-only parameters take effect at start-up only.
/**:
  ros__parameters:
    backend: sim                 # sim | files | genicam
    projector: none              # with genicam: none | window | lightcrafter
    mode: on_demand              # on_demand (service 'capture') | free_running
    free_running:
      period: 0.0                # shortest time between sequence starts, s
    frame_id: camera_optical_frame
    projector_frame_id: projector_optical_frame
    pattern:                     # slvs_phase.patterns.dual_frequency / triple_frequency
      frequencies: 2             # 2: unit + high; 3: unit + medium + high
      steps: [10]                # phase steps: one for all groups, or one per group
      fringes: [16.0]            # fringes across the width of each non-unit group
      width: 912                 # projector px (LightCrafter 4500)
      height: 1140
    timing:
      settle: 0.0                # display -> trigger delay, s
      frame_timeout: 2.0         # per frame, s
      max_retries: 2             # extra attempts per frame, then the sequence aborts
      sequence_timeout: 0.0      # default deadline of a sequence, s (0: none)
    camera:
      width: 0                   # required frame size, px (0: any, constant per sequence)
      height: 0
    files:
      path: ''                   # recording folder with manifest.yaml
      loop: true
      stamps: recorded           # recorded | now
    genicam:
      cti: ''                    # GenTL producer; '' = GENICAM_GENTL64_PATH
      device: ''                 # serial / id / user name / model; '' = first
      pixel_format: Mono8        # Mono8 | Mono10 | Mono12 | Mono16
      trigger_mode: 'off'        # off | software | hardware
      trigger_source: Line0
      trigger_selector: FrameStart
      trigger_activation: RisingEdge
      trigger_delay: 0.0         # s (0: leave)
      exposure_time: 0.0         # s (0: leave)
      features: ['']             # further 'Name=value' GenICam settings
      skip_frames: 0             # frames dropped after each trigger when streaming
      timestamps: aligned        # aligned | camera
    window:
      display: 1                 # SDL display index of the projector
      fullscreen: true
      video_driver: ''           # '' = SDL default; dummy = headless
    lightcrafter:
      mode: video                # video | pattern (hardware trigger via TRIG_OUT_1)
      exposure: 0.016666         # pattern-mode exposure, s
