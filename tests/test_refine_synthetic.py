"""Refine stage on synthetic track folders with known truth (drift, revisits, VO segments)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lowlight_mapper.errors import InputError
from lowlight_mapper.geometry import Trajectory, invert_pose, umeyama
from lowlight_mapper.io.framestore import FrameStore
from lowlight_mapper.refine.config import RefineConfig
from lowlight_mapper.refine.stage import refine_stage
from lowlight_mapper.refine.synthetic import make_synthetic_track
from lowlight_mapper.refine.trackdir import load_track_dir


def _ate(est: Trajectory, gt: Trajectory, align: str = "sim3"):
    try:
        from lowlight_mapper.evaluate.ate import ate

        r = ate(est, gt, align=align, max_dt=1e-3)
        return r.rmse, r.scale
    except ImportError:  # pragma: no cover - evaluate not built
        common, ia, ib = np.intersect1d(np.round(est.timestamps, 6), np.round(gt.timestamps, 6), return_indices=True)
        s = umeyama(est.positions_xyz[ia], gt.positions_xyz[ib], with_scale=align == "sim3")
        e = s.apply_points(est.positions_xyz[ia]) - gt.positions_xyz[ib]
        return float(np.sqrt((e ** 2).sum(1).mean())), s.s


def _run(tmp_path, name, cfg=None, frames=True, **kw):
    syn = make_synthetic_track(**kw)
    track = syn.write(tmp_path / name / "track", (tmp_path / name / "frames") if frames else None)
    out = tmp_path / name / "refine"
    res = refine_stage(cfg or RefineConfig(), None, FrameStore(tmp_path / name / "frames") if frames else None,
                       track, out)
    return syn, out, res


@pytest.fixture(scope="module")
def rgbd_loop(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("rgbd"), "loop", n_frames=180, mode="rgbd", seed=1)


def test_rgbd_loop_closes_and_keeps_metric_scale(rgbd_loop):
    syn, out, res = rgbd_loop
    gt = syn.groundtruth
    vo_ate, _ = _ate(syn.data.trajectory, gt)
    ref = Trajectory.read_tum(out / "trajectory.tum")
    ref_ate, scale = _ate(ref, gt)
    ref_se3, _ = _ate(ref, gt, "se3")
    assert len(ref) == len(syn.data.trajectory)  # every frame with a VO pose has a refined one
    assert vo_ate > 0.05  # the drift is there ...
    assert ref_ate < 0.015  # ... and the loop closes (target: < 1.5 cm)
    assert ref_ate < 0.25 * vo_ate
    assert abs(scale - 1.0) < 0.01  # metric scale kept (depth residuals)
    assert ref_se3 < 0.02
    stats = json.loads((out / "stats.json").read_text())
    assert stats["loops_found"] >= 3 and res["loops_found"] == stats["loops_found"]
    loops = [l for l in (out / "loops.txt").read_text().splitlines() if l and not l.startswith("#")]
    assert len(loops) == stats["loops_found"]
    K = syn.data.num_keyframes
    for line in loops:  # loops join keyframes far apart in time
        a, b = map(int, line.split()[:2])
        assert b - a >= RefineConfig().loop_min_gap_keyframes and 0 <= a < b < K
    assert stats["reproj_after_px"] < stats["reproj_before_px"]
    assert stats["reproj_model_px"] < 1.0
    g = stats["safeguard"]  # judged against the VO on held-out tracks, and kept
    assert g["decision"] == "accepted" and g["checks"][0]["holdout_refined_px"] < g["checks"][0]["holdout_vo_px"]


def test_loop_closure_reduces_end_point_drift(rgbd_loop):
    syn, out, _ = rgbd_loop
    ref = Trajectory.read_tum(out / "trajectory.tum")
    vo = syn.data.trajectory
    gt = syn.groundtruth.world_from_cam

    def end_drift(traj):  # both trajectories start at the true first pose: no alignment needed
        T = traj.world_from_cam
        return float(np.linalg.norm((gt[0] @ invert_pose(T[0]) @ T[-1])[:3, 3] - gt[-1][:3, 3]))

    assert end_drift(vo) > 0.1
    assert end_drift(ref) < 0.3 * end_drift(vo)
    assert end_drift(ref) < 0.05


def test_model_opens_in_pycolmap(rgbd_loop):
    import pycolmap

    syn, out, _ = rgbd_loop
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    stats = json.loads((out / "stats.json").read_text())
    K = syn.data.num_keyframes
    assert rec.num_images() == K and rec.num_reg_images() == K and rec.num_cameras() == 1
    assert rec.num_points3D() == stats["points"] > 500
    cam = rec.camera(1)
    assert cam.model_name == "PINHOLE" and cam.width == syn.data.intrinsics.width
    k = syn.data.intrinsics
    np.testing.assert_allclose(cam.params[2:], [k.cx, k.cy])  # principal point never refined
    np.testing.assert_allclose(cam.params[:2], [k.fx, k.fy])  # not refined by default
    names = {rec.image(i).name for i in rec.reg_image_ids()}
    assert names == {f"{f:06d}.grey.png" for f in syn.data.kf_frames}
    # keyframe poses in the model are the refined trajectory's at keyframes (world_from_cam <-> cam_from_world)
    ref = Trajectory.read_tum(out / "trajectory.tum")
    t_of = dict(zip(syn.data.frame_index.tolist(), syn.data.frame_timestamp.tolist()))
    for iid in list(rec.reg_image_ids())[:5]:
        img = rec.image(iid)
        t = t_of[int(img.name[:6])]
        T = ref.world_from_cam[np.argmin(abs(ref.timestamps - t))]
        np.testing.assert_allclose(img.projection_center(), T[:3, 3], atol=1e-6)
    assert (out / "sparse.ply").stat().st_size > 1000


def test_rgbd_ba_without_loops_lowers_ate(tmp_path):
    cfg = RefineConfig(loop_closure=False)
    syn, out, res = _run(tmp_path, "ba", cfg, frames=False, n_frames=150, laps=0.8, mode="rgbd", seed=2)
    vo_ate, _ = _ate(syn.data.trajectory, syn.groundtruth)
    ref_ate, scale = _ate(Trajectory.read_tum(out / "trajectory.tum"), syn.groundtruth)
    assert res["loops_found"] == 0
    assert ref_ate < 0.5 * vo_ate
    assert ref_ate < 0.03
    assert abs(scale - 1.0) < 0.01


def test_rgbd_pose_priors_keep_scale(tmp_path):
    cfg = RefineConfig(loop_closure=False, rgbd_scale="priors", prior_position_sigma_m=1.0)
    syn, out, _ = _run(tmp_path, "pri", cfg, frames=False, n_frames=120, laps=0.7, mode="rgbd", seed=3,
                       drift_trans=0.002)
    vo_ate, vo_scale = _ate(syn.data.trajectory, syn.groundtruth)
    ref_ate, scale = _ate(Trajectory.read_tum(out / "trajectory.tum"), syn.groundtruth)
    assert ref_ate < vo_ate
    assert abs(scale - vo_scale) < 0.02  # the priors' (VO's) metric scale


def test_mono_refinement_lowers_ate(tmp_path):
    syn, out, res = _run(tmp_path, "mono", n_frames=150, mode="mono", seed=4)
    vo_ate, _ = _ate(syn.data.trajectory, syn.groundtruth)
    ref_ate, _ = _ate(Trajectory.read_tum(out / "trajectory.tum"), syn.groundtruth)
    assert ref_ate < 0.6 * vo_ate
    assert ref_ate < 0.025
    assert res["loops_found"] >= 3


def test_segments_are_merged(tmp_path):
    syn, out, res = _run(tmp_path, "seg", n_frames=150, mode="rgbd", seed=5, breaks=(75,))
    assert len(np.unique(syn.data.kf_segment)) == 2
    vo_ate, _ = _ate(syn.data.trajectory, syn.groundtruth)
    ref = Trajectory.read_tum(out / "trajectory.tum")
    ref_ate, scale = _ate(ref, syn.groundtruth)
    assert res["segments_merged"] == 1
    assert vo_ate > 0.3  # two VO frames that do not fit
    assert ref_ate < 0.04
    assert abs(scale - 1.0) < 0.02
    assert len(ref) == len(syn.data.trajectory)


def test_disabled_passes_vo_through(tmp_path):
    syn, out, res = _run(tmp_path, "off", RefineConfig(enabled=False), frames=False, n_frames=60, seed=6)
    ref = Trajectory.read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(ref.world_from_cam, syn.data.trajectory.world_from_cam, atol=1e-6)


def test_bad_track_folder_raises(tmp_path):
    with pytest.raises(InputError, match="track folder not found"):
        load_track_dir(tmp_path / "nope")
    syn = make_synthetic_track(n_frames=30, seed=7)
    d = syn.write(tmp_path / "t")
    (d / "tracks.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="tracks.npz"):
        load_track_dir(d)
    syn.write(tmp_path / "t2")
    np.savez(tmp_path / "t2" / "tracks.npz", kf_frames=np.arange(3))
    with pytest.raises(InputError, match="missing arrays"):
        load_track_dir(tmp_path / "t2")


def test_config_validation():
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.errors import ConfigError

    with pytest.raises(ConfigError, match="loss"):
        load_recipe(None, ["refine.loss=l2"])
    with pytest.raises(ConfigError, match="incremental"):
        load_recipe(None, ["refine.incremental=sometimes"])
    assert load_recipe(None, ["refine.rgbd_scale=priors"]).refine.rgbd_scale == "priors"


def test_cli_refine(tmp_path, capsys):
    from lowlight_mapper.cli import main

    syn = make_synthetic_track(n_frames=60, seed=8, laps=0.4)
    track = syn.write(tmp_path / "run" / "20_track")
    out = tmp_path / "run" / "30_refine"
    assert main(["-q", "refine", str(track), "--out", str(out), "--no-loops"]) == 0
    assert "refined" in capsys.readouterr().out
    for f in ("sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin", "sparse.ply", "trajectory.tum",
              "loops.txt", "stats.json"):
        assert (out / f).is_file(), f
    assert not list(out.glob(".*tmp*"))
    assert main(["-q", "refine", str(tmp_path / "missing"), "--out", str(out)]) == 1
    assert "no such track folder" in capsys.readouterr().err


@pytest.mark.slow
def test_300_keyframes_refined(tmp_path):
    """300 keyframes x 200 tracks (the issue's size case): depth mode removes most of the 34 cm VO drift, the
    pose priors hold it.

    Its time is a benchmark figure, not asserted here (it depends on the machine: 4.6-4.9 CPU-s on the Xeon VM
    of sessions 1-4, 11.6 on the AMD EPYC VM of session 5): ``lowlight-mapper bench refine``, row
    "300 kf x 200 tracks"; docs/notes/refine.md.
    """
    syn = make_synthetic_track(n_frames=900, kf_every=3, laps=0.9, mode="rgbd", seed=9, n_points=15000)
    assert syn.data.num_keyframes == 300 and abs(len(syn.data.obs_kf) / 300 - 200) < 5
    track = syn.write(tmp_path / "track")
    vo, _ = _ate(syn.data.trajectory, syn.groundtruth)
    for cfg, gain in ((RefineConfig(loop_closure=False), 0.6), (RefineConfig(loop_closure=False, rgbd_scale="priors"), 1.0)):
        refine_stage(cfg, None, None, track, tmp_path / "out")
        ref, _ = _ate(Trajectory.read_tum(tmp_path / "out" / "trajectory.tum"), syn.groundtruth)
        assert ref < gain * vo  # depth mode removes most of the 34 cm drift; the priors (VO positions) hold it


@pytest.mark.slow
def test_redkitchen_tracked_and_refined(shared_data, tmp_path):
    """Real RGB-D: the track stage's output on 150 kitchen frames, refined: ATE not above VO's (within 5 %), metric scale."""
    from conftest import need_data

    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.io.open import open_sequence
    from lowlight_mapper.track.stage import track_stage

    path = need_data(shared_data, "redkitchen_0000_0499")
    recipe = load_recipe("sevenscenes", ["reader.stop=150"])
    seq = open_sequence(path, recipe)
    track_stage(recipe.track, seq, None, tmp_path / "20_track")
    refine_stage(recipe.refine, seq, None, tmp_path / "20_track", tmp_path / "30_refine")
    vo, _ = _ate(Trajectory.read_tum(tmp_path / "20_track" / "trajectory.tum"), seq.groundtruth)
    ref, scale = _ate(Trajectory.read_tum(tmp_path / "30_refine" / "trajectory.tum"), seq.groundtruth)
    # Not above VO beyond the truth's resolution: KinectFusion poses are good to a few cm only, and with
    # the current tracker refinement moves this 150-frame ATE by +0.3 mm (1.39 -> 1.43 cm; the code
    # before the safeguard gave the same), see docs/notes/refine.md.
    assert ref <= vo * 1.05
    assert ref < 0.02
    assert abs(scale - 1.0) < 0.05


def test_database_for_incremental_mapping(tmp_path):
    import pycolmap

    from lowlight_mapper.refine.incremental import write_database

    syn = make_synthetic_track(n_frames=60, seed=10, laps=0.4)
    d = syn.data
    n_pairs = write_database(tmp_path / "db.db", d, [], min_matches=15)
    db = pycolmap.Database.open(str(tmp_path / "db.db"))
    try:
        assert db.num_images() == d.num_keyframes and db.num_cameras() == 1
        assert db.num_keypoints() == len(d.obs_kf)
        assert db.num_matched_image_pairs() == n_pairs >= d.num_keyframes - 1
        assert db.num_verified_image_pairs() == n_pairs
        m = db.read_matches(1, 2)  # matches of consecutive keyframes are their shared tracks
        k0, k1 = db.read_keypoints(1), db.read_keypoints(2)
        tr0 = d.obs_track[d.obs_kf == 0]
        tr1 = d.obs_track[d.obs_kf == 1]
        assert len(m) == len(np.intersect1d(tr0, tr1))
        assert np.all(tr0[m[:, 0]] == tr1[m[:, 1]])
        assert k0.shape[0] == (d.obs_kf == 0).sum() and k1.shape[0] == (d.obs_kf == 1).sum()
    finally:
        db.close()


@pytest.mark.slow
def test_incremental_mapping_merges_segments(tmp_path):
    syn, out, res = _run(tmp_path, "inc", RefineConfig(incremental="always"), n_frames=180, mode="rgbd", seed=5,
                         breaks=(90,))
    stats = json.loads((out / "stats.json").read_text())
    assert stats["incremental_registered_keyframes"] > 0.8 * syn.data.num_keyframes
    assert res["segments_merged"] == 1
    ref_ate, scale = _ate(Trajectory.read_tum(out / "trajectory.tum"), syn.groundtruth)
    assert ref_ate < 0.04 and abs(scale - 1) < 0.02


def test_loop_features_described_ahead_change_nothing(tmp_path, monkeypatch, caplog):
    """The worker thread that describes keyframes ahead of loop detection gives the same model, byte for byte."""
    import logging
    import os

    syn = make_synthetic_track(n_frames=180, mode="rgbd", seed=1)
    track = syn.write(tmp_path / "track", tmp_path / "frames")
    with caplog.at_level(logging.DEBUG, logger="lowlight_mapper.refine.loops"):
        res_a = refine_stage(RefineConfig(), None, FrameStore(tmp_path / "frames"), track, tmp_path / "ahead")
    ahead = [r.getMessage() for r in caplog.records if "came from the worker thread" in r.getMessage()]
    assert ahead, "the prefetch did not run"
    used = int(ahead[0].split()[2])
    assert used >= 5
    monkeypatch.setattr(os, "cpu_count", lambda: 1)  # one core: no worker, every keyframe described in turn
    res_b = refine_stage(RefineConfig(), None, FrameStore(tmp_path / "frames"), track, tmp_path / "inline")
    assert res_a["loops_found"] == res_b["loops_found"] and res_a["loops_found"] >= 3
    for f in ("trajectory.tum", "loops.txt", "sparse/images.bin", "sparse/points3D.bin", "sparse.ply"):
        assert (tmp_path / "ahead" / f).read_bytes() == (tmp_path / "inline" / f).read_bytes(), f


def test_incremental_mapper_skipped_when_nothing_links_the_segments(monkeypatch):
    """The mapper's database holds KLT and loop matches only: when no track spans two segments (the front end
    restarts its tracks after a loss) and no loop joins them, the mapper cannot join them either, and is not run
    (a 2-segment monocular video spent 30 s in it for nothing)."""
    import dataclasses

    from lowlight_mapper.refine import incremental

    syn = make_synthetic_track(n_frames=150, mode="rgbd", seed=5, breaks=(75,))
    data = syn.data
    assert incremental._segments_linked(data, [])  # the generator keeps tracks alive across the break
    second = data.kf_segment[data.obs_kf] == data.kf_segment.max()
    cut = dataclasses.replace(data, obs_track=np.where(second, data.obs_track + 10 ** 6, data.obs_track))
    assert not incremental._segments_linked(cut, [])
    calls = []
    monkeypatch.setattr(incremental, "incremental_mapping_merge", lambda *a, **k: calls.append(1) or ({}, 0, {}))
    _, info, _ = incremental.merge_segments(RefineConfig(), cut, cut.kf_world_from_cam, None, None)
    assert calls == [] and info["incremental"].startswith("skipped")
    assert info["segments_unconnected"] == 1
    incremental.merge_segments(RefineConfig(incremental="always"), cut, cut.kf_world_from_cam, None, None)
    assert calls == [1]  # asked for, it still runs
    incremental.merge_segments(RefineConfig(), data, data.kf_world_from_cam, None, None)
    assert calls == [1, 1]  # linked by tracks: it runs
