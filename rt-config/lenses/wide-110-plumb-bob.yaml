# A wide-angle lens on the paper's OV3660 sensor (2048 x 1536), as ROS camera_info: barrel
# distortion (k1 = -0.3); the capture's central 1536 x 1536 crop spans 110 degrees undistorted,
# as the default pinhole's working image does. Made up for the lens scenarios and the
# calibration test (rt-config/scenarios/lens-*.toml), not measured on a real lens.
image_width: 2048
image_height: 1536
camera_name: wide-110-plumb-bob
camera_matrix:
  rows: 3
  cols: 3
  data: [800.5, 0.0, 1023.25, 0.0, 801.0, 767.75, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.3, 0.08, 0.0005, -0.0003, -0.006]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [800.5, 0.0, 1023.25, 0.0, 0.0, 801.0, 767.75, 0.0, 0.0, 0.0, 1.0, 0.0]
