"""Progress monitoring: compare two fused visits of a room whose wall moved by 10 cm."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lowlight_mapper.evaluate.compare import compare_meshes, diverging_colors, signed_distance_to_mesh
from lowlight_mapper.fuse.clean import read_mesh
from lowlight_mapper.fuse.config import FuseConfig
from lowlight_mapper.fuse.scene import ArraySequence, default_intrinsics, orbit_poses, room_mesh
from lowlight_mapper.fuse.stage import fuse_stage
from lowlight_mapper.geometry import Trajectory, make_pose, so3_exp

ROOM_X = 4.0


@pytest.fixture(scope="module")
def visits(tmp_path_factory):
    """Fused meshes of visit 1 (B) and visit 2 (A: wall x = 4 m moved out to 4.1 m)."""
    d = tmp_path_factory.mktemp("visits")
    poses = orbit_poses(40)
    for name, moved in (("b", 0.0), ("a", 0.1)):
        seq = ArraySequence(room_mesh(moved_wall_m=moved), poses, default_intrinsics(0.5))
        fuse_stage(FuseConfig(), seq, Trajectory(seq.timestamps, poses), None, d / name)
    return d


def test_signed_distance_sign_and_value():
    import open3d as o3d

    # a plane z = 0 with normal +z; points above are positive, below negative
    plane = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]),
                                      o3d.utility.Vector3iVector([[0, 1, 2], [1, 3, 2]]))
    sd, q = signed_distance_to_mesh(np.array([[0.3, 0.3, 0.2], [0.5, 0.4, -0.05]]), plane)
    assert sd == pytest.approx([0.2, -0.05], abs=1e-6)
    assert np.allclose(q[:, 2], 0, atol=1e-6)
    c = diverging_colors(np.array([-1.0, 0.0, 1.0, np.nan]), 1.0)
    assert c[0, 2] > c[0, 0] and np.allclose(c[1], 1) and c[2, 0] > c[2, 2] and np.allclose(c[3], 0.55)


def test_compare_finds_moved_wall(visits):
    a = read_mesh(visits / "a" / "mesh.ply")
    b = read_mesh(visits / "b" / "mesh.ply")
    s, sd, _ = compare_meshes(a, b, threshold=0.05)
    top = s["regions"][0]
    # the moved wall: one region at x ~ 4.1 m, ~10 cm behind B's wall (moved away from the cameras)
    assert top["centroid"][0] == pytest.approx(ROOM_X + 0.1, abs=0.03)
    assert top["mean_signed_m"] == pytest.approx(-0.10, abs=0.015)
    assert top["kind"].startswith("removed")
    assert s["removed_m2"] > 1.5 and s["added_m2"] < 0.1
    # nothing else moved
    assert sum(r["area_m2"] for r in s["regions"][1:]) < 0.1 * top["area_m2"]
    # the wall region in A is what B sees as uncovered (B's old wall position)
    assert s["b_not_in_a_m2"] == pytest.approx(s["removed_m2"], rel=0.3)
    wall = np.asarray(a.vertices)[:, 0] > ROOM_X + 0.05
    assert np.nanmedian(sd[wall]) == pytest.approx(-0.10, abs=0.01)


def test_compare_with_icp_undoes_misregistration_not_the_change(visits):
    a = read_mesh(visits / "a" / "mesh.ply")
    b = read_mesh(visits / "b" / "mesh.ply")
    T = make_pose(so3_exp([0, 0, np.radians(2.0)]), [0.04, -0.03, 0.02])  # second visit misregistered
    a.transform(T)
    s_no, _, _ = compare_meshes(read_mesh(visits / "a" / "mesh.ply").transform(T), b, threshold=0.05)
    s, _, T_icp = compare_meshes(a, b, threshold=0.05, icp=True)
    # the robust ICP recovers the misregistration (T_icp ~ T^-1) and leaves the wall as the change
    assert np.allclose(T_icp @ T, np.eye(4), atol=0.01)
    assert s["regions"][0]["mean_signed_m"] == pytest.approx(-0.10, abs=0.015)
    assert s["unchanged_m2"] > s_no["unchanged_m2"]


def test_cli_compare_writes_outputs(visits, tmp_path, capsys):
    from lowlight_mapper.cli import main
    from lowlight_mapper.export.mesh import glb_attributes

    out = tmp_path / "cmp"
    rc = main(["compare", str(visits / "a" / "mesh.ply"), str(visits / "b" / "mesh.ply"), "--out", str(out),
               "--threshold", "0.05"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "removed" in text and "changed regions" in text
    for f in ("heatmap.ply", "heatmap.glb", "histogram.png", "summary.json", "summary.txt", "signed_distance.npy"):
        assert (out / f).is_file(), f
    assert all("COLOR_0" in p for p in glb_attributes(out / "heatmap.glb"))
    s = json.loads((out / "summary.json").read_text())
    assert s["removed_m2"] > 1.5
    sd = np.load(out / "signed_distance.npy", allow_pickle=False)
    import open3d as o3d

    heat = o3d.io.read_triangle_mesh(str(out / "heatmap.ply"))
    assert len(sd) == len(heat.vertices)
    col = np.asarray(heat.vertex_colors)
    moved = sd < -0.05
    assert col[moved, 2].mean() > col[moved, 0].mean() + 0.3  # behind = blue
    import cv2

    assert cv2.imread(str(out / "histogram.png")).shape[0] > 100
    assert main(["compare", str(tmp_path / "nope.ply"), str(visits / "b" / "mesh.ply"), "--out", str(out)]) == 1
