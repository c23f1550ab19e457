"""Never worse than VO: checks that a refinement is trustworthy before the stage keeps it.

Bundle adjustment minimises its own cost, so its cost cannot tell whether it helped. Two checks
that BA does not optimise:

* **Held-out tracks.** A deterministic share of the KLT tracks (``cfg.holdout_fraction``, chosen
  by a hash of the track id) is kept out of the bundle adjustment. After it, each held-out track
  gets a point from the poses being judged (mean of its back-projected depths, RGB-D; multi-view
  DLT otherwise) and its observations' reprojection errors, truncated at
  ``cfg.max_reproj_error_px`` so a few gross outliers cannot decide, are averaged. The refined
  poses must explain these unseen tracks at least as well as the VO poses did (within
  ``cfg.holdout_tolerance``); a wrong loop closure or a BA pulled by bad observations bends the
  walk and fails here.
* **Step changes.** Consecutive keyframes' relative motion after refinement is compared with the
  VO's. The VO's own uncertainty per step is the pose graph's odometry sigma (``pgo_sigma_m``,
  ``pgo_sigma_deg``); a step changed by more than ``cfg.max_step_change_sigmas`` of it means the
  refinement tore the trajectory somewhere (drift correction spreads over many steps and stays far
  below that).

* **Camera model** (RGB-D, :func:`camera_check`). Bundle adjustment over long keyframe baselines
  is only as good as the camera model; the VO, which registers each frame to nearby keyframes
  with dense depth, is much less sensitive to a wrong focal length. After BA the focal lengths are
  freed once (a short self-calibration BA on a copy). If the data move them so far that a point at
  the image border shifts by more than ``cfg.camera_check_sigmas`` times the tracks' own noise
  (robust spread of the reprojection residuals), the model is rejected and the VO poses are kept
  (``camera_rejected``; the focal lengths the data prefer are in ``stats.json``). Measured: the
  7-Scenes kitchen with the conventional fx = 525 asks for 530-537 (3-6 px at the border, noise
  0.4 px) and BA there raised ATE on every variant (lit, dark, dim-to-dark; 0.04-0.9 cm); the
  synthetic recordings, whose intrinsics are exact, move by under 1 px and BA lowers ATE there.

:func:`judge` compares, the stage acts: a refinement with loops that fails is redone without
them; one without loops that fails leaves the VO poses in place. The verdict and the numbers go to
``stats.json`` (``safeguard``).
"""

from __future__ import annotations

import logging

import numpy as np

from ..geometry import Intrinsics, invert_pose, so3_log
from .config import RefineConfig

log = logging.getLogger(__name__)


def holdout_mask(obs_track: np.ndarray, fraction: float) -> np.ndarray:
    """(M,) bool: observations of the held-out tracks (a fixed hash of the track id, so runs agree)."""
    if fraction <= 0 or len(obs_track) == 0:
        return np.zeros(len(obs_track), bool)
    h = (obs_track.astype(np.uint64) * np.uint64(2654435761)) % np.uint64(2 ** 32)
    return h.astype(np.float64) / 2.0 ** 32 < fraction


