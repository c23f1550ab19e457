# EuRoC MAV (ASL layout: mav0/cam0, sensor.yaml, state_groundtruth_estimate0) as a monocular
# recording: grey 752x480 at 20 Hz with radial-tangential distortion. No depth: no TSDF mesh;
# the outputs are the trajectory and the sparse COLMAP model.
description: EuRoC MAV monocular (cam0, undistorted), trajectory + sparse model, Sim(3) evaluation
reader:
  format: euroc          # mav0/cam0 + sensor.yaml + state_groundtruth_estimate0
  euroc_camera: cam0     # left camera (the default, stated: cam1 is the other choice)
  undistort: true        # undistort with sensor.yaml's radial-tangential coefficients before tracking
track:
  mode: mono             # no depth: five-point / two-view start, scale arbitrary
  max_corners: 300       # monocular needs more tracks for a stable essential matrix and triangulation
fuse:
  enabled: false         # no depth to fuse
export:
  mesh_formats: []       # nothing to export but trajectory, sparse model and point cloud
evaluate:
  align: sim3            # monocular scale is arbitrary: align with scale (ATE after Sim(3))
