"""Mesh accuracy / completeness / F-score (evaluate.mesh) and the eval-mesh command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lowlight_mapper.evaluate.mesh import evaluate_mesh, sample_surface, surface_metrics
from lowlight_mapper.fuse.scene import room_mesh


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    import open3d as o3d

    d = tmp_path_factory.mktemp("meval")
    gt = room_mesh()
    o3d.io.write_triangle_mesh(str(d / "gt.ply"), gt)
    for name, shift in (("same", 0.0), ("shift1cm", 0.01), ("shift4cm", 0.04)):
        m = room_mesh()
        m.translate((shift, 0.0, 0.0))
        o3d.io.write_triangle_mesh(str(d / f"{name}.ply"), m)
    # a partial scan: only the floor (z = 0 face of the floor box, inside the room)
    floor = o3d.geometry.TriangleMesh.create_box(4.0, 3.0, 0.001)
    floor.translate((0, 0, -0.001))
    o3d.io.write_triangle_mesh(str(d / "floor.ply"), floor)
    return d


def test_sample_surface_is_uniform_by_area():
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(2.0, 1.0, 0.5)
    p = sample_surface(np.asarray(box.vertices), np.asarray(box.triangles), 60000, seed=3)
    area = 2 * (2 * 1 + 2 * 0.5 + 1 * 0.5)
    on_top = np.isclose(p[:, 2], 0.5).mean()
    assert abs(on_top - 2.0 / area) < 0.01
    assert np.array_equal(p, sample_surface(np.asarray(box.vertices), np.asarray(box.triangles), 60000, seed=3))


def test_identical_mesh_scores_perfect(meshes):
    r = evaluate_mesh(meshes / "same.ply", meshes / "gt.ply", threshold=0.02, samples=30000)
    assert r["fscore"] == 1.0 and r["precision"] == 1.0 and r["recall"] == 1.0
    assert r["accuracy_m"] < 1e-4 and r["chamfer_m"] < 1e-4
    assert r["distance"] == "point-to-mesh"


def test_shift_gives_accuracy_and_fscore(meshes):
    r1 = evaluate_mesh(meshes / "shift1cm.ply", meshes / "gt.ply", threshold=0.02, samples=30000)
    # faces normal to x move by 1 cm; faces along x stay on their plane: mean distance <= 1 cm
    assert 0.002 < r1["accuracy_m"] <= 0.0101
    assert r1["fscore"] == pytest.approx(1.0, abs=0.01)
    r4 = evaluate_mesh(meshes / "shift4cm.ply", meshes / "gt.ply", threshold=0.02, samples=30000)
    assert r4["precision"] < 0.9 and r4["fscore"] < r1["fscore"]
    # ICP brings the shifted mesh back
    ri = evaluate_mesh(meshes / "shift4cm.ply", meshes / "gt.ply", threshold=0.02, samples=30000, icp=True)
    assert ri["fscore"] > 0.99
    assert ri["icp"]["transform"][0][3] == pytest.approx(-0.04, abs=0.003)


def test_crop_bbox_for_partial_scans(meshes):
    full = evaluate_mesh(meshes / "floor.ply", meshes / "gt.ply", threshold=0.02, samples=30000, crop="none")
    crop = evaluate_mesh(meshes / "floor.ply", meshes / "gt.ply", threshold=0.02, samples=30000, crop="bbox")
    assert crop["crop"] == "bbox" and crop["gt_kept_fraction"] < 0.5
    assert crop["recall"] > 2 * full["recall"]
    assert crop["precision"] == full["precision"] > 0.99


def test_point_to_point_fallback_matches_hand_computation():
    rng = np.random.default_rng(0)
    a = rng.random((500, 3))
    b = a + np.array([0.03, 0, 0])
    r = surface_metrics(a, b, threshold=0.02)
    assert r["precision"] < 0.2  # nearly every point is 3 cm from its twin (a few neighbours are closer)
    r2 = surface_metrics(a, a.copy(), threshold=0.02)
    assert r2["fscore"] == 1.0 and r2["accuracy_m"] == 0.0


def test_cli_eval_mesh_json_and_errors(meshes, tmp_path, capsys):
    from lowlight_mapper.cli import main

    out = tmp_path / "m.json"
    rc = main(["eval-mesh", str(meshes / "shift1cm.ply"), str(meshes / "gt.ply"), "--samples", "20000",
               "--crop", "bbox", "--json", str(out)])
    assert rc == 0
    j = json.loads(out.read_text())
    assert j["crop"] == "bbox" and j["fscore"] > 0.99
    assert "F-score" in capsys.readouterr().out
    (tmp_path / "bad.ply").write_text("not a mesh")
    assert main(["eval-mesh", str(tmp_path / "bad.ply"), str(meshes / "gt.ply")]) == 1
    assert main(["eval-mesh", str(tmp_path / "missing.ply"), str(meshes / "gt.ply")]) == 1
    assert main(["eval-mesh", str(meshes / "same.ply"), str(meshes / "gt.ply"), "--crop", "observed"]) == 1
    err = capsys.readouterr().err
    assert err.count("error:") == 3 and "Traceback" not in err


def test_trajectory_alignment_brings_mesh_into_gt_frame(meshes, tmp_path):
    """A reconstruction in the tracker's own world frame: the camera paths give the SE(3) to GT."""
    import open3d as o3d

    from lowlight_mapper.evaluate.mesh import trajectory_alignment
    from lowlight_mapper.fuse.scene import orbit_poses
    from lowlight_mapper.geometry import Trajectory, make_pose, so3_exp

    gt_poses = orbit_poses(30)
    W = make_pose(so3_exp([0.3, 0.2, -1.0]), [1.0, 2.0, -0.5])  # estimate_from_gt
    est = Trajectory(np.arange(30) / 30, np.einsum("ij,njk->nik", W, gt_poses))
    ref = Trajectory(np.arange(30) / 30, gt_poses)
    T, info = trajectory_alignment(est, ref)
    assert np.allclose(T @ W, np.eye(4), atol=1e-6) and info["rmse_m"] < 1e-6
    m = room_mesh()
    m.transform(W)
    o3d.io.write_triangle_mesh(str(tmp_path / "est.ply"), m)
    bad = evaluate_mesh(tmp_path / "est.ply", meshes / "gt.ply", samples=20000)
    good = evaluate_mesh(tmp_path / "est.ply", meshes / "gt.ply", samples=20000, init_transform=T)
    assert bad["fscore"] < 0.3 and good["fscore"] == pytest.approx(1.0, abs=1e-3)
