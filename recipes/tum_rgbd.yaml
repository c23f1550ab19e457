# TUM RGB-D benchmark sequences (fr1/*): a folder with rgb.txt, depth.txt and groundtruth.txt.
# TUM folders carry no intrinsics, so the camera is set here. Values: the calibrated Freiburg 1
# colour camera of the TUM RGB-D site ("File Formats" -> "Intrinsic Camera Calibration").
# Freiburg 2: fx 520.9 fy 521.0 cx 325.1 cy 249.7 (d 0.2312 -0.7849 -0.0033 -0.0001 0.9172);
# Freiburg 3: fx 535.4 fy 539.2 cx 320.1 cy 247.6 (no distortion: images come undistorted).
# Use `--set camera.fx=...` or a copy of this file for those.
description: TUM RGB-D fr1 folders (rgb.txt/depth.txt, depth 1/5000 m, ground truth), Freiburg 1 intrinsics
camera:
  fx: 517.3              # Freiburg 1 colour camera focal length x, px
  fy: 516.5              # focal length y, px
  cx: 318.6              # principal point x, px
  cy: 255.3              # principal point y, px
  dist: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]   # k1 k2 p1 p2 k3 of Freiburg 1 (OpenCV order)
reader:
  format: tum            # rgb.txt + depth.txt + groundtruth.txt
  depth_scale: 0.0002    # TUM depth PNGs: 5000 units per metre
  tum_max_dt: 0.02       # association window of TUM's associate.py (the default, stated for clarity)
track:
  depth_max_m: 4.0       # Kinect v1 depth beyond 4 m is too noisy for PnP
fuse:
  depth_max: 3.5         # Kinect v1: keep the fused surface to well-measured range
evaluate:
  max_dt: 0.02           # TUM's evaluate_ate.py association window
