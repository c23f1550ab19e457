"""Refine stage: determinism, the never-worse-than-VO safeguard, loop candidate gating (issue 6)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lowlight_mapper.geometry import Trajectory, invert_pose
from lowlight_mapper.io.framestore import FrameStore
from lowlight_mapper.refine.config import RefineConfig
from lowlight_mapper.refine.loops import Loop, loop_candidate_pairs
from lowlight_mapper.refine.safeguard import camera_decision, holdout_mask, judge, step_changes, track_consistency
from lowlight_mapper.refine.stage import refine_stage
from lowlight_mapper.refine.synthetic import make_synthetic_track


def _ate(est: Trajectory, gt: Trajectory) -> float:
    from lowlight_mapper.evaluate.ate import ate

    return ate(est, gt, align="sim3", max_dt=1e-3).rmse


def test_two_runs_give_the_same_trajectory(tmp_path):
    """Default settings are deterministic: same track folder in, bit-identical poses and model out."""
    syn = make_synthetic_track(n_frames=120, mode="rgbd", seed=11, laps=1.1)
    track = syn.write(tmp_path / "track", tmp_path / "frames")
    outs = []
    for i in range(2):
        out = tmp_path / f"out{i}"
        refine_stage(RefineConfig(), None, FrameStore(tmp_path / "frames"), track, out)
        outs.append(out)
    a, b = (Trajectory.read_tum(o / "trajectory.tum") for o in outs)
    np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)
    sa, sb = (json.loads((o / "stats.json").read_text()) for o in outs)
    assert sa["loops_found"] == sb["loops_found"] >= 1  # the loop path ran (it has RANSAC in it)
    assert sa["points"] == sb["points"] and sa["reproj_after_px"] == sb["reproj_after_px"]
    assert (outs[0] / "loops.txt").read_text() == (outs[1] / "loops.txt").read_text()
    assert RefineConfig().threads == 1


def test_holdout_mask_is_a_fixed_share_of_whole_tracks():
    tracks = np.repeat(np.arange(4000), 3)
    m = holdout_mask(tracks, 0.05)
    assert 0.035 < m.mean() < 0.065
    held = np.unique(tracks[m])
    assert np.all(m[np.isin(tracks, held)])  # a track is held out with all its observations
    np.testing.assert_array_equal(m, holdout_mask(tracks, 0.05))
    assert not holdout_mask(tracks, 0.0).any()


def test_track_consistency_prefers_true_poses():
    """The held-out measure sees drift: tracks fit the true poses better than the drifted VO."""
    syn = make_synthetic_track(n_frames=150, mode="rgbd", seed=12, laps=0.8, drift_trans=0.008)
    d = syn.data
    cfg = RefineConfig()
    obs = (d.obs_kf, d.obs_track, d.obs_uv, d.obs_depth_m)
    true = track_consistency(d.intrinsics, syn.kf_world_from_cam_gt, *obs, cfg)
    vo = track_consistency(d.intrinsics, d.kf_world_from_cam, *obs, cfg)
    assert true["tracks"] > 1000
    assert true["rms_px"] < 0.9 * vo["rms_px"]
    assert true["inlier_share"] >= vo["inlier_share"]


def test_judge_rejects_a_torn_trajectory():
    syn = make_synthetic_track(n_frames=90, mode="rgbd", seed=13, laps=0.5)
    d = syn.data
    cfg = RefineConfig()
    ok = judge(cfg, d.intrinsics, d.kf_world_from_cam, d.kf_world_from_cam.copy(), d.kf_segment, None)
    assert ok["ok"] and ok["steps_beyond_limit"] == 0 and ok["step_change_max_m"] < 1e-9
    torn = d.kf_world_from_cam.copy()
    torn[15:, :3, 3] += [0.3, 0.0, 0.0]  # every keyframe from 15 on jumps 30 cm
    dt, _ = step_changes(torn, d.kf_world_from_cam, d.kf_segment)
    assert np.argmax(dt) == 14 and dt.max() == pytest.approx(0.3, abs=0.02)
    bad = judge(cfg, d.intrinsics, d.kf_world_from_cam, torn, d.kf_segment, None)
    assert not bad["ok"] and bad["steps_beyond_limit"] == 1 and "step" in bad["reasons"][0]


def _fake_loop(syn, a: int, b: int, n: int = 80) -> Loop:
    """A wrong revisit: keyframe b claimed to stand where keyframe a stands (same rotation as now)."""
    d = syn.data
    rng = np.random.default_rng(0)
    T = d.kf_world_from_cam
    a_from_b = invert_pose(T[a]) @ T[b]
    a_from_b[:3, 3] = 0.0
    uv_a = np.stack([rng.uniform(20, d.intrinsics.width - 20, n), rng.uniform(20, d.intrinsics.height - 20, n)], 1)
    depth = np.full(n, 2.0)
    Xa = d.intrinsics.backproject(uv_a, depth)
    b_from_a = invert_pose(a_from_b)
    uv_b = d.intrinsics.project(Xa @ b_from_a[:3, :3].T + b_from_a[:3, 3])
    return Loop(a, b, n, 0.9, a_from_b, uv_a, uv_b, depth, depth_is_measured=False)


def test_wrong_loop_is_rejected_and_refinement_kept_without_it(tmp_path, monkeypatch):
    import lowlight_mapper.refine.stage as stage

    syn = make_synthetic_track(n_frames=150, mode="rgbd", seed=14, laps=0.55)  # no real revisit
    track = syn.write(tmp_path / "track", tmp_path / "frames")
    K = syn.data.num_keyframes
    centres = syn.data.kf_world_from_cam[:, :3, 3]
    assert np.linalg.norm(centres[0] - centres[K - 1]) > 1.0  # the fake loop claims > 1 m is 0 m
    monkeypatch.setattr(stage, "detect_loops", lambda *a, **k: [_fake_loop(syn, 0, K - 1)])
    out = tmp_path / "out"
    refine_stage(RefineConfig(), None, FrameStore(tmp_path / "frames"), track, out)
    st = json.loads((out / "stats.json").read_text())
    g = st["safeguard"]
    assert g["decision"] == "loops_rejected" and g["loops_rejected"] == 1
    assert not g["checks"][0]["ok"] and g["checks"][1]["ok"]
    assert st["loops_found"] == 0
    assert (out / "loops.txt").read_text().count("\n") == 1  # header only
    monkeypatch.undo()
    ref = _ate(Trajectory.read_tum(out / "trajectory.tum"), syn.groundtruth)
    refine_stage(RefineConfig(loop_closure=False), None, None, track, tmp_path / "noloop")
    noloop = _ate(Trajectory.read_tum(tmp_path / "noloop" / "trajectory.tum"), syn.groundtruth)
    vo = _ate(syn.data.trajectory, syn.groundtruth)
    assert ref == pytest.approx(noloop, rel=1e-6)  # what was kept is the BA without the loop
    assert ref < vo


def test_safeguard_off_lets_the_wrong_loop_through(tmp_path, monkeypatch):
    """The counter-check: without the safeguard, the same wrong loop bends the walk (and ATE rises)."""
    import lowlight_mapper.refine.stage as stage

    syn = make_synthetic_track(n_frames=150, mode="rgbd", seed=14, laps=0.55)
    track = syn.write(tmp_path / "track", tmp_path / "frames")
    K = syn.data.num_keyframes
    monkeypatch.setattr(stage, "detect_loops", lambda *a, **k: [_fake_loop(syn, 0, K - 1)])
    refine_stage(RefineConfig(safeguard=False), None, FrameStore(tmp_path / "frames"), track, tmp_path / "out")
    st = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert "safeguard" not in st and st["loops_found"] == 1
    bent = _ate(Trajectory.read_tum(tmp_path / "out" / "trajectory.tum"), syn.groundtruth)
    assert bent > 2 * _ate(syn.data.trajectory, syn.groundtruth)


def test_loop_candidates_are_gated_by_pose():
    # a straight walk: nothing is ever revisited
    K = 60
    line = np.tile(np.eye(4), (K, 1, 1))
    line[:, 0, 3] = np.arange(K) * 0.1
    seg = np.zeros(K, np.int64)
    assert sum(len(c) for c in loop_candidate_pairs(line, seg, 15, radius=0.5)) == 0
    assert sum(len(c) for c in loop_candidate_pairs(line, seg, 15, radius=None)) == sum(max(0, b - 14) for b in range(K))
    # a circle walked 1.25 times: candidates only where the walk comes back, and facing the same way
    ang = np.linspace(0, 2.5 * np.pi, K)
    circ = np.tile(np.eye(4), (K, 1, 1))
    for k, t in enumerate(ang):
        c, s = np.cos(t), np.sin(t)
        circ[k, :3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # optical axis turns with the walk
        circ[k, :3, 3] = [2 * np.sin(t), 0, 2 * np.cos(t)]
    cands = loop_candidate_pairs(circ, seg, 15, radius=0.8, drift_fraction=0.0)
    pairs = [(int(a), b) for b, c in enumerate(cands) for a in c]
    assert pairs and all(abs(((ang[b] - ang[a]) + np.pi) % (2 * np.pi) - np.pi) < 0.5 for a, b in pairs)
    assert min(b for _, b in pairs) > K * 0.7  # only the end of the walk (past 1.75 pi) finds the start
    # another segment is always a candidate (its poses say nothing about where it is)
    seg2 = (np.arange(K) >= 30).astype(np.int64)
    c2 = loop_candidate_pairs(line, seg2, 15, radius=0.5)
    assert set(c2[40].tolist()) == set(range(30))


def test_sparse_cloud_has_grey_colours(tmp_path):
    import pycolmap

    syn = make_synthetic_track(n_frames=60, mode="rgbd", seed=15, laps=0.4)
    track = syn.write(tmp_path / "track", tmp_path / "frames")
    refine_stage(RefineConfig(loop_closure=False), None, FrameStore(tmp_path / "frames"), track, tmp_path / "out")
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse"))
    cols = np.array([rec.point3D(p).color for p in rec.point3D_ids()])
    st = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert st["points_coloured"] == rec.num_points3D() == len(cols) > 100
    assert np.all(cols[:, 0] == cols[:, 1]) and cols.mean() > 20 and cols.std() > 5  # grey, from the texture


def test_camera_check_keeps_the_vo_when_the_focal_length_is_off(tmp_path):
    """A track folder whose camera is 3 % off in focal length (the tracks were made with the true one):
    the self-calibration check sees it, keeps the VO poses and reports the focal the data prefer;
    with the true camera the check passes and the refinement is kept."""
    import dataclasses

    from lowlight_mapper.refine.trackdir import write_track_dir

    syn = make_synthetic_track(n_frames=150, mode="rgbd", seed=5, laps=0.8, drift_trans=0.006)
    true = syn.data.intrinsics
    good_dir = syn.write(tmp_path / "good")
    wrong = dataclasses.replace(true, fx=true.fx * 1.03, fy=true.fy * 1.03)
    bad_dir = write_track_dir(dataclasses.replace(syn.data, intrinsics=wrong), tmp_path / "bad")
    cfg = RefineConfig(loop_closure=False)
    refine_stage(cfg, None, None, good_dir, tmp_path / "out_good")
    refine_stage(cfg, None, None, bad_dir, tmp_path / "out_bad")
    sg = json.loads((tmp_path / "out_good" / "stats.json").read_text())["safeguard"]
    sb = json.loads((tmp_path / "out_bad" / "stats.json").read_text())["safeguard"]
    assert sg["decision"] == "accepted" and sg["camera"]["ok"]
    assert sg["camera"]["border_shift_px"] < sg["camera"]["limit_px"]
    assert sb["decision"] == "camera_rejected" and not sb["camera"]["ok"]
    assert sb["camera"]["border_shift_px"] > 2 * sb["camera"]["limit_px"]
    assert sb["camera"]["fx_fit"] == pytest.approx(true.fx, rel=0.01)  # the data's focal, not the given one
    vo = syn.data.trajectory
    kept = Trajectory.read_tum(tmp_path / "out_bad" / "trajectory.tum")
    np.testing.assert_allclose(kept.world_from_cam, vo.world_from_cam, atol=1e-9)
    good = Trajectory.read_tum(tmp_path / "out_good" / "trajectory.tum")
    assert _ate(good, syn.groundtruth) < 0.6 * _ate(vo, syn.groundtruth)
    # switched off, the BA runs on the wrong camera
    refine_stage(dataclasses.replace(cfg, camera_check=False), None, None, bad_dir, tmp_path / "out_off")
    assert json.loads((tmp_path / "out_off" / "stats.json").read_text())["safeguard"]["decision"] != "camera_rejected"
    with pytest.raises(ValueError):
        RefineConfig(camera_check_sigmas=0).validate()
    with pytest.raises(ValueError):
        RefineConfig(camera_check_tolerance=-0.01).validate()


def test_camera_check_accepts_a_small_self_calibration_bias(tmp_path):
    """A camera 0.5 % off (the size of the self-calibration's own bias on exactly known synthetic cameras, e.g. the
    demo site at enhancer downscale 16) is within the 1 % tolerance: the BA is kept and lowers ATE, although the
    shift at the image border is beyond 3 x the tracks' noise (the session-3 rule rejected such cameras)."""
    import dataclasses

    from lowlight_mapper.geometry import Intrinsics
    from lowlight_mapper.refine.trackdir import write_track_dir

    true = Intrinsics(640, 480, 520.0, 520.0, 319.5, 239.5)
    syn = make_synthetic_track(n_frames=150, mode="rgbd", seed=5, laps=0.8, drift_trans=0.006, intrinsics=true,
                               pixel_noise=0.3)
    off = dataclasses.replace(true, fx=true.fx * 1.005, fy=true.fy * 1.005)
    track = write_track_dir(dataclasses.replace(syn.data, intrinsics=off), tmp_path / "track")
    refine_stage(RefineConfig(loop_closure=False), None, None, track, tmp_path / "out")
    sg = json.loads((tmp_path / "out" / "stats.json").read_text())["safeguard"]
    cam = sg["camera"]
    assert sg["decision"] == "accepted" and cam["ok"], cam
    assert 0.3 < max(cam["focal_error_pct"]) < 0.8, cam  # the data see the 0.5 %
    assert cam["border_shift_px"] > 3 * cam["noise_px"], cam  # ... beyond the noise: the old rule would reject
    assert len(cam["halves_spread_pct"]) == 2 and max(cam["halves_spread_pct"]) < 1.0, cam  # the split test ran
    good = Trajectory.read_tum(tmp_path / "out" / "trajectory.tum")
    assert _ate(good, syn.groundtruth) < 0.8 * _ate(syn.data.trajectory, syn.groundtruth)


