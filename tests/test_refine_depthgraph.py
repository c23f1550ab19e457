"""Refine stage: the dense-depth refinement (``refine.depth_graph``, refine/depthgraph.py)."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest

from lowlight_mapper.geometry import Trajectory, invert_pose, make_pose, so3_exp
from lowlight_mapper.refine.config import RefineConfig
from lowlight_mapper.refine.depthgraph import keyframe_cloud, refine_with_depth_graph, register_pair
from lowlight_mapper.refine.stage import refine_stage
from lowlight_mapper.refine.synthetic import RenderedRGBD, make_synthetic_track


class _Walk:
    """Keyframes on an orbit in the fuse tests' room (floor, walls, crate, cabinet, pillar: ICP is constrained in
    every direction), rendered depth with Kinect-like noise."""

    def __init__(self, n: int = 72):
        from lowlight_mapper.fuse.scene import ArraySequence, default_intrinsics, orbit_poses, room_mesh

        self.intr = default_intrinsics(0.5)
        self.truth = orbit_poses(4 * n)[:n]  # 2.5 deg of turn per keyframe (the VO keyframe spacing of the kitchens)
        self.seq = ArraySequence(room_mesh(), self.truth, self.intr, noise_m=0.0015)
        self.depth = [self.seq[k].depth_m for k in range(n)]
        self.segment = np.zeros(n, np.int64)

    def loader(self, k: int):
        return self.depth[k]


@pytest.fixture(scope="module")
def corner_walk():
    return _Walk()


def _kf_err(poses: np.ndarray, truth: np.ndarray) -> float:
    """RMS keyframe position error after anchoring the first keyframe to the truth (same gauge as the graph)."""
    A = truth[0] @ invert_pose(poses[0])
    P = np.einsum("ij,njk->nik", A, poses)
    return float(np.sqrt(np.mean(np.sum((P[:, :3, 3] - truth[:, :3, 3]) ** 2, 1))))


def _rpe(poses: np.ndarray, truth: np.ndarray) -> float:
    """RMS translation error of the consecutive keyframe motions (m)."""
    a = np.einsum("nij,njk->nik", invert_pose(poses[:-1]), poses[1:])
    b = np.einsum("nij,njk->nik", invert_pose(truth[:-1]), truth[1:])
    return float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, 1))))


def test_depth_refinement_removes_pose_errors(corner_walk):
    """VO with known errors + true depth: a slow drift (which a local method keeps) and every 6th keyframe off by
    2 cm / 0.5 deg: registering each keyframe to its neighbours' depth puts those back (< 30 % of the error),
    lowers the keyframe motion error (RPE), and the held-out depth pairs accept it."""
    w = corner_walk
    rng = np.random.default_rng(0)
    truth = w.truth
    K = len(truth)
    drift = [np.eye(4)]
    for _ in range(1, K):
        drift.append(drift[-1] @ make_pose(so3_exp(np.radians([0.0, 0.05, 0.0])), np.array([0.0, 0.0, 0.002])))
    smooth = np.stack([truth[k] @ drift[k] for k in range(K)])  # what the VO would be without the bad keyframes
    vo = smooth.copy()
    bad = np.arange(3, K - 3, 6)
    for k in bad:
        rv = rng.normal(size=3)
        tv = rng.normal(size=3)
        vo[k] = vo[k] @ make_pose(so3_exp(np.radians(0.5) * rv / np.linalg.norm(rv)), 0.02 * tv / np.linalg.norm(tv))
    cfg = RefineConfig(depth_graph="always")
    out, info = refine_with_depth_graph(cfg, w.intr, vo, w.segment, w.loader)
    assert info["decision"] == "accepted" and info["judged_by"] == "held-out depth pairs"
    assert info["holdout_out_mm2"] < info["holdout_in_mm2"]
    err = lambda P: np.array([np.linalg.norm((invert_pose(smooth[k]) @ P[k])[:3, 3]) for k in bad])  # noqa: E731
    e_vo, e_out = err(vo), err(out)
    np.testing.assert_allclose(e_vo, 0.02, rtol=1e-6)
    assert np.median(e_out) < 0.3 * 0.02, e_out
    assert _rpe(out, smooth) < 0.9 * _rpe(vo, smooth)  # neighbours of a bad keyframe see it in their model (one pass)
    assert _rpe(out, truth) < _rpe(vo, truth)
    out2, info2 = refine_with_depth_graph(dataclasses.replace(cfg, depth_graph_mode="pairs"), w.intr, vo, w.segment,
                                          w.loader)
    assert info2["edges"]["odometry"]["accepted"] >= K - 2
    assert info2["decision"] in ("accepted", "rejected")
    if info2["decision"] == "rejected":
        np.testing.assert_array_equal(out2, vo)


def test_bad_edge_is_rejected(corner_walk):
    """An edge whose ICP has to move far from its start (25 cm off) or whose clouds hardly overlap is an outlier."""
    w = corner_walk
    cfg = RefineConfig()
    a, b = 2, 3
    ca, cb = keyframe_cloud(w.depth[a], w.intr, cfg), keyframe_cloud(w.depth[b], w.intr, cfg)
    T = w.truth
    true_ab = invert_pose(T[a]) @ T[b]
    good = register_pair(ca, cb, true_ab, cfg)
    assert good["ok"] and good["fitness"] > 0.8 and good["change_m"] < 0.01
    off = true_ab @ make_pose(np.eye(3), np.array([0.25, 0.0, 0.0]))
    assert not register_pair(ca, cb, off, cfg)["ok"]
    far = true_ab @ make_pose(so3_exp(np.array([0.0, np.pi / 2, 0.0])), np.zeros(3))  # looking elsewhere
    assert not register_pair(ca, cb, far, cfg)["ok"]
    # in the refinement: a keyframe whose pose is 25 cm off keeps it (rejected registration), the others are refined
    vo = T.copy()
    vo[5] = vo[5] @ make_pose(np.eye(3), np.array([0.0, 0.25, 0.0]))
    out, info = refine_with_depth_graph(RefineConfig(max_step_change_sigmas=100), w.intr, vo, w.segment, w.loader)
    assert info["registrations"]["rejected"] >= 1
    np.testing.assert_allclose(out[5], vo[5])
    # starting at the truth, nothing can get more consistent: the held-out depth pairs reject the (noise) changes
    assert info["decision"] == "rejected" and info["holdout_out_mm2"] >= info["holdout_in_mm2"]
    np.testing.assert_array_equal(out, vo)


def _run(tmp_path, name, syn, seq, frames, **kw):
    out = tmp_path / name
    refine_stage(RefineConfig(loop_closure=False, **kw), seq, frames, syn.data_dir, out)
    return Trajectory.read_tum(out / "trajectory.tum"), json.loads((out / "stats.json").read_text())


@pytest.fixture(scope="module")
def wrong_focal(tmp_path_factory):
    """Track folder of the room with a 3 % wrong focal length: the camera check rejects BA (as on 7-Scenes)."""
    from lowlight_mapper.geometry import Intrinsics

    tmp = tmp_path_factory.mktemp("wf")
    true = Intrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)
    syn = make_synthetic_track(n_frames=90, mode="rgbd", seed=5, laps=0.3, intrinsics=true, drift_trans=0.006)
    # tracks from the true camera, the recording claims a 3 % longer focal; its depth is registered with the claimed
    # camera (as 7-Scenes' depth is registered into the assumed fx = 525), so the depth geometry is consistent
    syn.data.intrinsics = dataclasses.replace(true, fx=true.fx * 1.03, fy=true.fy * 1.03)
    seq = RenderedRGBD(syn, depth_noise_z2=0.001)
    syn.data_dir = syn.write(tmp / "track")
    return syn, seq


def test_stage_auto_refines_where_the_camera_check_rejects(tmp_path, wrong_focal, caplog):
    """``auto``: camera_rejected -> the VO poses are refined with depth and written (trajectory + model agree);
    ``never`` gives the VO poses exactly; monocular / no recording: skipped with a log line."""
    syn, seq = wrong_focal
    from lowlight_mapper.evaluate.ate import ate

    off, st_off = _run(tmp_path, "never", syn, seq, None, depth_graph="never")
    assert st_off["safeguard"]["decision"] == "camera_rejected" and "depth_graph" not in st_off
    np.testing.assert_allclose(off.world_from_cam, Trajectory.read_tum(syn.data_dir / "trajectory.tum").world_from_cam,
                               atol=1e-8)  # the VO kept (TUM text round trip)
    auto, st = _run(tmp_path, "auto", syn, seq, None)
    assert st["depth_graph"]["decision"] == "accepted", st["depth_graph"]
    gt = syn.groundtruth
    e_vo = ate(off, gt, align="se3", max_dt=1e-3).rmse
    e_dg = ate(auto, gt, align="se3", max_dt=1e-3).rmse
    assert e_dg < 1.05 * e_vo, (e_vo, e_dg)  # a local method does not remove this smooth drift, and does no damage
    assert st["depth_graph"]["registrations"]["accepted"] > 0.8 * st["keyframes"]
    import pycolmap

    rec = pycolmap.Reconstruction(str(tmp_path / "auto" / "sparse"))
    k = 5
    img = rec.image(k + 1)
    T = np.linalg.inv(np.vstack([img.cam_from_world().matrix(), [0, 0, 0, 1]]))
    f = int(syn.data.kf_frames[k])
    i = int(np.argmin(np.abs(auto.timestamps - syn.data.frame_timestamp[f])))
    np.testing.assert_allclose(T, auto.world_from_cam[i], atol=1e-6)
    # without the recording: no depth images -> skipped, logged, same as off
    caplog.set_level(logging.INFO, logger="lowlight_mapper.refine.stage")
    nodepth, st2 = _run(tmp_path, "nodepth", syn, None, None)
    assert "depth_graph" not in st2 and any("depth graph: skipped" in r.message for r in caplog.records)
    np.testing.assert_array_equal(nodepth.world_from_cam, off.world_from_cam)


def test_monocular_is_skipped_with_a_log_line(tmp_path, caplog):
    syn = make_synthetic_track(n_frames=60, mode="mono", seed=2, laps=0.3)
    syn.data_dir = syn.write(tmp_path / "track")
    caplog.set_level(logging.INFO, logger="lowlight_mapper.refine.stage")
    _, st = _run(tmp_path, "mono", syn, RenderedRGBD(syn), None, depth_graph="always")
    assert "depth_graph" not in st
    assert any("depth graph: skipped (monocular" in r.message for r in caplog.records)


def test_depth_graph_config_validation():
    for bad in ({"depth_graph": "yes"}, {"depth_graph_mode": "tsdf"}, {"depth_graph_voxel_m": 0},
                {"depth_graph_window": 0}, {"depth_graph_min_fitness": 1.5}, {"depth_graph_max_depth_m": 0.05}):
        with pytest.raises(ValueError):
            RefineConfig(**bad).validate()
    RefineConfig().validate()
    assert RefineConfig().depth_graph == "auto"


@pytest.mark.slow
def test_redkitchen_depth_refinement_lowers_ate(shared_data, tmp_path):
    """Real data: 150 lit redkitchen frames tracked; the camera check rejects BA, the depth refinement
    then lowers ATE below the VO (SE(3) and Sim(3))."""
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.evaluate.ate import ate
    from lowlight_mapper.io.open import open_sequence
    from lowlight_mapper.track.stage import track_stage
    from conftest import need_data

    path = need_data(shared_data, "redkitchen_0000_0499")
    recipe = load_recipe("sevenscenes", ["reader.stop=150"])
    seq = open_sequence(path, recipe)
    track_stage(recipe.track, seq, None, tmp_path / "track")
    refine_stage(recipe.refine, seq, None, tmp_path / "track", tmp_path / "out")
    st = json.loads((tmp_path / "out" / "stats.json").read_text())
    vo = Trajectory.read_tum(tmp_path / "track" / "trajectory.tum")
    ref = Trajectory.read_tum(tmp_path / "out" / "trajectory.tum")
    gt = seq.groundtruth
    assert st["safeguard"]["decision"] == "camera_rejected"
    assert st["depth_graph"]["decision"] == "accepted"
    for align in ("sim3", "se3"):
        assert ate(ref, gt, align=align, max_dt=0.005).rmse < ate(vo, gt, align=align, max_dt=0.005).rmse
    seq.close()
