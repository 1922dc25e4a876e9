# The realistic world: the effects of a real cell (issue 13), each a knob with its neutral
# value in brackets. Lengths m, angles rad, DN on the 8-bit scale. slvs_sim/README.md lists
# what each does and bench/bench_realism.py what each costs in feature accuracy.
name: realistic
scene:
  # pipe ovality (D_max - D_min) / D of each pipe and the major-axis angles [0]
  ovality: 0.006
  ovality_angle: 0.4
  ovality_angle_b: 1.9
  # the two pipes misaligned: high-low at the seam and kink between the axes [0]
  high_low: 0.0003
  high_low_angle: 2.2
  kink: 0.0052              # 0.3 deg
  kink_angle: 0.7
  # gap 2 mm (the run's) +- 0.5 mm around the circumference [0]
  gap_variation: 0.0005
  gap_angle: 1.0
  # three tack welds bridging the gap, 120 deg apart, 6 mm long, 1 mm high [0]
  tacks: 3
  tack_angle: 1.2
  tack_length: 0.006
  tack_height: 0.001
  tack_overlap: 0.001
  # mill scale / rust: log-albedo RMS 0.25 over 15 mm; two marking-ink spots [0, 0]
  albedo_variation: 0.25
  albedo_length: 0.015
  albedo_seed: 3
  ink_marks: 2
  ink_albedo: 0.4
  ink_width: 0.004
radiometry:
  # exposure set so that no pose of the paper saturates (diffuse and highlight) at x 1: the
  # brightest, u = w = 0, saturates from x 1.15 [projector_dn 160]
  projector_dn: 120.0
  ambient_dn: 15.0
  # steel: GGX lobe, alpha 0.3 (mill finish), Fresnel F0 0.56 (iron) [specular_weight 0]
  specular_weight: 0.35
  specular_roughness: 0.3
  fresnel_f0: 0.56
  # inverse-square fall-off from the projector, projector_dn holds at 0.45 m [0: off]
  reference_distance: 0.45
  # ambient light rippling at 2 x 50 Hz, 20 %, frames at 60 Hz, 8 ms exposure [depth 0]
  flicker_depth: 0.2
  mains_hz: 50.0
  flicker_phase: 0.0
  frame_rate: 60.0
  exposure_time: 0.008
  # LightCrafter gamma 2.2 compensated by an 8-bit inverse LUT [gamma 1, no compensation]
  gamma: 2.2
  gamma_compensation: true
  compensation_bits: 8
noise:
  read_noise_dn: 2.0
  electrons_per_dn: 40.0
optics:
  # 16 mm lens at f/8 (2 mm pupil) focused at 0.45 m [aperture 0: pinhole]
  aperture_m: 0.002
  focus_distance_m: 0.45
  focal_length_m: 0.016
  # pixel-area integration at edges: 4 x 4 sub-pixel rays [1: pixel centres]
  supersampling: 4
robot:
  # ISO 9283 pose repeatability 0.02 mm; pose-dependent absolute error 0.4 mm RMS,
  # 0.01 deg; EGM tracking lag 30 ms (the emulator's) [all 0 but the lag]
  repeatability: 0.00002
  repeatability_time: 1.0
  absolute_error: 0.0004
  absolute_angle_error: 0.00017
  absolute_error_length: 0.5
  egm_lag: 0.03
  seed: 5
