"""TSDF fusion against an analytic scene with a known surface (ray-cast depth from known poses)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lowlight_mapper.errors import StageError
from lowlight_mapper.fuse.config import FuseConfig
from lowlight_mapper.fuse.scene import ArraySequence, default_intrinsics, orbit_poses, room_mesh
from lowlight_mapper.fuse.stage import fuse_stage, match_poses
from lowlight_mapper.fuse.tsdf import TSDFVolume, filter_depth
from lowlight_mapper.geometry import Trajectory, make_pose, so3_exp

N_FRAMES = 40


@pytest.fixture(scope="module")
def room():
    return room_mesh()


@pytest.fixture(scope="module")
def room_seq(room):
    return ArraySequence(room, orbit_poses(N_FRAMES), default_intrinsics(0.5))


@pytest.fixture(scope="module")
def fused(room_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("fuse")
    res = fuse_stage(FuseConfig(), room_seq, Trajectory(room_seq.timestamps, room_seq.poses), None, out)
    return out, res


def test_filter_depth_drops_flying_pixels_keeps_slanted_plane():
    h, w = 60, 80
    # a plane slanting from 1 m to 3 m across the image: steady slope, no pixel may go
    d = np.tile(np.linspace(1.0, 3.0, w, dtype=np.float32), (h, 1))
    assert np.count_nonzero(filter_depth(d, 0.15, 4.0, 0.1)) == h * w
    # a depth edge: foreground box at 1 m on a wall at 3 m, with mixed pixels between
    e = np.full((h, w), 3.0, np.float32)
    e[20:40, 20:40] = 1.0
    e[20:40, 40] = 2.0  # flying pixels on the edge
    out = filter_depth(e, 0.15, 4.0, 0.1)
    assert np.all(out[20:40, 40] == 0)
    assert np.all(out[25:35, 25:35] == 1.0)  # inside the box untouched
    assert np.all(out[:10, :] == 3.0)  # wall away from the edge untouched
    # range limits and invalid values
    r = np.array([[0.05, 0.5, 5.0, np.nan]], np.float32)
    assert filter_depth(r, 0.15, 4.0, 0.0).tolist() == [[0.0, 0.5, 0.0, 0.0]]


def test_fused_mesh_lies_on_true_surface(fused, room):
    import open3d as o3d
    import open3d.core as o3c

    out, res = fused
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert res["triangles"] == len(mesh.triangles) > 20000
    assert mesh.has_vertex_colors() and mesh.has_vertex_normals()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(room))
    d = scene.compute_distance(o3c.Tensor(np.asarray(mesh.vertices, np.float32))).numpy()
    voxel = 0.02
    assert np.median(d) < 0.1 * voxel
    assert np.percentile(d, 99) < 0.5 * voxel
    assert d.max() < 1.5 * voxel
    assert res["lost_blocks"] == 0


def test_fused_colour_matches_pattern(fused):
    """Vertex colours follow the colour pattern of the ray-cast frames (colour is integrated)."""
    import open3d as o3d

    out, _ = fused
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    v = np.asarray(mesh.vertices)
    c = np.asarray(mesh.vertex_colors)
    expect = 0.5 + 0.5 * np.stack([np.sin(3 * v[:, 0]), np.sin(3 * v[:, 1] + 1), np.sin(3 * v[:, 2] + 2)], 1)
    assert np.median(np.abs(c - expect)) < 0.03


def test_fscore_against_gt(fused, room, room_seq):
    from lowlight_mapper.evaluate.mesh import evaluate_mesh
    import open3d as o3d

    out, _ = fused
    gt = out / "gt.ply"
    o3d.io.write_triangle_mesh(str(gt), room)
    r = evaluate_mesh(out / "mesh.ply", gt, threshold=0.02, samples=60000, crop="observed",
                      trajectory=Trajectory(room_seq.timestamps, room_seq.poses), intrinsics=room_seq.intrinsics)
    assert r["precision"] > 0.99
    assert r["accuracy_m"] < 0.005
    assert r["recall"] > 0.6  # GT seen by one camera only is below the weight threshold (3)
    assert r["fscore"] > 0.75


def test_stats_and_files(fused):
    out, res = fused
    st = json.loads((out / "stats.json").read_text())
    for k in ("frames_integrated", "blocks", "voxels", "triangles", "integrate_ms_per_frame", "peak_rss_mib"):
        assert k in st
    assert st["frames_integrated"] == N_FRAMES
    assert st["voxels"] == st["blocks"] * FuseConfig().block_resolution ** 3
    assert st["points"] > 10000
    assert (out / "pointcloud.ply").is_file()
    assert not list(out.glob(".*tmp*"))  # no half-written files left


def test_hashmap_grows_without_losing_blocks(room_seq):
    """Start from a 16-block map: it must grow, and the result must equal a generously sized map."""
    small = TSDFVolume(block_count=16)
    big = TSDFVolume(block_count=4000)
    for i in range(0, N_FRAMES, 4):
        f = room_seq[i]
        small.integrate(f.depth_m, f.intrinsics.K, room_seq.poses[i], f.color_u8)
        big.integrate(f.depth_m, f.intrinsics.K, room_seq.poses[i], f.color_u8)
    assert small.capacity > 16 and small.grown > 0
    assert small.lost_blocks == 0
    assert small.blocks == big.blocks
    assert len(small.extract_mesh(1.0).triangles) == len(big.extract_mesh(1.0).triangles)


def test_only_frames_with_poses_and_colour_from_enhanced(room_seq, tmp_path):
    from lowlight_mapper.io.framestore import FrameStore

    # poses for every 2nd frame only, one of them at a timestamp that matches no frame
    idx = np.arange(0, 20, 2)
    ts = room_seq.timestamps[idx].copy()
    ts[-1] += 0.51  # 0.01 s from the nearest frame (30 Hz), beyond max_dt
    traj = Trajectory(ts, room_seq.poses[idx])
    fi, _ = match_poses(room_seq.timestamps, traj, 0.005)
    assert fi.tolist() == idx[:-1].tolist()
    store = FrameStore(tmp_path / "frames")
    for i in idx[:-1]:
        f = room_seq[int(i)]
        red = np.zeros_like(f.color_u8)
        red[..., 0] = 200
        store.write(int(i), f.timestamp, f.grey_u8, red)
    store.close()
    res = fuse_stage(FuseConfig(min_component_triangles=0, weight_threshold=1.0), room_seq, traj,
                     FrameStore(tmp_path / "frames"), tmp_path / "out")
    assert res["frames_integrated"] == len(idx) - 1
    st = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert st["color_sources"] == {"enhanced": len(idx) - 1}
    import open3d as o3d

    c = np.asarray(o3d.io.read_triangle_mesh(str(tmp_path / "out" / "mesh.ply")).vertex_colors)
    assert np.allclose(np.median(c, axis=0), [200 / 255, 0, 0], atol=0.02)


def test_site_frame_recovers_floor_and_up(room, tmp_path):
    """Scene and cameras in an arbitrary world frame: the site frame puts the floor at z = 0, z up."""
    W = make_pose(so3_exp([0.4, -1.1, 0.7]), [3.0, -2.0, 1.5])  # world_from_room
    m = room_mesh()
    m.transform(W)
    poses = np.einsum("ij,njk->nik", W, orbit_poses(N_FRAMES))
    seq = ArraySequence(m, poses, default_intrinsics(0.5))
    res = fuse_stage(FuseConfig(site_frame=True), seq, Trajectory(seq.timestamps, poses), None, tmp_path)
    import open3d as o3d

    S = np.loadtxt(tmp_path / "site_from_world.txt")
    site_from_room = S @ W
    # z axis of the site = z axis of the room (floor normal), floor at z = 0
    assert np.allclose(site_from_room[2, :3], [0, 0, 1], atol=0.01)
    assert abs(site_from_room[2, 3]) < 0.01
    # walls line up with x/y: the room's x axis maps onto +-x or +-y of the site
    R = site_from_room[:3, :3]
    assert np.max(np.abs(R[:2, :2])) > 0.999
    v = np.asarray(o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply")).vertices)
    assert abs(np.percentile(v[:, 2], 1)) < 0.02
    assert res["files"][-1] == "site_from_world.txt"


def test_mono_and_unmatched_inputs_raise(room_seq, tmp_path):
    traj = Trajectory(room_seq.timestamps + 100.0, room_seq.poses)
    with pytest.raises(StageError, match="matches a frame"):
        fuse_stage(FuseConfig(), room_seq, traj, None, tmp_path)

    class Mono(ArraySequence):
        pass

    mono = Mono(room_seq.mesh, room_seq.poses[:2], room_seq.intrinsics)
    mono.streams = ("grey",)
    with pytest.raises(StageError, match="no depth"):
        fuse_stage(FuseConfig(), mono, Trajectory(mono.timestamps, mono.poses), None, tmp_path)


def test_config_validation():
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.errors import ConfigError

    with pytest.raises(ConfigError, match="voxel_size"):
        load_recipe(None, ["fuse.voxel_size=0"])
    with pytest.raises(ConfigError, match="device"):
        load_recipe(None, ["fuse.device=tpu"])
    assert load_recipe(None, ["fuse.voxel_size=0.03"]).fuse.voxel_size == 0.03
