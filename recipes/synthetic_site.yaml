# The synthetic dark construction site of `lowlight-mapper synth` / `lowlight-mapper demo`:
# a RealSense-layout .bag (640x480, D435-like depth noise) with site.groundtruth.tum and
# site.gt_mesh.ply beside it, so the run ends with ATE and mesh F-score.
description: synthetic dark site (.bag + ground truth beside it); the demo's recipe
reader:
  format: bag            # lowlight-mapper synth writes RealSense bags
fuse:
  depth_max: 4.0         # the renderer's D435 range (the default, stated: the F-score depends on it)
evaluate:
  mesh_samples: 100000   # points per mesh for accuracy / completeness: half the default, keeps the demo quick
