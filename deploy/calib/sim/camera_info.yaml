image_width: 406
image_height: 310
camera_name: sim
camera_matrix:
  rows: 3
  cols: 3
  data: [444.5, 0, 202.5, 0, 444.5, 154.5, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0, 0, 0, 0, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [444.5, 0, 202.5, 0, 0, 444.5, 154.5, 0, 0, 0, 1, 0]
