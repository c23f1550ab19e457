"""The fast paths of fusion give the results of the plain ones: uint16 depth, scipy pieces, frame selection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lowlight_mapper.fuse.clean import clean_mesh, triangle_components
from lowlight_mapper.fuse.config import FuseConfig
from lowlight_mapper.fuse.scene import ArraySequence, default_intrinsics, orbit_poses, room_mesh
from lowlight_mapper.fuse.stage import fuse_stage, select_frames
from lowlight_mapper.fuse.tsdf import TSDFVolume, filter_depth, filter_depth_u16
from lowlight_mapper.geometry import Trajectory, make_pose, so3_exp


@pytest.fixture(scope="module")
def room_seq():
    return ArraySequence(room_mesh(), orbit_poses(24), default_intrinsics(0.5), noise_m=0.004)


def test_filter_depth_u16_equals_float_filter():
    rng = np.random.default_rng(0)
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    d = 0.8 + 0.004 * xx + 0.5 * (xx > 90) + 0.3 * ((yy > 60) & (xx < 40))  # slanted plane, two depth edges
    d = d + rng.normal(0, 0.003, d.shape)
    d[rng.random(d.shape) < 0.05] = 0
    d[:5] = 5.0  # beyond depth_max
    d16 = np.rint(d / 0.001).astype(np.uint16)
    want = filter_depth(d16.astype(np.float32) * np.float32(0.001), 0.15, 4.0, 0.1)
    got = filter_depth_u16(d16, 0.001, 0.15, 4.0, 0.1)
    assert got.dtype == np.uint16
    assert np.array_equal(want > 0, got > 0)
    assert np.array_equal(want[got > 0], got[got > 0].astype(np.float32) * np.float32(0.001))
    assert 0 < np.count_nonzero((d16 > 0) & (got == 0) & (d < 4.0)) < 0.1 * d.size  # the edges went
    assert np.array_equal(filter_depth_u16(d16, 0.001, 0.15, 4.0, 0.0) > 0, (d16 >= 150) & (d16 <= 4000))


def test_uint16_integration_equals_float_integration(room_seq):
    """(uint16 depth, uint8 colour) into Open3D = (float metres, float colour) of the same depth."""
    a, b = TSDFVolume(voxel_size=0.04, block_resolution=8), TSDFVolume(voxel_size=0.04, block_resolution=8)
    for i in range(0, len(room_seq), 3):
        f = room_seq[i]
        d16 = np.rint(f.depth_m / 0.001).astype(np.uint16)
        a.integrate(d16.astype(np.float32) * np.float32(0.001), f.intrinsics.K, room_seq.poses[i], f.color_u8)
        b.integrate(d16, f.intrinsics.K, room_seq.poses[i], f.color_u8, depth_scale=0.001)
    assert a.blocks == b.blocks and a.valid_pixels == b.valid_pixels and a.filtered_pixels == b.filtered_pixels
    ma, mb = a.extract_mesh(1.0), b.extract_mesh(1.0)
    assert len(ma.triangles) == len(mb.triangles) > 1000
    va, vb = np.array(ma.vertices), np.array(mb.vertices)
    ca, cb = np.array(ma.vertex_colors), np.array(mb.vertex_colors)
    # the same vertices to float rounding: sorted on a 1 mm grid, rows agree to 0.1 mm (a vertex whose
    # coordinate sits on a grid boundary may swap places with a neighbour: a few rows allowed)
    oa, ob = (np.lexsort(np.floor(v * 1000.0 + 0.5).T[::-1]) for v in (va, vb))
    close = np.all(np.abs(va[oa] - vb[ob]) < 1e-4, axis=1)
    assert close.mean() > 0.995
    assert np.abs(ca[oa][close] - cb[ob][close]).max() < 2e-3


def test_triangle_components_equal_open3d_clusters():
    import open3d as o3d

    parts = [o3d.geometry.TriangleMesh.create_sphere(0.5, 10), o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.2)]
    parts[1].translate((2.0, 0, 0))
    tiny = o3d.geometry.TriangleMesh.create_tetrahedron(0.05)
    tiny.translate((-2.0, 0, 0))
    m = parts[0] + parts[1] + tiny
    want_c, want_n, _ = m.cluster_connected_triangles()
    lab, n = triangle_components(np.asarray(m.triangles), len(m.vertices))
    assert sorted(n.tolist()) == sorted(np.asarray(want_n).tolist()) == [4, 12, len(parts[0].triangles)]
    assert np.array_equal(n[lab], np.asarray(want_n)[np.asarray(want_c)])
    cleaned, info = clean_mesh(m, min_component_triangles=10)
    assert info["small_pieces_removed"] == 1 and info["small_piece_triangles_removed"] == 4
    assert len(cleaned.triangles) == len(parts[0].triangles) + 12


def test_select_frames_all_stride_and_motion():
    n = 50
    poses = np.stack([make_pose(np.eye(3), [0.0101 * i, 0, 0]) for i in range(n)])  # ~1 cm per frame
    idx = np.arange(n)
    assert select_frames(FuseConfig(select="all"), idx, poses).tolist() == list(range(n))
    assert select_frames(FuseConfig(select="all", stride=3), idx, poses).tolist() == list(range(0, n, 3))
    sel = select_frames(FuseConfig(select="motion", min_translation_m=0.05, min_rotation_deg=90), idx, poses)
    assert sel.tolist() == list(range(0, n, 5)) + [49]  # every 5 cm, and the last frame
    # turning on the spot: the rotation threshold selects
    rot = np.stack([make_pose(so3_exp([0, 0, np.radians(2.05 * i)]), [0, 0, 0]) for i in range(n)])
    sel = select_frames(FuseConfig(select="motion", min_translation_m=1.0, min_rotation_deg=10.0), idx, rot)
    assert sel.tolist() == list(range(0, n, 5)) + [49]
    with pytest.raises(ValueError):
        FuseConfig(select="some").validate()


def test_motion_selection_fuses_fewer_frames_most_of_the_surface(tmp_path):
    seq = ArraySequence(room_mesh(), orbit_poses(72), default_intrinsics(0.25))  # ~11 deg, 9 cm per frame
    traj = Trajectory(seq.timestamps, seq.poses)
    full = fuse_stage(FuseConfig(voxel_size=0.04, weight_threshold=1.0), seq, traj, None, tmp_path / "a")
    part = fuse_stage(FuseConfig(voxel_size=0.04, weight_threshold=1.0, select="motion", min_translation_m=0.5,
                                 min_rotation_deg=20.0), seq, traj, None, tmp_path / "b")
    assert full["frames_integrated"] == len(seq)
    assert part["frames_integrated"] < 0.6 * len(seq)
    st = json.loads((tmp_path / "b" / "stats.json").read_text())
    assert st["frames_selected"] == part["frames_integrated"] and st["frames_with_pose"] == len(seq)
    assert 0.85 * full["area_m2"] < part["area_m2"] <= 1.01 * full["area_m2"]  # most of the surface
    # the point cloud is the mesh's vertices before cleaning, with normals and colours
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(tmp_path / "a" / "pointcloud.ply"))
    assert pc.has_normals() and pc.has_colors() and len(pc.points) >= full["vertices"]
