image_width: 812
image_height: 620
camera_name: sim
camera_matrix:
  rows: 3
  cols: 3
  data: [889, 0, 405.5, 0, 889, 309.5, 0, 0, 1]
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
  data: [889, 0, 405.5, 0, 0, 889, 309.5, 0, 0, 0, 1, 0]
