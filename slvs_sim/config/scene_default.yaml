# Default pipe scene: two 102 mm pipes, 2 mm I-groove, pipe frame = world (seam centre at the origin,
# axis along world z). Lengths in m; roughness is the RMS radial deviation (0: smooth).
radius: 0.051
gap: 0.002
length: 0.5
roughness: 0.0
roughness_length: 0.002
roughness_seed: 0
w_T_pipe:
  translation: [0.0, 0.0, 0.0]
  rotation: [0.0, 0.0, 0.0, 1.0]
