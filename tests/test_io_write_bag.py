"""Writers (bag, TUM, 7-Scenes) and the RealSense bag reader: bit-exact round trips, sidecars, atomicity."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.errors import InputError
from lowlight_mapper.geometry import Intrinsics, Trajectory, make_pose, so3_exp
from lowlight_mapper.io import open_sequence
from lowlight_mapper.io.base import Frame
from lowlight_mapper.io.write import write_sequence

K = Intrinsics(64, 48, 52.0, 51.0, 31.7, 23.2)


def make_frames(n=12, depth=True, grey=False, seed=0, t0=1403715273.262142976, rate=30.0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        d16 = rng.integers(0, 6000, (K.height, K.width)).astype(np.uint16)
        d16[rng.random(d16.shape) < 0.1] = 0
        T = make_pose(so3_exp(rng.normal(size=3) * 0.1), rng.normal(size=3))
        kw = dict(grey_u8=rng.integers(0, 256, (K.height, K.width), dtype=np.uint8)) if grey else \
            dict(color_u8=rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8))
        f = Frame(i, t0 + i / rate, K, depth_m=(d16.astype(np.float32) * np.float32(0.001)) if depth else None,
                  world_from_cam_gt=T, **kw)
        f.meta["d16"] = d16
        out.append(f)
    return out


def u16(depth_m, scale):
    return np.rint(np.asarray(depth_m, np.float64) / scale).astype(np.uint16)


def test_bag_round_trip_bit_exact_playback_and_random_access(tmp_path):
    frames = make_frames()
    mesh = tmp_path / "m.ply"
    mesh.write_text("ply\nformat ascii 1.0\nend_header\n")
    out = write_sequence(iter(frames), tmp_path / "site.bag", "bag", K, rate_hz=30.0, depth_scale=0.001, gt_mesh=mesh)
    assert out == tmp_path / "site.bag"
    assert (tmp_path / "site.groundtruth.tum").is_file() and (tmp_path / "site.gt_mesh.ply").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply", "site.bag", "site.groundtruth.tum", "site.gt_mesh.ply"]
    seq = open_sequence(out)
    assert seq.format == "bag" and seq.sensor == "rgbd" and len(seq) == len(frames)
    assert seq.intrinsics == K and seq.depth_scale == pytest.approx(0.001, abs=0)
    assert seq.gt_mesh_path == tmp_path / "site.gt_mesh.ply"
    np.testing.assert_allclose(seq.timestamps, [f.timestamp for f in frames], atol=5e-7, rtol=0)
    assert seq.rate == pytest.approx(30.0, rel=1e-6)
    got = list(seq)  # pyrealsense2 playback
    assert [f.index for f in got] == list(range(len(frames)))
    for a, b in zip(got, frames):
        assert np.array_equal(a.color_u8, b.color_u8)
        assert np.array_equal(u16(a.depth_m, 0.001), b.meta["d16"])
        assert a.timestamp == pytest.approx(b.timestamp, abs=5e-7)
        np.testing.assert_allclose(a.world_from_cam_gt, b.world_from_cam_gt, atol=1e-8)
    r = seq[7]  # random access through the bag index
    assert np.array_equal(r.color_u8, frames[7].color_u8) and np.array_equal(u16(r.depth_m, 0.001), frames[7].meta["d16"])
    assert len(seq.groundtruth) == len(frames)


def test_bag_opens_in_pyrealsense_and_open3d(tmp_path):
    rs = pytest.importorskip("pyrealsense2")
    frames = make_frames(6)
    out = write_sequence(frames, tmp_path / "a.bag", "bag", K, depth_scale=0.0005)
    pipe, cfg = rs.pipeline(), rs.config()
    cfg.enable_device_from_file(str(out), repeat_playback=False)
    prof = pipe.start(cfg)
    try:
        dev = prof.get_device()
        assert dev.first_depth_sensor().get_depth_scale() == pytest.approx(0.0005, rel=1e-6)
        v = prof.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        assert (v.width, v.height) == (64, 48) and v.fx == pytest.approx(52.0) and v.ppy == pytest.approx(23.2, abs=1e-5)
    finally:
        pipe.stop()
    o3d = pytest.importorskip("open3d")
    r = o3d.t.io.RSBagReader()
    assert r.open(str(out))
    md = r.metadata
    assert (md.width, md.height) == (64, 48) and md.depth_scale == pytest.approx(1 / 0.0005, rel=1e-5)
    im = r.next_frame()  # Open3D's reader may skip the first frames (its own threading): match by content
    c = np.asarray(im.color)
    hit = [i for i, f in enumerate(frames) if np.array_equal(c, f.color_u8)]
    assert len(hit) == 1
    assert np.array_equal(np.asarray(im.depth)[:, :, 0], 2 * frames[hit[0]].meta["d16"])  # 0.5 mm units
    r.close()


def test_bag_grey_and_no_depth_and_selection(tmp_path):
    frames = make_frames(9, depth=False, grey=True)
    out = write_sequence(frames, tmp_path / "g.bag", "bag", K)
    from lowlight_mapper.config import load_recipe

    seq = open_sequence(out, load_recipe(None, ["reader.start=2", "reader.stride=3"]))
    assert seq.sensor == "mono" and seq.streams == ("grey",) and len(seq) == 3
    got = list(seq)
    assert [f.meta["source_index"] for f in got] == [2, 5, 8]
    for f in got:
        assert f.color_u8 is None and f.depth_m is None
        assert np.array_equal(f.grey_u8, frames[f.meta["source_index"]].grey_u8)


@pytest.mark.parametrize("fmt", ["tum", "7scenes"])
def test_folder_round_trip_bit_exact(tmp_path, fmt):
    frames = make_frames(5)
    out = write_sequence(frames, tmp_path / fmt, fmt, K)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
    assert (out / "groundtruth.txt").is_file()
    seq = open_sequence(out)  # TUM: camera.yaml in the folder gives the intrinsics
    assert seq.format == fmt and len(seq) == 5 and seq.intrinsics == K
    scale = seq.depth_scale
    for i, b in enumerate(frames):
        a = seq[i]
        assert np.array_equal(a.color_u8, b.color_u8)
        assert np.array_equal(u16(a.depth_m, 0.001), b.meta["d16"])
        assert a.timestamp == pytest.approx(b.timestamp, abs=5e-7)
        np.testing.assert_allclose(a.world_from_cam_gt, b.world_from_cam_gt, atol=1e-8)
    assert scale == pytest.approx(0.0002 if fmt == "tum" else 0.001)


def test_write_is_atomic_and_refuses_existing(tmp_path):
    frames = make_frames(4)

    def broken():
        yield frames[0]
        yield frames[1]
        raise RuntimeError("camera unplugged")

    for fmt, name in (("bag", "x.bag"), ("tum", "x_tum"), ("7scenes", "x_7s")):
        with pytest.raises(RuntimeError):
            write_sequence(broken(), tmp_path / name, fmt, K)
    assert list(tmp_path.iterdir()) == []
    write_sequence(frames, tmp_path / "y.bag", "bag", K)
    with pytest.raises(InputError, match="exists"):
        write_sequence(frames, tmp_path / "y.bag", "bag", K)
    write_sequence(frames[:2], tmp_path / "y.bag", "bag", K, overwrite=True)
    assert len(open_sequence(tmp_path / "y.bag")) == 2
    with pytest.raises(InputError, match="not after"):
        write_sequence([frames[1], frames[0]], tmp_path / "z.bag", "bag", K)
    assert not (tmp_path / "z.bag").exists()


def test_explicit_groundtruth_overrides(tmp_path):
    frames = make_frames(4)
    for f in frames:
        f.world_from_cam_gt = None
    gt = Trajectory([f.timestamp for f in frames], np.stack([make_pose(t=[i, 0, 0]) for i in range(4)]))
    out = write_sequence(frames, tmp_path / "s.bag", "bag", K, groundtruth=gt)
    seq = open_sequence(out)
    np.testing.assert_allclose(seq.groundtruth.positions_xyz[:, 0], [0, 1, 2, 3], atol=1e-9)


def test_unregistered_depth_is_aligned_by_rs_align(tmp_path):
    """A bag like a real camera's (depth in its own camera): playback aligns it to colour."""
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.io.bag import BagWriter

    Kc = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
    Kd = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    p = tmp_path / "raw.bag"
    with BagWriter(p, Kc, 30.0, 0.001, depth_intrinsics=Kd, color_from_depth=make_pose(t=[-0.025, 0, 0])) as w:
        for i in range(3):
            w.add(Frame(i, 1.0 + i / 30, Kc, color_u8=np.full((48, 64, 3), 90 + i, np.uint8),
                        depth_m=np.full((48, 64), 2.0, np.float32)))
    seq = open_sequence(p)
    assert seq.align and not seq.random_access and seq.extra["depth_aligned_by_rs_align"]
    got = list(seq)
    assert len(got) == 3 and [int(f.color_u8[0, 0, 0]) for f in got] == [90, 91, 92]
    d = got[1].depth_m
    assert d.shape == (48, 64)
    assert np.allclose(d[d > 0], 2.0, atol=2e-3)
    # a wall at 2 m seen by the narrower depth camera covers colour columns ~6..57 (tan = 32/50 -> 25.6 px)
    cols = np.nonzero(d[24] > 0)[0]
    assert abs(cols[0] - 6) <= 1 and abs(cols[-1] - 57) <= 1
    assert 0.55 < (d > 0).mean() < 0.75
    raw = open_sequence(p, load_recipe(None, ["reader.align_depth=false"]))
    assert not raw.align and raw.unaligned_depth and raw.random_access
    assert np.allclose(raw[0].depth_m, 2.0)
