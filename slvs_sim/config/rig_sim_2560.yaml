# Simulation rig: GO-5000M-USB with a 16 mm lens at full resolution (2560 x 2048), LightCrafter
# 4500 projector (912 x 1140), parallel axes, camera point (X, Y, Z) = (X + 0.1 m, Y, Z) in the
# projector frame. Poses: {translation: [x, y, z] m, rotation: [qx, qy, qz, qw]}.
camera:
  image_width: 2560
  image_height: 2048
  camera_name: go5000m_16mm
  camera_matrix:
    rows: 3
    cols: 3
    data: [3200.0, 0.0, 1279.5, 0.0, 3200.0, 1023.5, 0.0, 0.0, 1.0]
  distortion_model: plumb_bob
  distortion_coefficients:
    rows: 1
    cols: 5
    data: [0.0, 0.0, 0.0, 0.0, 0.0]
  rectification_matrix:
    rows: 3
    cols: 3
    data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
  projection_matrix:
    rows: 3
    cols: 4
    data: [3200.0, 0.0, 1279.5, 0.0, 0.0, 3200.0, 1023.5, 0.0, 0.0, 0.0, 1.0, 0.0]
projector:
  image_width: 912
  image_height: 1140
  camera_name: lightcrafter4500
  camera_matrix:
    rows: 3
    cols: 3
    data: [1000.0, 0.0, 233.0, 0.0, 2000.0, 569.5, 0.0, 0.0, 1.0]
  distortion_model: plumb_bob
  distortion_coefficients:
    rows: 1
    cols: 5
    data: [0.0, 0.0, 0.0, 0.0, 0.0]
  rectification_matrix:
    rows: 3
    cols: 3
    data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
  projection_matrix:
    rows: 3
    cols: 4
    data: [1000.0, 0.0, 233.0, 0.0, 0.0, 2000.0, 569.5, 0.0, 0.0, 0.0, 1.0, 0.0]
p_T_c:
  translation: [0.1, 0.0, 0.0]
  rotation: [0.0, 0.0, 0.0, 1.0]
e_T_c:
  translation: [-0.05, 0.0, 0.0]
  rotation: [0.0, 0.0, 0.0, 1.0]
e_T_t:
  translation: [0.0, 0.0, 0.45]
  rotation: [0.0, 0.0, 0.0, 1.0]
camera_frame: camera_optical_frame
projector_frame: projector_optical_frame
