"""Export stage: PLY/OBJ/GLB with vertex colours, clouds, COLMAP model copy, trajectory, plan view."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lowlight_mapper.export.config import ExportConfig
from lowlight_mapper.export.mesh import glb_attributes, gltf_from_up
from lowlight_mapper.export.plan import render_plan
from lowlight_mapper.export.stage import export_stage
from lowlight_mapper.fuse.config import FuseConfig
from lowlight_mapper.fuse.scene import ArraySequence, default_intrinsics, orbit_poses, room_mesh
from lowlight_mapper.fuse.stage import fuse_stage
from lowlight_mapper.geometry import Trajectory


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    import open3d as o3d

    d = tmp_path_factory.mktemp("run")
    poses = orbit_poses(24)
    seq = ArraySequence(room_mesh(), poses, default_intrinsics(0.5))
    traj = Trajectory(seq.timestamps, poses)
    fuse_stage(FuseConfig(site_frame=True, decimate_triangles=5000), seq, traj, None, d / "40_fuse")
    ref = d / "30_refine"
    (ref / "sparse").mkdir(parents=True)
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        (ref / "sparse" / f).write_bytes(b"\x00\x01" + f.encode())
    traj.write_tum(ref / "trajectory.tum")
    pts = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((100, 3))))
    o3d.io.write_point_cloud(str(ref / "sparse.ply"), pts)
    return d


def test_export_stage_writes_everything(run_dir):
    import trimesh

    out = run_dir / "50_export"
    res = export_stage(ExportConfig(), run_dir / "40_fuse", run_dir / "30_refine", out)
    for f in ("mesh.ply", "mesh.obj", "mesh.glb", "mesh_decimated.glb", "pointcloud.ply", "sparse.ply",
              "trajectory.tum", "plan.png", "export.json", "sparse/cameras.bin", "sparse/points3D.bin"):
        assert (out / f).is_file(), f
    assert res["frame"] == "site" and res["glb_has_color"] is True
    assert all("COLOR_0" in a for a in glb_attributes(out / "mesh.glb"))
    ply = trimesh.load(out / "mesh.ply", process=False)
    obj = trimesh.load(out / "mesh.obj", process=False)
    glb = trimesh.load(out / "mesh.glb", force="mesh", process=False)
    assert len(ply.vertices) == len(obj.vertices) == len(glb.vertices)
    assert np.array_equal(ply.visual.vertex_colors, obj.visual.vertex_colors)
    assert np.array_equal(ply.visual.vertex_colors, glb.visual.vertex_colors)
    assert ply.visual.vertex_colors[:, :3].std() > 10  # real colours, not a constant
    # GLB is +Y up: the site's z (height) became glTF's y
    assert np.allclose(glb.vertices[:, 1], ply.vertices[:, 2], atol=1e-5)
    # the trajectory follows the mesh into the site frame: cameras 1.3 m above the floor
    t = Trajectory.read_tum(out / "trajectory.tum")
    assert np.allclose(t.positions_xyz[:, 2], 1.3, atol=0.02)
    assert (out / "sparse" / "images.bin").read_bytes() == b"\x00\x01images.bin"
    assert not list(out.glob(".*tmp*"))


def test_plan_view_scale_and_content(run_dir):
    import cv2

    out = run_dir / "50_export"
    if not (out / "plan.png").is_file():
        export_stage(ExportConfig(), run_dir / "40_fuse", run_dir / "30_refine", out)
    info = json.loads((out / "export.json").read_text())
    img = cv2.imread(str(out / "plan.png"))
    assert img.shape[:2] == (info["plan_height_px"], info["plan_width_px"])
    import trimesh

    v = trimesh.load(out / "mesh.ply", process=False).vertices
    ext = v[:, :2].max(0) - v[:, :2].min(0)
    # the mesh part of the image is extent x 100 px/m (+ margins, + legend and scale-bar panel)
    assert info["plan_px_per_m"] == 100.0
    assert ext[0] * 100 < img.shape[1] < ext[0] * 100 + 200
    assert ext[1] * 100 < img.shape[0] < ext[1] * 100 + 120


def test_render_plan_rasterises_top_surface():
    """A 2 m x 1 m floor with a 0.5 m box on it, 50 px/m: box pixels are coloured by its height."""
    import open3d as o3d

    floor = o3d.geometry.TriangleMesh.create_box(2.0, 1.0, 0.01)
    box = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.5)
    box.translate((1.2, 0.3, 0.0))
    m = floor + box
    img = render_plan(np.asarray(m.vertices), np.asarray(m.triangles), px_per_m=50.0, cut_height_m=None)
    # plan area: 10 px margin; x = 1.4 m -> col 10 + 70, y = 0.5 m -> row 10 + 25 (y up)
    box_px = img[10 + 25, 10 + 70].astype(int)
    floor_px = img[10 + 25, 10 + 30].astype(int)
    assert np.abs(box_px - floor_px).sum() > 60  # different heights, different colours
    assert (img[10 + 5, 10 + 5] != 255).any()  # floor drawn
    # a big-triangle design mesh rasterises too (two triangles of a 2 m x 1 m quad)
    quad = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector([[0, 0, 0], [2, 0, 0], [0, 1, 0], [2, 1, 0]]),
                                     o3d.utility.Vector3iVector([[0, 1, 2], [1, 3, 2]]))
    q = render_plan(np.asarray(quad.vertices), np.asarray(quad.triangles), px_per_m=50.0, cut_height_m=None)
    assert (q[12:58, 12:108] != 255).any(axis=2).mean() > 0.99


def test_gltf_from_up_maps_up_to_y():
    for up in ([0, 0, 1.0], [0, -1.0, 0], [0.3, 0.2, 0.9]):
        u = np.asarray(up) / np.linalg.norm(up)
        T = gltf_from_up(u)
        assert np.allclose(T[:3, :3] @ u, [0, 1, 0])
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_cli_export_run_dir(run_dir, capsys):
    from lowlight_mapper.cli import main

    assert main(["export", str(run_dir), "--formats", "glb", "--out", str(run_dir / "exp2")]) == 0
    assert "COLOR_0): yes" in capsys.readouterr().out
    assert (run_dir / "exp2" / "mesh.glb").is_file() and not (run_dir / "exp2" / "mesh.obj").exists()
    assert main(["export", str(run_dir / "30_refine"), "--out", str(run_dir / "x")]) == 1  # no mesh.ply
    assert main(["export", str(run_dir), "--formats", "fbx", "--out", str(run_dir / "y")]) == 1
