"""Camera check on a planar walk: fy is the weakly determined focal axis, so the self-calibration needs every point.

Session 8 (docs/notes/refine.md): on the demo site (exact camera, fx = fy = 615) the check's full self-calibration,
thinned to every 2nd point above 30 000 observations, fitted fy anywhere in -0.82 .. +0.94 % over five track seeds
(fx within 0.13 %); with every point -0.29 .. +0.05 %. The reason: with the camera at a constant height turning about
the vertical, scaling fy and the points' heights together changes no projection and no depth; only the pitch / roll
sway and the bob pin fy. These tests rebuild that situation on the synthetic room with a demo-like planar walk.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lowlight_mapper.geometry import Intrinsics, make_pose
from lowlight_mapper.refine import synthetic
from lowlight_mapper.refine.colmap import build_reconstruction, bundle_adjust, virtual_baseline_m
from lowlight_mapper.refine.config import RefineConfig
from lowlight_mapper.refine.safeguard import FULL_FIT_MAX_OBSERVATIONS, _self_calibrate, camera_check

TRUE = Intrinsics(640, 480, 615.0, 615.0, 320.8, 238.7)  # the demo's D435 camera


def _planar_walk(n_frames: int, laps: float = 1.0, radius=(2.2, 1.6), seed: int = 0) -> np.ndarray:
    """The room's ellipse walked like the demo robot: constant height (8 mm bob), pitch -6 deg +- 1.5 deg, yaw sway."""
    rng = np.random.default_rng(seed + 101)
    s = np.linspace(0.0, 2 * np.pi * laps, n_frames)
    ph = rng.uniform(0, 2 * np.pi, 3)
    pos = np.stack([radius[0] * np.cos(s), 0.008 * np.sin(9 * s + ph[0]), radius[1] * np.sin(s)], 1)  # world y: down
    poses = np.zeros((n_frames, 4, 4))
    for i, (si, p) in enumerate(zip(s, pos)):
        yaw = si + np.pi / 2 - 0.9 + 0.05 * np.sin(2 * si + ph[1])
        pitch = -0.105 + 0.026 * np.sin(5 * si + ph[2])
        fwd = np.array([np.cos(yaw) * np.cos(pitch), -np.sin(pitch), np.sin(yaw) * np.cos(pitch)])
        x = np.cross([0.0, 1.0, 0.0], fwd)
        x /= np.linalg.norm(x)
        poses[i] = make_pose(np.stack([x, np.cross(fwd, x), fwd], 1), p)
    return poses


def _model(claimed: Intrinsics, n_frames: int = 360):
    """RGB-D reconstruction (virtual depth camera) of the planar walk at the true poses, bundle-adjusted with the
    ``claimed`` camera; the tracks are projections through the TRUE camera (0.3 px noise, 0.5 % depth noise)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(synthetic, "loop_walk", _planar_walk)
        syn = synthetic.make_synthetic_track(n_frames=n_frames, kf_every=3, mode="rgbd", seed=3, laps=1.0,
                                             intrinsics=TRUE, drift_trans=0.0, drift_rot_deg=0.0, pixel_noise=0.3)
    d, cfg = syn.data, RefineConfig()
    rec, _, _ = build_reconstruction(claimed, d.kf_frames, syn.kf_world_from_cam_gt, d.obs_kf, d.obs_track, d.obs_uv,
                                     d.obs_depth_m, cfg, baseline_m=virtual_baseline_m(claimed, d.obs_depth_m, cfg))
    bundle_adjust(rec, cfg)
    return rec, len(d.kf_frames)


def _cost_with_focal(rec, fx: float, fy: float) -> float:
    """Ceres cost of the BA (poses and points re-fitted, first pose fixed) with both cameras' focals held at fx, fy."""
    import pycolmap

    t = pycolmap.Reconstruction(rec)
    for c in (1, 2):
        p = np.array(t.camera(c).params)
        p[:2] = fx, fy
        t.camera(c).params = p
    cfg = RefineConfig()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.refine_sensor_from_rig = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = cfg.loss_scale_px
    opts.ceres.solver_options.max_num_iterations = 10
    opts.ceres.solver_options.function_tolerance = 1e-6
    opts.ceres.solver_options.num_threads = 1
    conf = pycolmap.BundleAdjustmentConfig()
    reg = sorted(t.reg_image_ids())
    for i in reg:
        conf.add_image(i)
    conf.set_constant_cam_intrinsics(1)
    conf.set_constant_cam_intrinsics(2)
    conf.set_constant_rig_from_world_pose(t.image(reg[0]).frame_id)
    return float(pycolmap.create_default_bundle_adjuster(opts, conf, t).solve().ceres_summary.final_cost)


@pytest.fixture(scope="module")
def planar():
    return _model(TRUE)


def _curvature_ratio(rec) -> float:
    """How much more a 1 % fx error costs the BA than a 1 % fy error (everything else re-fitted)."""
    c0 = _cost_with_focal(rec, 615.0, 615.0)
    return (_cost_with_focal(rec, 615.0 * 1.01, 615.0) - c0) / (_cost_with_focal(rec, 615.0, 615.0 * 1.01) - c0)


def test_fy_is_the_weak_axis_on_a_planar_walk(planar):
    """A 1 % fy error costs the BA ~10x less than a 1 % fx error (poses and points re-fitted) on the planar walk
    (the demo site: ~70x, 4.5 vs 280-330 Ceres cost units on 40 000 observations)."""
    rec, _ = planar
    ratio = _curvature_ratio(rec)
    assert ratio > 6.0, ratio  # measured 9.75


def test_camera_check_fits_every_point_of_a_demo_sized_problem(planar):
    """Above the old 30 000-observation cap the full fit now uses every point (the exact camera is confirmed to
    0.2 %); thinned to every 2nd point, fy moves several times more than fx."""
    rec, K = planar
    n = rec.compute_num_observations()
    assert 30000 < n < FULL_FIT_MAX_OBSERVATIONS, n  # 31 844
    cfg = RefineConfig()
    res = camera_check(cfg, rec, K)
    full = _self_calibrate(cfg, rec, None, 10 ** 9)
    assert (res["fx_fit"], res["fy_fit"]) == full  # no point left out
    assert res["ok"] and res["reason"] == "", res["message"]
    assert max(res["focal_error_pct"]) < 0.2, res["focal_error_pct"]  # measured 0.01 / 0.04 %
    assert max(res["halves_spread_pct"]) < 0.2, res["halves_spread_pct"]  # measured 0.04 / 0.05 %
    thinned = _self_calibrate(cfg, rec, None, 30000)  # every 2nd point: the previous behaviour
    dfx, dfy = abs(thinned[0] - full[0]), abs(thinned[1] - full[1])
    assert dfy > 2.0 * dfx and dfy > 0.05 / 100 * 615.0, (dfx, dfy)  # measured 0.16 vs 0.77 px of focal


def test_a_wrong_focal_is_still_rejected_on_a_planar_walk():
    """Claimed focal 2 % too long (tracks and depth from the true camera): rejected as off; fx finds the truth."""
    rec, K = _model(dataclasses.replace(TRUE, fx=615.0 * 1.02, fy=615.0 * 1.02))
    res = camera_check(RefineConfig(), rec, K)
    assert not res["ok"] and res["reason"] == "off", res["message"]
    assert abs(res["fx_fit"] / 615.0 - 1) < 0.005, res["fx_fit"]  # measured 614.07
    assert res["focal_error_pct"][0] > 1.5  # measured 2.11 / 2.64 %
