"""The evaluate stage on a known answer: a box room, a straight path, an estimate in another frame."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lowlight_mapper.evaluate.config import EvaluateConfig
from lowlight_mapper.evaluate.stage import evaluate_stage, pose_alignment, tracking_summary
from lowlight_mapper.geometry import Intrinsics, Trajectory, invert_pose, make_pose, so3_exp


class FakeSeq:
    """What evaluate_stage reads of a Sequence."""

    def __init__(self, gt: Trajectory, gt_mesh: Path, intrinsics: Intrinsics):
        self.groundtruth = gt
        self.gt_mesh_path = gt_mesh
        self.intrinsics = intrinsics
        self.has_depth = True

    def __len__(self) -> int:
        return len(self.groundtruth)


def _room(path: Path) -> None:
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(6.0, 4.0, 3.0)
    box.translate((-1.0, -2.0, -1.5))
    box = box.subdivide_midpoint(3)
    o3d.io.write_triangle_mesh(str(path), box)


def _straight_path(n: int = 40) -> Trajectory:
    """Camera looking along +x, moving 2 m along x: positions almost on a line (roll about it unseen)."""
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in world
    poses = []
    for i in range(n):
        yaw = 0.15 * np.sin(i / 6.0)
        poses.append(make_pose(so3_exp([0, 0, yaw]) @ R, [0.05 * i, 0.002 * np.sin(i), 0.001 * np.cos(i)]))
    return Trajectory(np.arange(n) / 30.0, np.stack(poses))


@pytest.fixture
def setup(tmp_path):
    import open3d as o3d

    gt_mesh = tmp_path / "gt_mesh.ply"
    _room(gt_mesh)
    gt = _straight_path()
    # the estimate lives in its own frame (first camera = identity, as VO does), with 5 mm noise
    est_from_world = invert_pose(gt.world_from_cam[0])
    rng = np.random.default_rng(0)
    E = est_from_world @ gt.world_from_cam
    E[:, :3, 3] += rng.normal(0, 0.005, (len(E), 3))
    run = {s: tmp_path / s for s in ("20_track", "30_refine", "50_export")}
    for d in run.values():
        d.mkdir()
    Trajectory(gt.timestamps, E).write_tum(run["30_refine"] / "trajectory.tum")
    vo = E.copy()
    vo[:, 1, 3] += 0.15 * np.linspace(0, 1, len(E)) ** 2  # drift sideways, growing: no alignment absorbs it
    Trajectory(gt.timestamps, vo).write_tum(run["20_track"] / "trajectory.tum")
    m = o3d.io.read_triangle_mesh(str(gt_mesh))
    m.transform(est_from_world)
    o3d.io.write_triangle_mesh(str(run["50_export"] / "mesh.ply"), m)
    with open(run["20_track"] / "frames.csv", "w") as f:
        f.write("index,timestamp,status,segment,keyframe,corners,tracked,inliers,parallax_px,ms\n")
        for i in range(len(gt)):
            f.write(f"{i},{gt.timestamps[i]:.6f},{'lost' if i == 5 else 'tracked'},0,{int(i % 10 == 0)},200,150,100,3,5\n")
    seq = FakeSeq(gt, gt_mesh, Intrinsics(320, 240, 160.0, 160.0, 159.5, 119.5))
    return seq, run, est_from_world, tmp_path


def test_pose_alignment_recovers_the_frame(setup):
    seq, run, est_from_world, _ = setup
    est = Trajectory.read_tum(run["30_refine"] / "trajectory.tum")
    T = pose_alignment(est, seq.groundtruth)
    np.testing.assert_allclose(T, invert_pose(est_from_world), atol=0.01)


def test_evaluate_stage_numbers(setup):
    seq, run, _, tmp = setup
    cfg = EvaluateConfig(mesh_samples=20000)
    out = evaluate_stage(cfg, seq, run, tmp / "60_evaluate")
    m = json.loads((tmp / "60_evaluate" / "metrics.json").read_text())
    assert out["ate_rmse_m"] == pytest.approx(m["ate_rmse_m"])
    # 5 mm isotropic noise -> ATE about 5 * sqrt(3) mm after alignment
    assert 0.004 < m["ate_rmse_m"] < 0.012
    assert m["vo_ate_rmse_m"] > m["ate_rmse_m"]  # the drifting VO is worse
    assert m["poses_matched"] == 40 and m["pose_coverage"] == 1.0
    assert m["ate_se3_rmse_m"] >= m["ate_rmse_m"] - 1e-9
    # the mesh is the true surface moved into the estimate's frame: after the pose alignment it matches
    assert m["fscore"] > 0.97 and m["accuracy_m"] < 0.01, (m["fscore"], m["accuracy_m"])
    assert 0 < m["mesh"]["gt_kept_fraction"] < 1  # only what the cameras saw counts
    assert m["tracking"]["lost_share"] == pytest.approx(1 / 40) and m["tracking"]["keyframes"] == 4
    assert (tmp / "60_evaluate" / "groundtruth.tum").is_file()
    errs = np.loadtxt(tmp / "60_evaluate" / "ate_errors.csv", delimiter=",", skiprows=1)
    assert errs.shape == (40, 2) and np.sqrt(np.mean(errs[:, 1] ** 2)) == pytest.approx(m["ate_rmse_m"], rel=1e-3)


def test_misplaced_mesh_scores_low(setup):
    """The check can fail: a mesh 6 cm off the truth on every wall gets a low F-score at 2 cm."""
    import open3d as o3d

    seq, run, _, tmp = setup
    p = run["50_export"] / "mesh.ply"
    m = o3d.io.read_triangle_mesh(str(p))
    m.translate((0.06, 0.06, 0.06))  # every wall of the box moves by 6 cm
    o3d.io.write_triangle_mesh(str(p), m)
    evaluate_stage(EvaluateConfig(mesh_samples=20000), seq, run, tmp / "60_evaluate")
    met = json.loads((tmp / "60_evaluate" / "metrics.json").read_text())
    assert met["fscore"] < 0.2


def test_no_mesh_and_bad_crop(setup):
    from lowlight_mapper.errors import StageError

    seq, run, _, tmp = setup
    (run["50_export"] / "mesh.ply").rename(tmp / "elsewhere.ply")
    out = evaluate_stage(EvaluateConfig(), seq, run, tmp / "ev1")
    assert "fscore" not in out and "ate_rmse_m" in out
    (tmp / "elsewhere.ply").rename(run["50_export"] / "mesh.ply")
    with pytest.raises(StageError, match="mesh_crop"):
        evaluate_stage(EvaluateConfig(mesh_crop="everything"), seq, run, tmp / "ev2")
    assert tracking_summary(None) == {}
