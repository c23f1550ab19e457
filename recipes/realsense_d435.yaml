# Intel RealSense D435 / D435i recordings (.bag from realsense-viewer or rs-record), the robots'
# usual camera. Every field not listed keeps its default (see `lowlight-mapper recipes realsense_d435`).
description: RealSense D435 .bag (colour + depth aligned to colour), site mapping defaults
reader:
  format: bag            # the file is a RealSense ROS1 bag (auto would find this too)
camera: {}               # intrinsics and depth scale come from the bag itself
track:
  depth_max_m: 4.0       # D435 depth error grows with the square of range (~2% at 2 m): track on nearer depth only
fuse:
  site_frame: true       # fit the floor slab, z up, so plans and two visits line up
  decimate_triangles: 300000   # also write mesh_decimated.ply, a light copy for site tablets