def track_consistency(intr: Intrinsics, kf_world_from_cam: np.ndarray, obs_kf: np.ndarray, obs_track: np.ndarray,
                      obs_uv: np.ndarray, obs_depth_m: np.ndarray, cfg: RefineConfig) -> dict:
    """How well poses explain tracks: truncated RMS reprojection error (px) of points made from those poses.

    Every track with >= 2 keyframes gets one point (mean of its back-projected depths where it has
    depth, else a multi-view DLT); no observation is dropped, errors are truncated at
    ``cfg.max_reproj_error_px``. Returns ``{"rms_px", "inlier_share", "tracks", "observations"}``.
    """
    from .colmap import _project, dlt_grouped_tracks

    out = {"rms_px": float("nan"), "inlier_share": float("nan"), "tracks": 0, "observations": 0}
    if len(obs_kf) == 0:
        return out
    K = len(kf_world_from_cam)
    _, first = np.unique(obs_track * (K + 1) + obs_kf, return_index=True)
    sel = np.sort(first)
    sel = sel[np.lexsort((obs_kf[sel], obs_track[sel]))]
    tids, inv = np.unique(obs_track[sel], return_inverse=True)
    n_obs = np.bincount(inv, minlength=len(tids))
    use = n_obs[inv] >= 2
    sel, inv = sel[use], inv[use]
    if len(sel) == 0:
        return out
    T = len(tids)
    okf, uv, dep = obs_kf[sel], obs_uv[sel], obs_depth_m[sel]
    cam_from_world = invert_pose(kf_world_from_cam)
    valid_d = (dep > cfg.depth_min_m) & (dep < cfg.depth_max_m)
    X = np.full((T, 3), np.nan)
    cnt = np.bincount(inv[valid_d], minlength=T)
    if np.any(valid_d):
        W = kf_world_from_cam[okf[valid_d]]
        Xw = np.einsum("nij,nj->ni", W[:, :3, :3], intr.backproject(uv[valid_d], dep[valid_d])) + W[:, :3, 3]
        sums = np.zeros((T, 3))
        np.add.at(sums, inv[valid_d], Xw)
        has = cnt > 0
        X[has] = sums[has] / cnt[has, None]
    need = (cnt == 0) & (np.bincount(inv, minlength=T) >= 2)
    if np.any(need):
        Kinv = np.linalg.inv(intr.K)
        uvn = uv @ Kinv[:2, :2].T + Kinv[:2, 2]
        idx_all = np.nonzero(need[inv])[0]
        dlt_grouped_tracks(idx_all, inv[idx_all], lambda idx: cam_from_world[okf[idx], :3, :], uvn, X)
    ok = np.all(np.isfinite(X[inv]), 1)
    uvp, z = _project(intr, cam_from_world[okf[ok]], X[inv[ok]])
    thr = cfg.max_reproj_error_px
    err = np.linalg.norm(uvp - uv[ok], axis=1)
    err = np.where((z > 1e-6) & np.isfinite(err), np.minimum(err, thr), thr)
    out.update(rms_px=float(np.sqrt(np.mean(err ** 2))), inlier_share=float(np.mean(err < thr)),
               tracks=int(len(np.unique(inv[ok]))), observations=int(ok.sum()))
    return out