def test_camera_decision_rule():
    """The rule on the numbers measured on the benchmark sequences (docs/notes/refine.md, session 4b)."""
    cfg = RefineConfig()
    f0 = (525.0, 525.0)
    # 500 lit kitchen frames: 1.1 / 2.0 % off -> rejected as off
    d = camera_decision(cfg, 640, 480, f0, (530.8, 535.4), 0.346)
    assert not d["ok"] and d["reason"] == "off" and d["limit_pct"] == [1.0, 1.0]
    # 150 lit frames: the full fit passes (0.3 / 0.5 %), the halves disagree (fx -1.2 % vs +1.5 %): undetermined
    d = camera_decision(cfg, 640, 480, f0, (523.2, 527.7), 0.332, halves=((518.6, 526.6), (533.1, 524.0)))
    assert not d["ok"] and d["reason"] == "undetermined" and d["halves_spread_pct"][0] > 1.0
    assert camera_decision(cfg, 640, 480, f0, (523.2, 527.7), 0.332)["ok"]  # without the split it would pass
    # demo site at downscale 16, exact camera 615: 0.1 / 0.5 % -> accepted; the old rule (3 sigma only) rejected it
    f0 = (615.0, 615.0)
    d = camera_decision(cfg, 640, 480, f0, (614.4, 612.0), 0.274, halves=((614.1, 611.2), (616.0, 614.3)))
    assert d["ok"] and d["reason"] == ""
    assert not camera_decision(RefineConfig(camera_check_tolerance=0.0), 640, 480, f0, (614.4, 612.0), 0.274)["ok"]
    # noisy tracks on a small image: the noise floor (3 x 1.0 px at 120 px half height = 2.5 %) decides
    d = camera_decision(cfg, 320, 240, (260.0, 260.0), (260.0, 264.0), 1.0)
    assert d["ok"] and d["limit_pct"][1] == pytest.approx(2.5)
    # a failed trial (nan) cannot reject
    assert camera_decision(cfg, 640, 480, f0, (float("nan"), 615.0), 0.3)["ok"]
