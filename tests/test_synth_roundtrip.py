"""synth -> recording (bag / TUM) -> reader: same frames, poses, depth and ground truth; CLI."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.errors import ConfigError, InputError
from lowlight_mapper.synth import SiteConfig, generate, make_site
from lowlight_mapper.synth.path import robot_poses
from lowlight_mapper.synth.render import Renderer, d435_intrinsics

SMALL = SiteConfig(texture_size=128)
W, H, N = 160, 120, 6


def _reference_frames(seed=0):
    site = make_site(seed, config=SMALL)
    r = Renderer(site, d435_intrinsics(W, H), shadow_size=64)
    ts, T, _ = robot_poses(site.loop_xy, N, seed=seed)
    return ts, T, [r.render(T[i], ts[i], np.random.default_rng([seed, 11, i]), index=i) for i in range(N)]


@pytest.fixture(scope="module")
def reference():
    return _reference_frames()


@pytest.mark.parametrize("fmt,name,depth_tol", [("bag", "site.bag", 0.0005 + 1e-6), ("tum", "site_tum", 0.0001 + 1e-6)])
def test_round_trip(tmp_path, reference, fmt, name, depth_tol):
    from lowlight_mapper.io import open_sequence

    ts, T, ref = reference
    out = generate(tmp_path / name, frames=N, seed=0, fmt=fmt, width=W, height=H, site=SMALL, shadow_size=64,
                   workers=2)
    if fmt == "bag":
        assert (tmp_path / "site.groundtruth.tum").is_file() and (tmp_path / "site.gt_mesh.ply").is_file()
        assert (tmp_path / "site.synth.json").is_file()
    else:
        assert (out / "groundtruth.txt").is_file() and (out / "gt_mesh.ply").is_file()
    with open_sequence(out) as seq:
        assert len(seq) == N and seq.has_depth
        k = seq.intrinsics
        assert (k.width, k.height) == (W, H) and k.fx == pytest.approx(615.0 * W / 640)
        assert seq.groundtruth is not None and seq.gt_mesh_path is not None
        np.testing.assert_allclose(seq.groundtruth.world_from_cam, T, atol=1e-6)
        np.testing.assert_allclose(seq.timestamps - seq.timestamps[0], ts - ts[0], atol=1e-6)
        for i, fr in enumerate(seq):
            np.testing.assert_array_equal(fr.color_u8, ref[i]["color_u8"])  # lossless, same noise
            valid = ref[i]["depth_m"] > 0
            np.testing.assert_array_equal(fr.depth_m > 0, valid)
            assert np.abs(fr.depth_m[valid] - ref[i]["depth_m"][valid]).max() <= depth_tol
            np.testing.assert_allclose(fr.world_from_cam_gt, T[i], atol=1e-6)


def test_gt_mesh_matches_site(tmp_path):
    import open3d as o3d

    out = generate(tmp_path / "m.bag", frames=2, seed=1, width=64, height=48, site=SMALL, shadow_size=0)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "m.gt_mesh.ply"))
    site = make_site(1, config=SMALL)
    lo, hi = site.bounds
    np.testing.assert_allclose(np.asarray(mesh.vertices).min(0), lo, atol=1e-5)
    np.testing.assert_allclose(np.asarray(mesh.vertices).max(0), hi, atol=1e-5)
    assert len(mesh.triangles) == int(site.valid_triangles().sum())
    assert out.is_file()


def test_generate_refuses_bad_input(tmp_path):
    (tmp_path / "x.bag").write_bytes(b"")
    with pytest.raises(InputError):
        generate(tmp_path / "x.bag", frames=2, width=64, height=48, site=SMALL)
    with pytest.raises(ConfigError):
        generate(tmp_path / "y.bag", frames=0, site=SMALL)
    with pytest.raises(ConfigError):
        generate(tmp_path / "y.bag", frames=2, fmt="mp4", site=SMALL)
    assert not (tmp_path / "y.bag").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bag"]  # nothing half-written left behind


def test_cli_synth_then_info_and_darken(tmp_path, capsys):
    from lowlight_mapper.cli import main

    out = tmp_path / "cli.bag"
    assert main(["synth", "--out", str(out), "--frames", "4", "--width", "96", "--height", "72", "--seed", "2",
                 "--texture-size", "128", "--shadow-size", "32"]) == 0
    assert out.is_file() and (tmp_path / "cli.groundtruth.tum").is_file()
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    import json

    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 4 and info["groundtruth"] is True and info["resolution"] == [96, 72]
    dark = tmp_path / "cli_dark.bag"
    assert main(["darken", str(out), str(dark), "--level", "very_dark", "--seed", "1"]) == 0
    from lowlight_mapper.io import open_sequence

    with open_sequence(out) as a, open_sequence(dark) as b:
        assert b.format == "bag" and len(b) == 4 and b.groundtruth is not None
        np.testing.assert_allclose(b.groundtruth.world_from_cam, a.groundtruth.world_from_cam, atol=1e-9)
        assert b[1].grey_u8.mean() < a[1].grey_u8.mean()
        np.testing.assert_array_equal(b[1].depth_m, a[1].depth_m)
    # errors are one line and exit code 1
    assert main(["synth", "--out", str(out), "--frames", "2"]) == 1
    assert "exists" in capsys.readouterr().err