def step_changes(kf_refined: np.ndarray, kf_vo: np.ndarray, kf_segment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Change of each consecutive keyframe step (same segment) between VO and refinement: (metres, degrees)."""
    dt, dr = [], []
    for k in range(len(kf_vo) - 1):
        if kf_segment[k] != kf_segment[k + 1]:
            continue
        a = invert_pose(kf_vo[k]) @ kf_vo[k + 1]
        b = invert_pose(kf_refined[k]) @ kf_refined[k + 1]
        d = invert_pose(a) @ b
        dt.append(float(np.linalg.norm(d[:3, 3])))
        dr.append(float(np.degrees(np.linalg.norm(so3_log(d[:3, :3])))))
    return np.array(dt), np.array(dr)


def judge(cfg: RefineConfig, intr: Intrinsics, kf_vo: np.ndarray, kf_refined: np.ndarray, kf_segment: np.ndarray,
          held: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None, unit_m: float = 1.0,
          intr_refined: Intrinsics | None = None) -> dict:
    """Numbers and verdict (``ok``) of one refinement against the VO it started from.

    ``held``: (obs_kf, obs_track, obs_uv, obs_depth_m) of the held-out tracks (None: no check).
    ``unit_m``: metres per model unit for the step check (monocular: the model's scale).
    ``intr_refined``: the camera the refinement ended with (``refine_intrinsics``), default ``intr``.
    """
    res: dict = {"ok": True, "reasons": []}
    if held is not None and len(held[0]):
        vo = track_consistency(intr, kf_vo, *held, cfg)
        ref = track_consistency(intr_refined or intr, kf_refined, *held, cfg)
        res.update(holdout_tracks=vo["tracks"], holdout_vo_px=vo["rms_px"], holdout_refined_px=ref["rms_px"],
                   holdout_vo_inliers=vo["inlier_share"], holdout_refined_inliers=ref["inlier_share"])
        if np.isfinite(vo["rms_px"]) and np.isfinite(ref["rms_px"]) \
                and ref["rms_px"] > vo["rms_px"] * (1.0 + cfg.holdout_tolerance):
            res["ok"] = False
            res["reasons"].append(f"held-out tracks fit worse: {ref['rms_px']:.3f} px refined vs {vo['rms_px']:.3f} px VO")
    dt, dr = step_changes(kf_refined, kf_vo, kf_segment)
    if len(dt):
        lim_t = cfg.max_step_change_sigmas * cfg.pgo_sigma_m / unit_m
        lim_r = cfg.max_step_change_sigmas * cfg.pgo_sigma_deg
        bad = (dt > lim_t) | (dr > lim_r)
        res.update(step_change_max_m=float(dt.max() * unit_m), step_change_max_deg=float(dr.max()),
                   step_change_median_m=float(np.median(dt) * unit_m), steps_beyond_limit=int(bad.sum()))
        if bad.any():
            res["ok"] = False
            res["reasons"].append(f"{int(bad.sum())} keyframe step(s) moved more than {cfg.max_step_change_sigmas:g} "
                                  f"VO sigmas ({dt.max() * unit_m:.3f} m, {dr.max():.2f} deg at most)")
    return res


__all__ = ["holdout_mask", "track_consistency", "step_changes", "judge", "camera_check"]


def camera_check(cfg: RefineConfig, rec, num_keyframes: int, max_observations: int = 30000) -> dict:
    """Self-calibration test of the camera model on a bundle-adjusted reconstruction (see the module docstring).

    Frees fx, fy of camera 1 in a short BA on a copy of ``rec``; returns ``{"ok", "fx_fit", "fy_fit",
    "border_shift_px", "noise_px", "limit_px"}``. ``noise_px`` is the robust (MAD) per-axis spread of
    the real camera's reprojection residuals in ``rec``. Problems with more than ``max_observations``
    observations (virtual depth ones included) use every k-th point for the trial.
    """
    import dataclasses

    import pycolmap

    from .colmap import CAMERA_ID, bundle_adjust

    cam = rec.camera(CAMERA_ID)
    fx, fy = float(cam.params[0]), float(cam.params[1])
    noise = _residual_noise_px(rec, num_keyframes)
    trial = pycolmap.Reconstruction(rec)
    n_obs = int(trial.compute_num_observations())
    if n_obs > max_observations:  # large problems: every k-th point is plenty to fix two focal lengths
        k = int(np.ceil(n_obs / max_observations))
        for n, pid in enumerate(sorted(trial.point3D_ids())):
            if n % k:
                trial.delete_point3D(pid)
    c2 = dataclasses.replace(cfg, refine_intrinsics=True, ba_rounds=1, max_iterations=min(cfg.max_iterations, 6))
    bundle_adjust(trial, c2)
    p = trial.camera(CAMERA_ID).params
    fx2, fy2 = float(p[0]), float(p[1])
    shift = max(abs(fx2 / fx - 1.0) * cam.width / 2.0, abs(fy2 / fy - 1.0) * cam.height / 2.0)
    limit = cfg.camera_check_sigmas * noise
    conclusive = bool(np.isfinite(shift) and np.isfinite(limit))  # no residuals / a failed trial: cannot reject
    out = {"ok": bool(shift <= limit) if conclusive else True, "fx_fit": fx2, "fy_fit": fy2,
           "border_shift_px": float(shift), "noise_px": float(noise), "limit_px": float(limit),
           "conclusive": conclusive}
    log.info("camera check: the data prefer fx %.1f fy %.1f (given %.1f %.1f): %.2f px at the border, limit %.2f px",
             fx2, fy2, fx, fy, shift, limit)
    return out


def _residual_noise_px(rec, num_keyframes: int) -> float:
    """Robust per-axis spread (1.4826 x MAD) of the reprojection residuals of images 1..K (the real camera)."""
    from .colmap import CAMERA_ID, _image_cam_from_world, _project, rec_elements

    E = rec_elements.get(id(rec))
    if E is not None and len(E["pid"]):  # vectorised over the element index of the build
        real = E["image"] <= num_keyframes
        alive = np.array([rec.exists_point3D(int(p)) for p in np.unique(E["pid"][real])])
        if alive.all():
            cam = rec.camera(CAMERA_ID)
            intr = Intrinsics(cam.width, cam.height, *[float(v) for v in cam.params[:4]])
            imgs, inv_img = np.unique(E["image"][real], return_inverse=True)
            pids, inv_pid = np.unique(E["pid"][real], return_inverse=True)
            xyz = np.array([rec.point3D(int(p)).xyz for p in pids]).reshape(-1, 3)
            uv, z = _project(intr, _image_cam_from_world(rec, imgs)[inv_img], xyz[inv_pid])
            r = (uv - E["uv"][real])[z > 1e-6].ravel()
            return float(1.4826 * np.median(np.abs(r - np.median(r)))) if len(r) else float("nan")
    res = []
    for pid in rec.point3D_ids():
        p = rec.point3D(pid)
        for el in p.track.elements:
            if el.image_id > num_keyframes:
                continue
            img = rec.image(el.image_id)
            cam = rec.camera(img.camera_id)
            uv = cam.img_from_cam(img.cam_from_world() * p.xyz)
            if uv is None:
                continue
            res.append(np.asarray(uv, np.float64).ravel()[:2] - img.points2D[el.point2D_idx].xy)
    if not res:
        return float("nan")
    r = np.concatenate(res)
    return float(1.4826 * np.median(np.abs(r - np.median(r))))
