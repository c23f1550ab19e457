"""The compiled fusion kernels (numba) give Open3D's / OpenCV's / scipy's results exactly, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.fuse import kernels as kn
from lowlight_mapper.fuse.clean import (
    clean_mesh,
    has_duplicated_triangles,
    has_duplicated_vertices,
    mesh_area,
    triangle_components,
)
from lowlight_mapper.fuse.scene import ArraySequence, default_intrinsics, orbit_poses, room_mesh
from lowlight_mapper.fuse.tsdf import TSDFVolume, filter_depth_u16


@pytest.fixture(scope="module")
def room_seq():
    return ArraySequence(room_mesh(), orbit_poses(24), default_intrinsics(0.5), noise_m=0.004)


def _volume_by_key(vol: TSDFVolume) -> dict[str, np.ndarray]:
    """Every allocated block's voxels, in block-coordinate order (the hash map's order differs run to run)."""
    hm = vol.vbg.hashmap()
    act = hm.active_buf_indices().numpy()
    keys = hm.key_tensor().numpy()[act]
    order = np.lexsort(keys.T[::-1])
    out = {"keys": keys[order]}
    for name in ("tsdf", "weight", "color"):
        if vol.with_color or name != "color":
            out[name] = vol.vbg.attribute(name).numpy()[act][order]
    return out


def _assert_same_volume(a: TSDFVolume, b: TSDFVolume) -> None:
    va, vb = _volume_by_key(a), _volume_by_key(b)
    assert va.keys() == vb.keys()
    for k in va:
        assert np.array_equal(va[k], vb[k]), k  # bit-identical, not merely close


def _integrate_both(seq, units: bool, with_color: bool = True, threads: int = 0, block_resolution: int = 8):
    vols = [TSDFVolume(voxel_size=0.04, block_resolution=block_resolution, block_count=64, with_color=with_color,
                       kernels=k, threads=threads) for k in ("numba", "open3d")]
    assert [v.kernels for v in vols] == ["numba", "open3d"]
    for i in range(0, len(seq), 2):
        f = seq[i]
        for v in vols:
            if units:
                d16 = np.rint(f.depth_m / 0.001).astype(np.uint16)
                v.integrate(d16, f.intrinsics.K, seq.poses[i], f.color_u8, depth_scale=0.001)
            else:
                v.integrate(f.depth_m, f.intrinsics.K, seq.poses[i], f.color_u8)
    return vols


@pytest.mark.parametrize("units", [True, False], ids=["uint16+uint8", "float+float"])
def test_numba_integration_bit_identical_to_open3d(room_seq, units):
    a, b = _integrate_both(room_seq, units)
    assert a.blocks == b.blocks > 50 and a.grown == b.grown > 0  # the map grew from 64 blocks on the way
    assert a.lost_blocks == b.lost_blocks == 0
    _assert_same_volume(a, b)
    ma, mb = a.extract_mesh(1.0), b.extract_mesh(1.0)
    assert len(ma.triangles) > 1000
    for attr in ("vertices", "triangles", "vertex_colors"):
        assert np.array_equal(np.asarray(getattr(ma, attr)), np.asarray(getattr(mb, attr))), attr


def test_numba_integration_one_thread_no_color_16_blocks(room_seq):
    a, b = _integrate_both(room_seq, True, with_color=False, threads=1, block_resolution=16)
    assert a.threads == 1
    _assert_same_volume(a, b)
    assert a.stats()["kernels"] == "numba" and b.stats()["kernels"] == "open3d"


def test_depth_touch_is_open3d_block_set(room_seq):
    import open3d as o3d
    import open3d.core as o3c

    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight"), (o3c.float32, o3c.float32), (1, 1), 0.02, 8, 100)
    f32 = np.float32
    total = 0
    for i in range(0, len(room_seq), 5):
        f = room_seq[i]
        K = f.intrinsics.K
        d16 = np.rint(f.depth_m / 0.001).astype(np.uint16)
        E = np.linalg.inv(room_seq.poses[i])
        want = vbg.compute_unique_block_coordinates(o3d.t.geometry.Image(o3c.Tensor(d16)), o3c.Tensor(K),
                                                     o3c.Tensor(E), 1000.0, 6.0, 4.0).numpy()
        r_inv = E[:3, :3].T
        P = np.concatenate([r_inv, -(r_inv @ E[:3, 3])[:, None]], axis=1).astype(f32)
        got = kn.depth_touch(d16, P, f32(K[0, 0]), f32(K[1, 1]), f32(K[0, 2]), f32(K[1, 2]), f32(1000.0), f32(6.0),
                             f32(0.02) * f32(4.0), f32(0.02) * f32(8), 4)
        assert len(got) == len({tuple(k) for k in got}) == len(want)  # unique, same count
        assert {tuple(k) for k in got} == {tuple(k) for k in want}
        total += len(got)
    assert total > 500


def test_filter_kernel_equals_opencv_passes():
    rng = np.random.default_rng(1)
    h, w = 90, 130
    yy, xx = np.mgrid[0:h, 0:w]
    base = 900 + 4 * xx + 500 * (xx > 70) + 300 * ((yy > 40) & (xx < 30)) + 2500 * (yy > 80)
    for k in range(6):
        d = (base + rng.normal(0, 3 + 10 * k, base.shape)).clip(0, 65535).astype(np.uint16)
        d[rng.random(d.shape) < 0.08] = 0
        d[0, :] = 65535
        for scale, edge in [(0.001, 0.1), (0.001, 0.0), (0.0002, 0.05), (0.000125, 0.1)]:
            want = filter_depth_u16(d, scale, 0.15, 4.0, edge, compiled=False)
            got = filter_depth_u16(d, scale, 0.15, 4.0, edge)
            assert got.dtype == np.uint16 and np.array_equal(got, want)
    assert np.count_nonzero(want) < np.count_nonzero(d)


def test_triangle_pieces_partition_equals_scipy():
    rng = np.random.default_rng(2)
    for trial in range(30):
        nv = int(rng.integers(10, 200))
        F = rng.integers(0, nv, (int(rng.integers(1, 300)), 3))  # random soup with degenerate triangles
        a, na = triangle_components(F, nv)
        b, nb = kn.triangle_pieces(F.astype(np.int64), nv)
        assert len(na) == len(nb) == len(set(zip(a.tolist(), b.tolist())))  # the same partition
        assert np.array_equal(na[a], nb[b])


def test_duplicate_checks_and_clean_mesh_with_duplicates():
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    V, F = np.asarray(box.vertices), np.asarray(box.triangles)
    assert not has_duplicated_vertices(V) and not has_duplicated_triangles(F, len(V))
    assert has_duplicated_vertices(np.vstack([V, V[3:4]]))
    assert has_duplicated_vertices(np.array([[0.0, 1.0, 2.0], [-0.0, 1.0, 2.0]]))  # -0 == 0, as Open3D compares
    assert has_duplicated_triangles(np.vstack([F, F[5, [1, 2, 0]]]), len(V))  # a rotation is the same triangle
    assert not has_duplicated_triangles(np.vstack([F, F[5, [0, 2, 1]]]), len(V))  # the other winding is not

    def reference(m, min_tri):  # the cleaning as it was: Open3D's passes always, scipy pieces
        m.remove_duplicated_vertices()
        m.remove_degenerate_triangles()
        m.remove_duplicated_triangles()
        lab, n = triangle_components(np.asarray(m.triangles), len(m.vertices))
        m.remove_triangles_by_mask(n[lab] < min_tri)
        m.remove_unreferenced_vertices()
        return m

    tiny = o3d.geometry.TriangleMesh.create_tetrahedron(0.05).translate((3.0, 0, 0))
    V2 = np.vstack([V, V[:2], np.asarray(tiny.vertices)])
    F2 = np.vstack([F, F[:3], F[2:3, [2, 0, 1]], [[0, 0, 1]], np.asarray(tiny.triangles) + len(V) + 2,
                    [[len(V), 1, 2]]])  # duplicated vertices and triangles, a degenerate one, a small piece
    for with_dups in (True, False):
        Vt, Ft = (V2, F2) if with_dups else (np.vstack([V, np.asarray(tiny.vertices)]),
                                              np.vstack([F, np.asarray(tiny.triangles) + len(V)]))
        mk = lambda: o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(Vt), o3d.utility.Vector3iVector(Ft))  # noqa: E731
        got, info = clean_mesh(mk(), 6)
        want = reference(mk(), 6)
        assert np.array_equal(np.asarray(got.vertices), np.asarray(want.vertices))
        assert np.array_equal(np.asarray(got.triangles), np.asarray(want.triangles))
        assert info["small_pieces_removed"] == 1 and len(got.triangles) == 12
    assert mesh_area(got) == pytest.approx(6.0)


def test_derived_color_kernel_equals_framestore():
    from lowlight_mapper.io import kernels as io_kernels
    from lowlight_mapper.io.framestore import derived_color as framestore_derived_color

    def derived_color(rgb, grey, enh):  # the OpenCV version
        return framestore_derived_color(rgb, grey, enh, compiled=False)

    rng = np.random.default_rng(3)
    for _ in range(4):
        rgb = rng.integers(0, 256, (61, 83, 3), dtype=np.uint8)
        grey = rng.integers(0, 256, (61, 83), dtype=np.uint8)
        enh = rng.integers(0, 256, (61, 83), dtype=np.uint8)
        grey[:5], enh[:5] = 0, 1  # gain 1.5: odd values give exact halves (rounded to even)
        grey[5:10], enh[5:10] = 0, 255  # the largest gains saturate
        assert np.array_equal(io_kernels.derived_color(rgb, grey, enh), derived_color(rgb, grey, enh))


def test_redkitchen_numba_volume_equals_open3d(shared_data):
    """Real Kinect depth (7-Scenes, float metres after registration): the same volume bit for bit."""
    from tests.conftest import need_data

    from lowlight_mapper.io.open import open_sequence

    rk = need_data(shared_data, "redkitchen_0000_0499")
    seq = open_sequence(rk)
    vols = [TSDFVolume(voxel_size=0.02, block_resolution=8, block_count=4000, kernels=k) for k in ("numba", "open3d")]
    for i in range(0, 40, 4):
        f = seq[i]
        for v in vols:
            v.integrate(f.depth_m, f.intrinsics.K, seq.groundtruth.world_from_cam[i], f.color_u8)
    assert vols[0].blocks > 200
    _assert_same_volume(*vols)
