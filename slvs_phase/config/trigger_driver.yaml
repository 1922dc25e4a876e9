# trigger_driver parameters, generated from slvs_phase.nodes.trigger_driver.PARAMETER_CLASSES
# (python slvs_bringup/test/test_architecture_params.py --update).
# ros2 run slvs_phase trigger_driver --ros-args --params-file this
/**:
  ros__parameters:
    backend: 'sim'  # camera/projector backend; one of sim, files, genicam; read-only
    projector: 'none'  # projector with the genicam backend; one of none, window, lightcrafter; read-only
    mode: 'on_demand'  # on_demand (capture service) or free_running; one of on_demand, free_running; read-only
    free_running.period: 0.0  # free running: shortest time between sequence starts [s]; 0 .. 3600 s
    frame_id: 'camera_optical_frame'  # frame_id of the fringe frames
    projector_frame_id: 'projector_optical_frame'  # frame_id of the pattern requests (sim)
    pattern.frequencies: 3  # frequency groups: 2 (dual) or 3 (triple); 2 .. 3
    pattern.steps: [6, 6, 8]  # phase steps per group (one value for all groups, or one per group); <= 1000
    pattern.fringes: [4.0, 24.0]  # fringes across the projector width of each non-unit group (frequencies - 1 values); 1 .. 10000
    pattern.width: 912  # projector width [px]; 1 .. 16384 px
    pattern.height: 1140  # projector height [px]; 1 .. 16384 px
    calibration.steps: 10  # calibration captures: phase steps of every group of the column and row sets; 3 .. 100
    calibration.fringes: 16.0  # calibration captures: fringes across the projector width in the column set's high-frequency group; 1 .. 10000
    calibration.rows_fringes: 0.0  # calibration captures: fringes across the projector height in the row set; 0: calibration.fringes; 0 .. 10000
    timing.settle: 0.0  # delay between showing a pattern and triggering [s]; 0 .. 10 s
    timing.frame_timeout: 2.0  # longest wait for one frame [s]; 0.001 .. 60 s
    timing.max_retries: 2  # extra attempts per frame; 0 .. 100
    timing.match_timeout: 5.0  # sim: longest wait for sim_camera to subscribe to projector/pattern before a capture fails [s]; 0 .. 600 s
    timing.sequence_timeout: 0.0  # default deadline of a sequence; 0: none [s]; 0 .. 3600 s
    camera.width: 0  # required frame width; 0: any [px]; 0 .. 65535 px
    camera.height: 0  # required frame height; 0: any [px]; 0 .. 65535 px
    files.path: ''  # recording folder (manifest.yaml); read-only
    files.loop: true  # replay the recording again after its last sequence; read-only
    files.stamps: 'recorded'  # stamps of the replayed frames; one of recorded, now; read-only
    genicam.cti: ''  # GenTL producer .cti; empty: GENICAM_GENTL64_PATH; read-only
    genicam.device: ''  # serial, id, user name or model; empty: first; read-only
    genicam.pixel_format: 'Mono8'  # PixelFormat; one of Mono8, Mono10, Mono12, Mono16; read-only
    genicam.trigger_mode: 'off'  # trigger mode; one of off, software, hardware; read-only
    genicam.trigger_source: 'Line0'  # hardware trigger input; read-only
    genicam.trigger_selector: 'FrameStart'  # TriggerSelector; read-only
    genicam.trigger_activation: 'RisingEdge'  # TriggerActivation; read-only
    genicam.trigger_delay: 0.0  # TriggerDelay; 0: leave [s]; 0 .. 10 s; read-only
    genicam.exposure_time: 0.0  # ExposureTime; 0: leave [s]; 0 .. 10 s; read-only
    genicam.features: ['']  # further GenICam features, 'Name=value'; read-only
    genicam.skip_frames: 0  # frames dropped after each trigger when streaming; 0 .. 100; read-only
    genicam.timestamps: 'aligned'  # 'aligned' (device clock on host epoch) or 'camera' (raw device clock); one of aligned, camera; read-only
    window.display: 1  # SDL display index of the projector; 0 .. 16; read-only
    window.fullscreen: true  # full-screen window (must match the pattern size); read-only
    window.video_driver: ''  # SDL video driver; '' default, 'dummy' headless; read-only
    lightcrafter.mode: 'video'  # 'video' or 'pattern' (hardware trigger out); one of video, pattern; read-only
    lightcrafter.exposure: 0.016666666666666666  # pattern-mode exposure [s]; 0.0001 .. 1 s; read-only
    exposure.control: false  # set the next exposure from the saturation and modulation of the last capture
    exposure.initial: 0.008  # first exposure of the control, and the centre of the HDR bracket (unused when control is off and hdr_exposures is 1: the camera keeps its own) [s]; 1e-06 .. 10 s
    exposure.min: 0.0001  # shortest exposure the control sets [s]; 1e-06 .. 10 s
    exposure.max: 0.1  # longest exposure the control sets [s]; 1e-06 .. 10 s
    exposure.target_modulation: 60.0  # wanted 90th percentile of the lit pixels' modulation B' of the finest group [DN]; 1 .. 65535 DN
    exposure.max_saturated: 0.02  # largest tolerated fraction of lit pixels saturated in some frame; 0 .. 0.99
    exposure.max_step: 4.0  # largest exposure factor per capture; 1.01 .. 100
    exposure.hdr_exposures: 1  # sequences per capture at a bracket of exposures (1: no HDR); one of 1, 2, 3
    exposure.hdr_ratio: 4.0  # factor between neighbouring exposures of the HDR bracket; 1.01 .. 100
    exposure.saturation_dn: 0  # a pixel at or above this in some frame is saturated; 0: the frame full scale [DN]; 0 .. 65535 DN
