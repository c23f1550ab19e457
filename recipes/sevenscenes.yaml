# Microsoft 7-Scenes frame folders (frame-NNNNNN.color.png/jpg, .depth.png in mm, .pose.txt),
# e.g. ../shared/data/redkitchen_0000_0499. camera-intrinsics.txt there is the DEPTH camera's
# (fx = fy = 585); colour and depth were never registered by the authors. The usual colour
# model is fx = fy = 525, cx = 320, cy = 240, about 2.5 cm along +x from the depth camera;
# registering depth into colour with it lowers KLT + PnP error by about a quarter there.
description: 7-Scenes folders (Kinect v1), colour 525 px, depth 585 px registered into colour
camera:
  fx: 525.0              # colour camera focal length, px (not the 585 of camera-intrinsics.txt)
  fy: 525.0              # colour focal length y, px
  cx: 320.0              # colour principal point x, px (image centre)
  cy: 240.0              # colour principal point y, px
  depth_fx: 585.0        # depth camera focal length, px (camera-intrinsics.txt)
  depth_fy: 585.0        # depth focal length y, px
  depth_cx: 320.0        # depth principal point x, px
  depth_cy: 240.0        # depth principal point y, px
  depth_to_color_x_m: 0.025   # baseline depth -> colour camera along +x
reader:
  format: 7scenes        # frame-NNNNNN.{color,depth,pose} folders
  register_depth: true   # reproject depth into the colour camera (the default, stated: it matters here)
  depth_scale: 0.001     # depth PNGs in millimetres
track:
  depth_max_m: 4.0       # Kinect v1 depth beyond 4 m is too noisy for PnP
fuse:
  depth_max: 3.5         # Kinect v1: keep the fused surface to well-measured range
evaluate:
  align: sim3            # poses are KinectFusion's (depth camera, scale ~1.1 off): judge after Sim(3)
