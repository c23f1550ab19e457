"""ATE / RPE: agreement with evo on real trajectories, invariance, the ``eval`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import need_data
from lowlight_mapper.cli import main
from lowlight_mapper.errors import InputError
from lowlight_mapper.evaluate.ate import ate, rpe
from lowlight_mapper.geometry import Sim3, Trajectory, make_pose, so3_exp


def _random_traj(n=200, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    p = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    T = np.stack([make_pose(so3_exp(rng.normal(size=3) * 0.5), p[i]) for i in range(n)])
    return Trajectory(t, T)


def _random_sim3(rng, scale=True):
    return Sim3(float(rng.uniform(0.2, 5.0)) if scale else 1.0, so3_exp(rng.normal(size=3) * 2), rng.normal(size=3) * 10)


@pytest.mark.parametrize("seed", range(5))
def test_random_sim3_aligns_back_to_zero(seed):
    rng = np.random.default_rng(seed)
    gt = _random_traj(seed=seed)
    S = _random_sim3(rng)
    est = gt.transformed(S)
    r = ate(est, gt, align="sim3")
    assert r.rmse < 1e-9 and r.max < 1e-9 and r.n_matched == len(gt)
    assert r.scale == pytest.approx(1 / S.s, rel=1e-9)
    np.testing.assert_allclose(r.alignment.matrix(), S.inverse().matrix(), atol=1e-8)
    assert rpe(est, gt, align="sim3").trans_rmse < 1e-9
    assert rpe(est, gt, align="sim3").rot_rmse_deg < 1e-5
    # rigid motion: se3 enough; with a scale se3 must fail
    R = _random_sim3(rng, scale=False)
    assert ate(gt.transformed(R), gt, align="se3").rmse < 1e-9
    assert ate(est, gt, align="se3").rmse > 1e-3
    assert ate(est, gt, align="none").rmse > 1e-3


def test_known_errors_and_stats():
    gt = _random_traj(50)
    est = Trajectory(gt.timestamps + 0.001, gt.world_from_cam.copy())
    off = np.zeros(50)
    off[10] = 0.3
    est.world_from_cam[:, 0, 3] += off
    r = ate(est, gt, align="none")
    assert r.n_matched == 50 and r.max == pytest.approx(0.3) and r.min == 0.0
    assert r.rmse == pytest.approx(np.sqrt(0.09 / 50)) and r["median"] == 0.0
    # RPE: the 0.3 m jump appears in two consecutive pairs
    rr = rpe(est, gt, delta=1, align="none")
    assert rr.n_pairs == 49 and np.sum(rr.trans_errors > 0.1) == 2
    assert rpe(est, gt, delta=5, align="none").n_pairs == 9
    assert rpe(est, gt, delta=5, align="none", all_pairs=True).n_pairs == 45
    with pytest.raises(InputError, match="within"):
        ate(Trajectory(gt.timestamps + 100, gt.world_from_cam), gt)


def test_rpe_by_distance():
    n = 101
    T = np.stack([make_pose(t=[0.01 * i, 0, 0]) for i in range(n)])
    gt = Trajectory(np.arange(n) * 0.1, T)
    est = Trajectory(gt.timestamps, T.copy())
    est.world_from_cam[:, 0, 3] *= 1.1  # 10 % too long
    r = rpe(est, gt, delta=0.1, unit="m", align="none")
    assert r.n_pairs == 10
    np.testing.assert_allclose(r.trans_errors, 0.01, atol=1e-9)


def _evo_reference(est_p, gt_p, correct_scale, max_diff):
    evo = pytest.importorskip("evo")  # noqa: F841  (GPL: test-only, optional)
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(gt_p))
    est = file_interface.read_tum_trajectory_file(str(est_p))
    ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff)
    est.align(ref, correct_scale=correct_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out = {"ate": ape.get_all_statistics(), "n": len(est.timestamps)}
    for rel, key in ((metrics.PoseRelation.translation_part, "rpe_t"), (metrics.PoseRelation.rotation_angle_deg, "rpe_r")):
        m = metrics.RPE(rel, delta=10, delta_unit=metrics.Unit.frames)
        m.process_data((ref, est))
        out[key] = m.get_all_statistics()
    return out


@pytest.mark.parametrize("case", [
    ("euroc_estimates/MH_01_vio_mono_estimate.txt", "euroc_groundtruth/MH_01_easy.txt", "sim3"),
    ("euroc_estimates/MH_03_vio_mono_estimate.txt", "euroc_groundtruth/MH_03_medium.txt", "sim3"),
    ("tum_fr1_xyz/freiburg1_xyz-rgbdslam.txt", "tum_fr1_xyz/freiburg1_xyz-groundtruth.txt", "se3"),
    ("tum_fr1_xyz/freiburg1_xyz-ORB_kf_mono.txt", "tum_fr1_xyz/freiburg1_xyz-groundtruth.txt", "sim3"),
])
def test_agrees_with_evo(shared_data, case):
    est_rel, gt_rel, align = case
    est_p = need_data(shared_data, "trajectories/" + est_rel)
    gt_p = need_data(shared_data, "trajectories/" + gt_rel)
    ref = _evo_reference(est_p, gt_p, align == "sim3", 0.01)
    est, gt = Trajectory.read_tum(est_p), Trajectory.read_tum(gt_p)
    r = ate(est, gt, align=align, max_dt=0.01)
    assert r.n_matched == ref["n"]
    for k in ("rmse", "mean", "median", "std", "min", "max"):
        assert r[k] == pytest.approx(ref["ate"][k], abs=1e-4), k
    assert abs(r.rmse - ref["ate"]["rmse"]) < 1e-9  # in fact identical
    rr = rpe(est, gt, delta=10, align=align, max_dt=0.01)
    assert rr.trans["rmse"] == pytest.approx(ref["rpe_t"]["rmse"], abs=1e-6)
    assert rr.rot["rmse"] == pytest.approx(ref["rpe_r"]["rmse"], abs=1e-6)


def test_mh01_numbers(shared_data):
    """Pinned against evo_ape tum MH_01_easy.txt MH_01_vio_mono_estimate.txt -as (0.1191 m)."""
    est = Trajectory.read_tum(need_data(shared_data, "trajectories/euroc_estimates/MH_01_vio_mono_estimate.txt"))
    gt = Trajectory.read_tum(need_data(shared_data, "trajectories/euroc_groundtruth/MH_01_easy.txt"))
    r = ate(est, gt, align="sim3", max_dt=0.01)
    assert 0.10 < r.rmse < 0.14 and 1.0 < r.scale < 1.08
    assert ate(est, gt, align="se3", max_dt=0.01).rmse > r.rmse


def test_eval_cli_table_and_json(tmp_path, capsys):
    import logging

    gt = _random_traj(100)
    S = Sim3(2.0, so3_exp([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0]))
    gt.write_tum(tmp_path / "gt.tum")
    gt.transformed(S).write_tum(tmp_path / "est.tum")
    rc = main(["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--align", "sim3",
               "--json", str(tmp_path / "m.json")])
    out = capsys.readouterr().out
    logging.getLogger("lowlight_mapper").handlers[:] = []
    assert rc == 0 and "ATE [m]" in out and "RPE [deg]" in out and "scale 0.500000" in out
    d = json.loads((tmp_path / "m.json").read_text())
    assert d["ate"]["n_matched"] == 100 and d["ate"]["rmse"] < 1e-6 and d["ate"]["scale"] == pytest.approx(0.5)
    rc = main(["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--align", "se3", "--json", "-",
               "--plot", str(tmp_path / "ate.png")])
    d = json.loads(capsys.readouterr().out)
    logging.getLogger("lowlight_mapper").handlers[:] = []
    assert rc == 0 and d["ate"]["rmse"] > 0.01 and d["align"] == "se3"
    import cv2

    img = cv2.imread(str(tmp_path / "ate.png"))
    assert img is not None and img.shape[1] > 800 and img.std() > 5  # a real figure, not a blank
    assert not list(tmp_path.glob("*.tmp*"))
    # a run directory as EST: the highest-numbered stage's trajectory.tum
    run = tmp_path / "run"
    (run / "20_track").mkdir(parents=True)
    (run / "30_refine").mkdir()
    gt.transformed(S).write_tum(run / "20_track" / "trajectory.tum")
    gt.write_tum(run / "30_refine" / "trajectory.tum")
    rc = main(["eval", str(run), str(tmp_path / "gt.tum"), "--align", "none", "--json", "-"])
    d = json.loads(capsys.readouterr().out)
    logging.getLogger("lowlight_mapper").handlers[:] = []
    assert rc == 0 and d["est"].endswith("30_refine/trajectory.tum") and d["ate"]["rmse"] < 1e-8


def test_eval_against_recording_groundtruth(shared_data, tmp_path, capsys):
    import logging

    root = need_data(shared_data, "euroc_v1_01_first50")
    from lowlight_mapper.io import open_sequence

    seq = open_sequence(root)
    seq.groundtruth.write_tum(tmp_path / "est.tum")
    rc = main(["eval", str(tmp_path / "est.tum"), str(root), "--align", "se3", "--json", "-"])
    d = json.loads(capsys.readouterr().out)
    logging.getLogger("lowlight_mapper").handlers[:] = []
    assert rc == 0 and d["ate"]["n_matched"] == 50 and d["ate"]["rmse"] < 1e-6


def test_eval_against_tum_folder_and_bag_sidecar(tmp_path, capsys):
    """GT given as a recording: a TUM folder (its groundtruth.txt) and a bag (its sidecar)."""
    import logging

    from lowlight_mapper.geometry import Intrinsics
    from lowlight_mapper.io.base import Frame
    from lowlight_mapper.io.write import write_sequence

    K = Intrinsics(16, 12, 10.0, 10.0, 7.5, 5.5)
    gt = _random_traj(20)
    frames = [Frame(i, float(t), K, color_u8=np.zeros((12, 16, 3), np.uint8), depth_m=np.ones((12, 16), np.float32))
              for i, t in enumerate(gt.timestamps)]
    write_sequence(frames, tmp_path / "tum", "tum", K, groundtruth=gt)
    write_sequence(frames, tmp_path / "s.bag", "bag", K, groundtruth=gt)
    gt.write_tum(tmp_path / "est.tum")
    for target in (tmp_path / "tum", tmp_path / "s.bag"):
        rc = main(["eval", str(tmp_path / "est.tum"), str(target), "--align", "none", "--json", "-"])
        d = json.loads(capsys.readouterr().out)
        logging.getLogger("lowlight_mapper").handlers[:] = []
        assert rc == 0 and d["ate"]["n_matched"] == 20 and d["ate"]["rmse"] < 1e-8, target
