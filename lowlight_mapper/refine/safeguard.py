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
  freed once (a short self-calibration BA on a copy) and the BA is kept only where the data
  *confirm* the camera to ``cfg.camera_check_tolerance`` (1 %, relative focal error):

  1. the focal they prefer is within the tolerance on both axes (the limit is never below
     ``cfg.camera_check_sigmas`` x the tracks' reprojection noise at the image border: a smaller
     shift could not be told from noise), and
  2. (``cfg.camera_check_split``) self-calibrating the first and the second half of the keyframes
     separately gives focals that differ by at most twice the tolerance, i.e. the estimate's
     spread (half their difference) is within it: the data determine the focal well enough to
     vouch for the camera.

  Why a tolerance and not a significance test: with thousands of observations the self-calibration
  resolves the focal far below the per-observation noise, so *any* shift is statistically
  significant; what it cannot resolve is its own bias (unmodelled effects, depth noise, scene
  layout), measured at 0.1-0.7 % on the synthetic recordings whose camera is exact (demo site at
  enhancer downscale 8 and 16, room loop, 300 x 200 case; halves there 0.0-1.3 %). The question is
  then one of practical size: is the camera off by more than nominal intrinsics usually are (~1 %)?
  The previous rule (shift vs 3 x per-observation noise: 0.3 % at 640 x 480) rejected the exact
  demo camera at 0.48 %. Why the split: a short walk may not determine the focal at all; on the
  150-frame lit kitchen the full fit (-0.3 / +0.5 %) passes the tolerance, but its halves disagree
  (fx -1.2 % vs +1.5 %) and the 500-frame walk of the same camera asks for +1.1 / +2.0 %: an
  undetermined focal means the BA's poses can absorb its error at no cost, and BA raised ATE there
  (1.39 -> 1.43 cm). Failing either test keeps the VO poses (``camera_rejected``; ``camera.reason``
  says which; the focal lengths the data prefer are in ``stats.json``). Every sequence's numbers
  are in docs/notes/refine.md ("Session 4b").

  The two axes are not determined equally well. On a planar walk (camera at a constant height,
  turning mostly about the vertical, its y axis near the vertical) scaling fy together with the
  points' heights relative to the camera changes no projection and no depth, so only the pitch /
  roll sway and the bob pin fy: on the demo site a 1 % change of fy (everything else re-fitted)
  raises the BA cost ~70x less than a 1 % change of fx, and the fitted fy depends on which points
  the fit sees (random halves of the demo's points: fy -1.15 .. +0.94 %, fx -0.14 .. +0.08 %). The
  full fit therefore uses every point up to ``FULL_FIT_MAX_OBSERVATIONS`` (50 000 observations,
  virtual depth ones included; every k-th point above): thinned to every 2nd point (the earlier
  30 000 cap) the five demo track seeds' exact camera fitted fy -0.82 .. +0.94 %, with every point
  -0.29 .. +0.05 % (fx within 0.13 % either way); docs/notes/refine.md, "Session 8".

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
    k = np.nonzero(np.asarray(kf_segment)[:-1] == np.asarray(kf_segment)[1:])[0] if len(kf_vo) > 1 else np.zeros(0, int)
    if len(k) == 0:
        return np.array([]), np.array([])
    kf_vo, kf_refined = np.asarray(kf_vo, np.float64), np.asarray(kf_refined, np.float64)
    a = invert_pose(kf_vo[k]) @ kf_vo[k + 1]
    b = invert_pose(kf_refined[k]) @ kf_refined[k + 1]
    d = invert_pose(a) @ b
    rv = so3_log(d[:, :3, :3])
    # the norms one step at a time (as numbers of the per-step loop, bit for bit)
    return (np.array([float(np.linalg.norm(v)) for v in d[:, :3, 3]]),
            np.array([float(np.degrees(np.linalg.norm(v))) for v in rv]))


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


__all__ = ["holdout_mask", "track_consistency", "step_changes", "judge", "camera_check", "camera_decision",
           "residual_noise_px", "first_real_images", "FULL_FIT_MAX_OBSERVATIONS", "HALF_FIT_MAX_OBSERVATIONS"]


def camera_decision(cfg: RefineConfig, width: int, height: int, f_given: tuple[float, float],
                    f_fit: tuple[float, float], noise_px: float,
                    halves: tuple[tuple[float, float], tuple[float, float]] | None = None) -> dict:
    """The camera check's rule (see the module docstring) on given numbers: focals as (fx, fy).

    Relative focal error per axis, ``e = |f_fit / f_given - 1|``; limit per axis ``max(tolerance,
    sigmas x noise / half image size)``. Rejected (``ok`` False) when ``e`` exceeds the limit on an axis
    (``reason`` "off"), or, given ``halves`` (the two halves' fits), when half their relative difference
    exceeds it (``reason`` "undetermined"). A non-finite fit or noise cannot reject (``conclusive`` False).
    """
    fg = np.asarray(f_given, np.float64)
    half = np.array([width, height], np.float64) / 2.0
    err = np.abs(np.asarray(f_fit, np.float64) / fg - 1.0)
    noise_floor = cfg.camera_check_sigmas * noise_px / half if np.isfinite(noise_px) else np.zeros(2)
    lim = np.maximum(cfg.camera_check_tolerance, noise_floor)
    out = {"focal_error_pct": [round(float(v), 4) for v in 100 * err],
           "limit_pct": [round(float(v), 4) for v in 100 * lim],
           "border_shift_px": float(np.max(err * half)), "limit_px": float(np.min(lim * half)),
           "conclusive": bool(np.all(np.isfinite(err))), "reason": ""}
    ok = True
    if out["conclusive"] and np.any(err > lim):
        ok, out["reason"] = False, "off"
    if halves is not None:
        fa, fb = (np.asarray(h, np.float64) for h in halves)
        spread = np.abs(fa - fb) / (2.0 * fg)
        out["halves_fx_fy"] = [[float(v) for v in fa], [float(v) for v in fb]]
        out["halves_spread_pct"] = [round(float(v), 4) for v in 100 * spread]
        if np.all(np.isfinite(spread)) and ok and np.any(spread > lim):
            ok, out["reason"] = False, "undetermined"
    out["ok"] = ok
    return out


def camera_check(cfg: RefineConfig, rec, num_keyframes: int, max_observations: int | None = None,
                 split: bool | None = None, noise_px: float | None = None) -> dict:
    """Self-calibration test of the camera model on a bundle-adjusted reconstruction (see the module docstring).

    Frees fx, fy of camera 1 in a short BA on a copy of ``rec`` (and, with ``cfg.camera_check_split`` and a
    passing full fit, on copies holding the points first seen in each half of the keyframes); returns
    :func:`camera_decision`'s dict plus ``fx_fit``, ``fy_fit``, ``noise_px`` (robust per-axis spread of the real
    camera's reprojection residuals in ``rec``; given as ``noise_px`` when the caller measured it already) and
    ``message``. Problems with more than ``max_observations`` observations (virtual depth ones included; default
    :data:`FULL_FIT_MAX_OBSERVATIONS`) use every k-th point for the full fit; each half is capped at
    ``min(max_observations, HALF_FIT_MAX_OBSERVATIONS)`` the same way.
    """
    from .colmap import CAMERA_ID

    cam = rec.camera(CAMERA_ID)
    fx, fy = float(cam.params[0]), float(cam.params[1])
    noise = residual_noise_px(rec, num_keyframes) if noise_px is None else float(noise_px)
    cap = FULL_FIT_MAX_OBSERVATIONS if max_observations is None else int(max_observations)
    fit = _self_calibrate(cfg, rec, None, cap)
    res = camera_decision(cfg, cam.width, cam.height, (fx, fy), fit, noise)
    res.update(fx_fit=float(fit[0]), fy_fit=float(fit[1]), noise_px=float(noise))
    if (cfg.camera_check_split if split is None else split) and res["ok"]:
        return camera_split_check(cfg, rec, num_keyframes, res, min(cap, HALF_FIT_MAX_OBSERVATIONS))
    return _finish(res, fx, fy)


def camera_split_check(cfg: RefineConfig, rec, num_keyframes: int, full: dict,
                       max_observations: int | None = None,
                       first: dict[int, int] | None = None) -> dict:
    """The split-half part of :func:`camera_check` on ``rec`` (the refinement the safeguard would keep), given the
    full fit's result ``full``. The stage runs it after the held-out judgement, so that a refinement bent by a
    wrong loop (whose halves disagree for that reason) is first redone without the loop. ``first``:
    :func:`first_real_images` of ``rec`` when the caller measured it already. ``max_observations``: each half's cap
    (default :data:`HALF_FIT_MAX_OBSERVATIONS`)."""
    from .colmap import CAMERA_ID

    cam = rec.camera(CAMERA_ID)
    fx, fy = float(cam.params[0]), float(cam.params[1])
    res = dict(full)
    K = num_keyframes
    max_observations = HALF_FIT_MAX_OBSERVATIONS if max_observations is None else int(max_observations)
    if res["ok"] and res["conclusive"] and K >= 2 * _MIN_HALF_KEYFRAMES:
        if first is None:
            first = first_real_images(rec, K)  # the halves' copies have rec's points and ids
        halves = (_self_calibrate(cfg, rec, (1, K // 2), max_observations, first),
                  _self_calibrate(cfg, rec, (K // 2 + 1, K), max_observations, first))
        if all(h is not None for h in halves):
            res.update(camera_decision(cfg, cam.width, cam.height, (fx, fy), (res["fx_fit"], res["fy_fit"]),
                                       res["noise_px"], halves))
    return _finish(res, fx, fy)


def _finish(res: dict, fx: float, fy: float) -> dict:
    fit = res["fx_fit"], res["fy_fit"]
    e, lim = res["focal_error_pct"], res["limit_pct"]
    msg = (f"the data prefer fx {fit[0]:.1f} fy {fit[1]:.1f} (given {fx:.1f} {fy:.1f}: {e[0]:.2f} / {e[1]:.2f} % off, "
           f"limit {lim[0]:.2f} / {lim[1]:.2f} %)")
    if "halves_spread_pct" in res:
        hs = res["halves_spread_pct"]
        msg += f", halves of the walk {hs[0]:.2f} / {hs[1]:.2f} % apart (half difference)"
    if res["reason"] == "undetermined":
        msg += ": the data do not determine the focal to the tolerance"
    res["message"] = msg
    log.info("camera check: %s -> %s", msg, "ok" if res["ok"] else f"rejected ({res['reason']})")
    return res


_MIN_HALF_KEYFRAMES = 8  # each half of the split test needs this many keyframes (else: the full fit decides)
_MIN_HALF_OBSERVATIONS = 1000
#: the full self-calibration uses every point up to this many observations (virtual depth ones included), every k-th
#: point above: thinned to every 2nd point (the old cap of 30 000), the demo's exact camera fitted fy anywhere in
#: -0.82 .. +0.94 % over five track seeds (fy is weakly determined on a planar walk, see the module docstring); with
#: every point -0.29 .. +0.05 %. 50 000 covers the demo (~40 000); the 300 x 200 case (62 000) keeps every 2nd point.
FULL_FIT_MAX_OBSERVATIONS = 50000
#: each half of the split test: every point up to this many observations (the demo's halves have ~20 000)
HALF_FIT_MAX_OBSERVATIONS = 30000


def _self_calibrate(cfg: RefineConfig, rec, keyframes: tuple[int, int] | None, max_observations: int,
                    first: dict[int, int] | None = None):
    """(fx, fy) after a short BA with the focal freed on a copy of ``rec``; ``keyframes`` (lo, hi): only the points
    whose first real keyframe (image id) lies in [lo, hi], the pose of image lo fixed. None: too few observations.
    ``first``: :func:`first_real_images` of ``rec`` when the caller has it."""
    import dataclasses

    import pycolmap

    from .colmap import CAMERA_ID, bundle_adjust

    trial = pycolmap.Reconstruction(rec)
    const = None
    if keyframes is not None:
        lo, hi = keyframes
        if first is None:
            first = _first_real_loop(trial)
        keep_first = {pid: f for pid, f in first.items() if lo <= f <= hi}
        for pid in list(trial.point3D_ids()):
            if pid not in keep_first:
                trial.delete_point3D(pid)
        if not keep_first:
            return None
        const = {min(keep_first.values())}
    n_obs = int(trial.compute_num_observations())
    if keyframes is not None and n_obs < _MIN_HALF_OBSERVATIONS:
        return None
    if n_obs > max_observations:  # large problems: every k-th point (fx stays put; fy on a planar walk needs many)
        k = int(np.ceil(n_obs / max_observations))
        for n, pid in enumerate(sorted(trial.point3D_ids())):
            if n % k:
                trial.delete_point3D(pid)
    c2 = dataclasses.replace(cfg, refine_intrinsics=True, ba_rounds=1, max_iterations=min(cfg.max_iterations, 6))
    bundle_adjust(trial, c2, constant_images=const)
    p = trial.camera(CAMERA_ID).params
    return float(p[0]), float(p[1])


def first_real_images(rec, num_keyframes: int) -> dict[int, int]:
    """point id -> smallest image id among its observations by camera 1 (the keyframes; virtual depth images
    excluded). Vectorised over the build's element index while it matches ``rec`` (then every keyframe 1..K is a
    registered camera-1 image), else a loop over the tracks."""
    from .colmap import CAMERA_ID, rec_elements

    E = rec_elements.get(id(rec))
    if E is not None and len(E["pid"]):
        real = E["image"] <= num_keyframes
        pid, img = E["pid"][real], E["image"][real]
        u = np.unique(E["pid"])
        if len(u) == rec.num_points3D() and all(rec.exists_point3D(int(p)) for p in u) \
                and all(rec.exists_image(k) and rec.image(k).camera_id == CAMERA_ID and rec.image(k).has_pose
                        for k in range(1, num_keyframes + 1)):
            order = np.lexsort((img, pid))
            pid, img = pid[order], img[order]
            head = np.r_[True, pid[1:] != pid[:-1]] if len(pid) else np.zeros(0, bool)
            return dict(zip(pid[head].tolist(), img[head].tolist()))
    return _first_real_loop(rec)


def _first_real_loop(rec) -> dict[int, int]:
    """:func:`first_real_images` through the tracks."""
    from .colmap import CAMERA_ID

    real = {iid for iid in rec.reg_image_ids() if rec.image(iid).camera_id == CAMERA_ID}
    out = {}
    for pid in rec.point3D_ids():
        f = min((e.image_id for e in rec.point3D(pid).track.elements if e.image_id in real), default=None)
        if f is not None:
            out[pid] = f
    return out


def residual_noise_px(rec, num_keyframes: int) -> float:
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
