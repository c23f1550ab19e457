"""``convert`` and ``info`` end to end on real data: redkitchen / EuRoC -> .bag -> read back bit-exact."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from conftest import need_data
from lowlight_mapper.cli import main
from lowlight_mapper.config import load_recipe
from lowlight_mapper.io import open_sequence


def _cli(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    logging.getLogger("lowlight_mapper").handlers[:] = []
    return rc, out, err


def test_info_euroc(shared_data, capsys):
    root = need_data(shared_data, "euroc_v1_01_first50")
    rc, out, _ = _cli(capsys, "info", str(root), "--json")
    d = json.loads(out)
    assert rc == 0 and d["frames"] == 50 and d["resolution"] == [752, 480] and d["rate_hz"] == pytest.approx(20.0)
    assert [d["intrinsics"][k] for k in ("fx", "fy", "cx", "cy")] == [458.654, 457.296, 367.215, 248.375]
    assert d["groundtruth"] is True
    rc, out, _ = _cli(capsys, "info", str(root))
    assert rc == 0 and "752x480" in out and "20.000 Hz" in out and "fx 458.654" in out


def test_convert_redkitchen_to_bag_bit_exact(shared_data, tmp_path, capsys):
    root = need_data(shared_data, "redkitchen_0000_0499")
    bag = tmp_path / "kitchen.bag"
    rc, out, err = _cli(capsys, "convert", str(root), str(bag), "--recipe", "sevenscenes", "--set", "reader.stop=30")
    assert rc == 0, err
    assert bag.is_file() and (tmp_path / "kitchen.groundtruth.tum").is_file()
    rc, out, _ = _cli(capsys, "info", str(bag), "--json")
    d = json.loads(out)
    assert rc == 0 and d["frames"] == 30 and d["format"] == "bag" and d["groundtruth_poses"] == 30
    assert d["intrinsics"]["fx"] == 525.0 and d["depth_scale"] == pytest.approx(0.001)
    src = open_sequence(root, load_recipe("sevenscenes", ["reader.stop=30"]))
    seq = open_sequence(bag)
    n = 0
    for f in seq:  # pyrealsense2 playback
        g = src[f.index]
        assert np.array_equal(f.color_u8, g.color_u8)
        assert np.array_equal(np.rint(f.depth_m * 1000).astype(np.uint16), np.rint(g.depth_m * 1000).astype(np.uint16))
        np.testing.assert_allclose(f.world_from_cam_gt, g.world_from_cam_gt, atol=1e-8)
        n += 1
    assert n == 30
    o3d = pytest.importorskip("open3d")
    r = o3d.t.io.RSBagReader()
    assert r.open(str(bag))
    assert (r.metadata.width, r.metadata.height) == (640, 480)
    assert not r.next_frame().is_empty()
    r.close()


def test_convert_euroc_grey_to_bag_and_tum(shared_data, tmp_path, capsys):
    root = need_data(shared_data, "euroc_v1_01_first50")
    rc, _, err = _cli(capsys, "convert", str(root), str(tmp_path / "e.bag"), "--set", "reader.stop=8")
    assert rc == 0, err
    seq = open_sequence(tmp_path / "e.bag")
    src = open_sequence(root, load_recipe(None, ["reader.stop=8"]))
    assert seq.sensor == "mono" and seq.streams == ("grey",) and len(seq) == 8
    assert seq.intrinsics == src.intrinsics and seq.rate == pytest.approx(20.0, rel=1e-3)
    np.testing.assert_allclose(seq.timestamps, src.timestamps, atol=5e-7)
    f = seq[5]
    assert f.color_u8 is None and np.array_equal(f.grey_u8, src[5].grey_u8)
    np.testing.assert_allclose(f.world_from_cam_gt, src[5].world_from_cam_gt, atol=1e-8)
    rc, _, err = _cli(capsys, "convert", str(tmp_path / "e.bag"), str(tmp_path / "e_tum"), "--format", "tum")
    assert rc == 0, err
    t = open_sequence(tmp_path / "e_tum")
    assert len(t) == 8 and np.array_equal(t[3].grey_u8, src[3].grey_u8) and t.groundtruth is not None


def test_convert_mono_to_7scenes_stays_mono(shared_data, tmp_path, capsys):
    root = need_data(shared_data, "euroc_v1_01_first50")
    rc, _, err = _cli(capsys, "convert", str(root), str(tmp_path / "s7"), "--format", "7scenes",
                      "--set", "reader.start=40")
    assert rc == 0, err
    assert not list((tmp_path / "s7").glob("*.depth.png"))
    seq = open_sequence(tmp_path / "s7")
    src = open_sequence(root, load_recipe(None, ["reader.start=40"]))
    assert seq.sensor == "mono" and seq.streams == ("color",) and len(seq) == 10
    assert seq.intrinsics == src.intrinsics  # camera-intrinsics.txt written from the images' K
    f = seq[9]
    assert f.depth_m is None and np.array_equal(f.grey_u8, src[9].grey_u8)
    np.testing.assert_allclose(seq.timestamps, src.timestamps, atol=5e-7)
    np.testing.assert_allclose(f.world_from_cam_gt, src[9].world_from_cam_gt, atol=1e-8)


def test_written_7scenes_folder_is_not_registered_twice(shared_data, tmp_path, capsys):
    """A 7-Scenes folder this project wrote holds depth already in the colour camera: reading it back
    with the sevenscenes recipe (colour 525 / depth 585) must give the same depth and truth, not
    register them a second time."""
    root = need_data(shared_data, "redkitchen_0000_0499")
    out = tmp_path / "s7"
    rc, _, err = _cli(capsys, "convert", str(root), str(out), "--format", "7scenes", "--recipe", "sevenscenes",
                      "--set", "reader.stop=5")
    assert rc == 0, err
    assert (out / "depth-registered-to-color.txt").is_file()
    src = open_sequence(root, load_recipe("sevenscenes", ["reader.stop=5"]))
    back = open_sequence(out, load_recipe("sevenscenes"))
    assert len(back) == 5 and back.intrinsics.fx == 525.0
    assert src.extra["depth_registered"] and not back.extra["depth_registered"]
    for i in range(5):
        a, b = src[i], back[i]
        assert np.array_equal(np.rint(a.depth_m * 1000), np.rint(b.depth_m * 1000))
        np.testing.assert_allclose(a.world_from_cam_gt, b.world_from_cam_gt, atol=1e-8)
