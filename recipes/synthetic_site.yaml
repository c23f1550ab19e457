# The synthetic dark construction site of `lowlight-mapper synth` / `lowlight-mapper demo`:
# a RealSense-layout .bag (640x480, D435-like depth noise) with site.groundtruth.tum and
# site.gt_mesh.ply beside it, so the run ends with ATE and mesh F-score.
description: synthetic dark site (.bag + ground truth beside it); the demo's recipe
reader:
  format: bag            # lowlight-mapper synth writes RealSense bags
refine:
  # about half the VO keyframes in the bundle adjustment: one is kept where the tracks it shares with the last kept
  # one moved 50 px, the others are posed as non-keyframes are (re-anchored to the kept ones around them;
  # trajectory.tum still has every frame, sparse/ about half the images). On the demo, five track seeds: refine
  # about -40 % wall / -45 % CPU, ATE median 0.609 cm (0.562-0.701) against 0.603 (0.530-0.722) with every keyframe,
  # F@2cm median 0.9367 against 0.9368 (docs/notes/refine.md, session 10). The built-in default keeps them all
  # (`--set refine.ba_keyframes=all`): on the real kitchens this saves little and costs 0.3-3 % ATE.
  ba_keyframes: parallax
  loop_query_stride: 2   # half the keyframes: query every 2nd of them for revisits (the default 4 is for all of them)
fuse:
  depth_max: 4.0         # the renderer's D435 range (the default, stated: the F-score depends on it)
evaluate:
  mesh_samples: 100000   # points per mesh for accuracy / completeness: half the default, keeps the demo quick
