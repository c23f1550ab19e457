"""TSDF fusion of real Kinect depth (7-Scenes redkitchen) with its poses: the mesh must explain the depth."""

from __future__ import annotations

import json

import numpy as np

from lowlight_mapper.fuse.config import FuseConfig
from lowlight_mapper.fuse.stage import fuse_stage


def test_redkitchen_mesh_reprojects_onto_depth(shared_data, tmp_path):
    from tests.conftest import need_data

    import open3d as o3d

    from lowlight_mapper.fuse.scene import render_rgbd
    from lowlight_mapper.io.open import open_sequence

    rk = need_data(shared_data, "redkitchen_0000_0499")
    seq = open_sequence(rk)
    idx = np.arange(0, 80, 2)
    traj = seq.groundtruth.subset(idx)
    res = fuse_stage(FuseConfig(), seq, traj, None, tmp_path)
    assert res["frames_integrated"] == len(idx)
    assert res["lost_blocks"] == 0
    st = json.loads((tmp_path / "stats.json").read_text())
    assert st["color_sources"] == {"recording": len(idx)}
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert 3.0 < res["area_m2"] < 60.0
    # ray-cast the fused mesh from a frame in the middle: it must agree with that frame's depth
    k = 40
    f = seq[k]
    d_mesh, _ = render_rgbd(mesh, seq.groundtruth.world_from_cam[k], f.intrinsics)
    both = (d_mesh > 0) & (f.depth_m > 0.3) & (f.depth_m < 3.5)
    assert both.mean() > 0.5  # the mesh covers most of the view
    err = np.abs(d_mesh[both] - f.depth_m[both])
    assert np.median(err) < 0.015  # Kinect v1 noise and KinectFusion poses: ~1 cm
    assert np.mean(err < 0.05) > 0.9
