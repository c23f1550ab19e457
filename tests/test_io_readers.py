"""Readers on real data (EuRoC, 7-Scenes) and on small folders written here (TUM, images, video)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import need_data
from lowlight_mapper.config import load_recipe
from lowlight_mapper.geometry import make_pose, quat_xyzw_to_matrix
from lowlight_mapper.io import detect_format, open_sequence


# ---- EuRoC -------------------------------------------------------------------------------------

def test_euroc_first50(shared_data):
    root = need_data(shared_data, "euroc_v1_01_first50")
    seq = open_sequence(root)
    assert detect_format(root) == "euroc" and seq.format == "euroc" and seq.sensor == "mono"
    assert len(seq) == 50 and seq.rate == pytest.approx(20.0, rel=1e-4)
    k = seq.intrinsics
    assert (k.width, k.height) == (752, 480)
    assert (k.fx, k.fy, k.cx, k.cy) == (458.654, 457.296, 367.215, 248.375)
    assert k.dist == ()  # undistorted by default
    assert seq.extra["raw_intrinsics"]["dist"] == [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    assert seq.timestamps[0] == pytest.approx(1403715273.262142976, abs=1e-6)
    f = seq[0]
    raw = cv2.imread(str(root / "mav0/cam0/data/1403715273262142976.png"), cv2.IMREAD_GRAYSCALE)
    assert f.grey_u8.shape == (480, 752) and not np.array_equal(f.grey_u8, raw)  # undistorted
    # undistortion: a raw pixel maps to where the pinhole model puts its undistorted ray
    und = open_sequence(root, load_recipe(None, ["reader.undistort=false"]))
    assert und.intrinsics.has_distortion and np.array_equal(und[0].grey_u8, raw)
    Kd = und.intrinsics
    pt = np.array([[[100.0, 80.0]]])
    u = cv2.undistortPoints(pt, Kd.K, np.array(Kd.dist), P=Kd.K)[0, 0]
    assert 0 < u[0] < 752 and 0 < u[1] < 480
    # ground truth = world_from_body @ T_BS at the first frame time (GT row 1 is at that time)
    row = np.loadtxt(root / "mav0/state_groundtruth_estimate0/data.csv", delimiter=",", comments="#")[0]
    T_wb = make_pose(quat_xyzw_to_matrix(row[[5, 6, 7, 4]]), row[1:4])
    T_bs = np.array([0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
                     0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
                     -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
                     0.0, 0.0, 0.0, 1.0]).reshape(4, 4)
    np.testing.assert_allclose(f.world_from_cam_gt, T_wb @ T_bs, atol=1e-9)
    assert len(seq.groundtruth) == 50
    # the drone sits still: under 2 cm of motion
    assert seq.groundtruth.path_length() < 0.02


def test_euroc_cam1_and_selection(shared_data):
    root = need_data(shared_data, "euroc_v1_01_first50")
    seq = open_sequence(root / "mav0", load_recipe(None, ["reader.euroc_camera=cam1", "reader.start=10",
                                                           "reader.stop=20", "reader.stride=2"]))
    assert len(seq) == 5 and seq.extra["camera"] == "cam1"
    assert seq.intrinsics.fx != 458.654  # cam1's own calibration
    assert [f.meta["source_index"] for f in seq] == [10, 12, 14, 16, 18]


# ---- 7-Scenes ----------------------------------------------------------------------------------

def test_sevenscenes_redkitchen_plain_and_registered(shared_data):
    root = need_data(shared_data, "redkitchen_0000_0499")
    plain = open_sequence(root, load_recipe(None, ["reader.stop=3"]))
    assert plain.format == "7scenes" and plain.sensor == "rgbd" and len(plain) == 3
    assert plain.intrinsics.fx == 585.0 and not plain.registered
    f = plain[0]
    d16 = cv2.imread(str(root / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(np.rint(f.depth_m * 1000).astype(np.uint16), d16)
    P = np.loadtxt(root / "frame-000000.pose.txt")
    np.testing.assert_allclose(f.world_from_cam_gt, P, atol=3e-4)  # rotation re-orthonormalised
    R = f.world_from_cam_gt[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)

    reg = open_sequence(root, load_recipe("sevenscenes", ["reader.stop=3"]))
    assert reg.registered and reg.intrinsics.fx == 525.0
    g = reg[0]
    # ground truth moved 2.5 cm along the camera's +x
    np.testing.assert_allclose(g.world_from_cam_gt[:3, 3], f.world_from_cam_gt[:3, 3] + 0.025 * R[:, 0], atol=1e-9)
    # a registered depth pixel back-projects (colour K) to the same 3D point as its depth-camera source
    v, u = 240, 320
    z = float(f.depth_m[v, u])
    p_depth = np.array([(u - 320) / 585 * z, (v - 240) / 585 * z, z])
    p_col = p_depth - [0.025, 0, 0]
    uc, vc = 525 * p_col[0] / z + 320, 525 * p_col[1] / z + 240
    zc = g.depth_m[int(round(vc)), int(round(uc))]
    assert zc == pytest.approx(z, abs=0.02)
    # colour FOV is wider (525 < 585): the depth covers about (525/585)^2 of it
    frac = (g.depth_m > 0).mean() / max((f.depth_m > 0).mean(), 1e-9)
    assert 0.7 < frac < 0.9
    noreg = open_sequence(root, load_recipe("sevenscenes", ["reader.stop=1", "reader.register_depth=false"]))
    assert not noreg.registered and np.array_equal(noreg[0].depth_m, f.depth_m)


# ---- TUM RGB-D ---------------------------------------------------------------------------------

def _tum_folder(tmp_path, n=8, jitter=0.004):
    root = tmp_path / "tum"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(1)
    rgb, dep, gt = ["# rgb"], ["# depth"], ["# gt"]
    imgs, deps = [], []
    for i in range(n):
        t = 1305031102.0 + i / 30
        c = rng.integers(0, 256, (40, 56, 3), dtype=np.uint8)
        d = rng.integers(0, 30000, (40, 56)).astype(np.uint16)
        cv2.imwrite(str(root / f"rgb/{t:.6f}.png"), c[:, :, ::-1])
        cv2.imwrite(str(root / f"depth/{t + jitter:.6f}.png"), d)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + jitter:.6f} depth/{t + jitter:.6f}.png")
        imgs.append(c)
        deps.append(d)
    for j in range(3 * n):  # 90 Hz ground truth
        t = 1305031102.0 - 0.01 + j / 90
        gt.append(f"{t:.4f} {j * 0.01:.4f} 0 0 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return root, imgs, deps


def test_tum_association_depth_scale_and_gt(tmp_path):
    root, imgs, deps = _tum_folder(tmp_path)
    seq = open_sequence(root, load_recipe(None, ["camera.fx=50", "camera.fy=51"]))
    assert seq.format == "tum" and seq.sensor == "rgbd" and len(seq) == 8
    k = seq.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy) == (50.0, 51.0, 27.5, 19.5)
    assert seq.depth_scale == pytest.approx(1 / 5000)
    f = seq[3]
    assert np.array_equal(f.color_u8, imgs[3])
    np.testing.assert_allclose(f.depth_m, deps[3] / 5000.0, rtol=1e-6)
    # nearest ground truth within 0.02 s: row j with t = t0 - 0.01 + j/90 closest to t0 + 3/30
    j = int(np.argmin(np.abs((-0.01 + np.arange(24) / 90) - 3 / 30)))
    assert f.world_from_cam_gt[0, 3] == pytest.approx(j * 0.01)
    # depth 4 ms off: outside a 3 ms window nothing associates -> clear error
    from lowlight_mapper.errors import InputError

    with pytest.raises(InputError, match="no depth image within"):
        open_sequence(root, load_recipe(None, ["camera.fx=50", "reader.tum_max_dt=0.003"]))


def test_tum_undistorts_with_recipe_distortion(tmp_path):
    root, imgs, deps = _tum_folder(tmp_path, n=2)
    seq = open_sequence(root, load_recipe(None, ["camera.fx=50", "camera.dist=[0.1, -0.05, 0, 0]"]))
    assert seq.intrinsics.dist == () and seq.extra.get("undistorted")
    f = seq[0]
    assert f.color_u8.shape == (40, 56, 3) and not np.array_equal(f.color_u8, imgs[0])
    keep = open_sequence(root, load_recipe(None, ["camera.fx=50", "camera.dist=[0.1, -0.05, 0, 0]",
                                                  "reader.undistort=false"]))
    assert keep.intrinsics.dist == (0.1, -0.05, 0.0, 0.0) and np.array_equal(keep[0].color_u8, imgs[0])


# ---- image folders and videos ------------------------------------------------------------------

def test_image_folder_timestamps_from_names(tmp_path):
    rng = np.random.default_rng(2)
    ns = tmp_path / "ns"
    ns.mkdir()
    times = [1403715273262142976 + i * 50_000_000 for i in (0, 1, 2, 10)]
    for t in times[::-1]:
        cv2.imwrite(str(ns / f"{t}.png"), rng.integers(0, 256, (20, 30), dtype=np.uint8))
    seq = open_sequence(ns, load_recipe(None, ["camera.fx=40"]))
    assert seq.format == "images" and seq.streams == ("grey",) and seq.extra["timestamps_from"] == "ns"
    np.testing.assert_allclose(seq.timestamps, np.array(times) / 1e9, atol=1e-6)
    idx = tmp_path / "idx"
    idx.mkdir()
    for i in (1, 2, 10):
        cv2.imwrite(str(idx / f"img_{i}.jpg"), rng.integers(0, 256, (20, 30, 3), dtype=np.uint8))
    seq = open_sequence(idx, load_recipe(None, ["camera.fx=40", "reader.rate_hz=10"]))
    assert seq.streams == ("color",) and seq.extra["timestamps_from"] == "index"
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1, 0.2])
    assert [f.meta["file"] for f in seq] == ["img_1.jpg", "img_2.jpg", "img_10.jpg"]  # natural order


def test_video_streams_all_frames(tmp_path):
    p = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (32, 24))
    if not w.isOpened():
        pytest.skip("no MJPG encoder in this OpenCV build")
    for i in range(10):
        w.write(np.full((24, 32, 3), i * 20, np.uint8))
    w.release()
    seq = open_sequence(p, load_recipe(None, ["camera.fx=30", "reader.start=2", "reader.stride=3"]))
    assert seq.format == "video" and not seq.random_access and len(seq) == 3
    got = list(seq)
    assert [f.meta["source_index"] for f in got] == [2, 5, 8]
    np.testing.assert_allclose([f.timestamp for f in got], [2 / 15, 5 / 15, 8 / 15])
    assert [int(round(f.grey_u8.mean() / 20)) for f in got] == [2, 5, 8]
