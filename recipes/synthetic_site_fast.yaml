# The demo's synthetic dark site (as synthetic_site.yaml, copied: recipes do not inherit) with about half the
# VO keyframes in the refine stage's bundle adjustment: refine CPU about -60 % on the demo for ATE within the
# track seeds' spread (docs/notes/refine.md, session 7). The keyframes left out are posed as non-keyframes are
# (re-anchored to the kept ones around them); trajectory.tum still has every frame, sparse/ about half the images.
description: synthetic dark site, faster refinement (about half the keyframes bundle-adjusted)
reader:
  format: bag            # lowlight-mapper synth writes RealSense bags
refine:
  ba_keyframes: parallax # bundle-adjust a keyframe where the shared tracks moved 50 px since the last kept one
  loop_query_stride: 2   # half the keyframes: query every 2nd of them for revisits (the default 4 is for all of them;
                         # with 4 here the demo's five-seed median ATE was 0.67 cm instead of 0.61)
fuse:
  depth_max: 4.0         # the renderer's D435 range (the default, stated: the F-score depends on it)
evaluate:
  mesh_samples: 100000   # points per mesh for accuracy / completeness: half the default, keeps the demo quick
