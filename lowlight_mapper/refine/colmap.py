"""An in-memory ``pycolmap.Reconstruction`` from keyframes and KLT tracks; triangulation; bundle adjustment.

Conventions: the project's poses are ``world_from_cam``; COLMAP stores ``cam_from_world``. The
conversion happens here only (:func:`_rigid_from_world_from_cam`, :func:`keyframe_poses`).
Image ``k`` of the keyframe arrays is COLMAP image id ``k + 1`` (one camera, id 1, PINHOLE).

* :func:`build_reconstruction`: one image per keyframe posed by VO, every KLT observation a 2-D
  point, every track with enough observations a 3-D point: RGB-D tracks start from the average of
  their back-projected depths, the others from a multi-view DLT; either way kept only within the
  reprojection threshold and (DLT) above the triangulation angle.
* :func:`bundle_adjust`: global BA with a robust loss. ``priors`` (RGB-D) make it pycolmap's
  pose-prior BA, which keeps the metric frame and scale of the priors; without priors the gauge is
  fixed by the first camera and one coordinate of the second (monocular: scale stays arbitrary).
  Observations beyond the reprojection threshold are dropped between rounds.
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass, field

import numpy as np

from ..geometry import Intrinsics, invert_pose
from .config import RefineConfig

log = logging.getLogger(__name__)

CAMERA_ID = 1
VIRTUAL_CAMERA_ID = 2  # RGB-D: the virtual right camera that carries depth


@dataclass
class ExtraTrack:
    """A track not from KLT (a loop-closure match): observations ``(keyframe, u, v, depth_m)``."""

    kf: np.ndarray  # (n,) int64 keyframe indices
    uv: np.ndarray  # (n, 2)
    depth_m: np.ndarray  # (n,) 0 = none


@dataclass
class BuildStats:
    tracks_in: int = 0
    tracks_short: int = 0
    tracks_from_depth: int = 0
    tracks_triangulated: int = 0
    tracks_rejected: int = 0
    points: int = 0
    observations: int = 0
    extra: dict = field(default_factory=dict)
    #: the keypoints of images 1..K as built (index k: image k + 1), for :func:`export_model`
    keypoints: list = field(default_factory=list, repr=False)


def make_camera(intr: Intrinsics):
    import pycolmap

    if intr.has_distortion:
        log.warning("intrinsics carry distortion %s; tracks are taken as undistorted (PINHOLE)", intr.dist)
    return pycolmap.Camera(model="PINHOLE", width=int(intr.width), height=int(intr.height),
                           params=[intr.fx, intr.fy, intr.cx, intr.cy], camera_id=CAMERA_ID)


def _rigid_from_world_from_cam(world_from_cam: np.ndarray):
    import pycolmap

    return pycolmap.Rigid3d(invert_pose(world_from_cam)[:3, :4])


def keyframe_poses(rec, num_keyframes: int, fallback: np.ndarray | None = None) -> np.ndarray:
    """(K, 4, 4) world_from_cam of image ids 1..K (``fallback`` rows where an image has no pose)."""
    out = np.tile(np.eye(4), (num_keyframes, 1, 1)) if fallback is None else np.array(fallback, copy=True)
    for k in range(num_keyframes):
        iid = k + 1
        if rec.exists_image(iid) and rec.image(iid).has_pose:
            cfw = np.eye(4)
            cfw[:3, :4] = rec.image(iid).cam_from_world().matrix()
            out[k] = invert_pose(cfw)
    return out


def _dlt(P: np.ndarray, uvn: np.ndarray) -> np.ndarray:
    """Multi-view DLT: P (n, 3, 4) cam_from_world, uvn (n, 2) normalised image coords -> (3,) point."""
    A = np.concatenate([uvn[:, :1] * P[:, 2] - P[:, 0], uvn[:, 1:2] * P[:, 2] - P[:, 1]], 0)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[-1]
    return X[:3] / X[3] if abs(X[3]) > 1e-12 else np.full(3, np.nan)


def _max_angle_deg(centers: np.ndarray, X: np.ndarray) -> float:
    r = centers - X
    r /= np.linalg.norm(r, axis=1, keepdims=True) + 1e-12
    c = np.clip(r @ r.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(c.min())))


def _project(intr: Intrinsics, cam_from_world: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points X (n, 3) with per-point cam_from_world (n, 4, 4): (uv (n, 2), z (n,))."""
    pc = np.einsum("nij,nj->ni", cam_from_world[:, :3, :3], X) + cam_from_world[:, :3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intr.fx * pc[:, 0] / z + intr.cx, intr.fy * pc[:, 1] / z + intr.cy], 1)
    return uv, z


def dlt_grouped_tracks(obs_idx: np.ndarray, track_of_obs: np.ndarray, projection_of, uvn: np.ndarray,
                       X: np.ndarray) -> None:
    """Triangulate tracks by DLT into ``X`` (in place), batching tracks of equal length.

    ``obs_idx``: observation indices grouped by track (each track's observations contiguous);
    ``track_of_obs``: the track of each of them; ``projection_of(idx)``: the ``(..., 3, 4)``
    cam_from_world matrices of observations ``idx``; ``uvn``: normalised image coordinates of all
    observations.
    """
    starts = np.r_[0, np.nonzero(np.diff(track_of_obs))[0] + 1]
    lens = np.diff(np.r_[starts, len(obs_idx)])
    for L in np.unique(lens):
        g = starts[lens == L]
        idx = obs_idx[g[:, None] + np.arange(L)]
        X[track_of_obs[g]] = _batched_dlt(projection_of(idx), uvn[idx])


def _batched_dlt(P: np.ndarray, uvn: np.ndarray) -> np.ndarray:
    """Multi-view DLT for n tracks of L views each: P (n, L, 3, 4), uvn (n, L, 2) -> (n, 3) (NaN if at infinity)."""
    A = np.concatenate([uvn[..., :1] * P[..., 2, :] - P[..., 0, :], uvn[..., 1:2] * P[..., 2, :] - P[..., 1, :]], 1)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = X[:, :3] / X[:, 3:4]
    out[np.abs(X[:, 3]) < 1e-12] = np.nan
    return out


def initialise_points(
    intr: Intrinsics,
    kf_world_from_cam: np.ndarray,
    obs_kf: np.ndarray,
    obs_track: np.ndarray,
    obs_uv: np.ndarray,
    obs_depth_m: np.ndarray,
    cfg: RefineConfig,
) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], BuildStats]:
    """3-D points of tracks: ``{track_id: (xyz, kept observation indices)}`` plus counts (vectorised).

    A track with depth starts at the mean of its back-projected depths (RGB-D), the others at a
    multi-view DLT. Observations beyond the reprojection threshold are dropped and the point
    re-estimated (first pass at 3x the threshold, so one gross outlier does not condemn the rest);
    a track keeps its point when ``min_track_length`` observations fit and, without depth, its
    rays span ``min_tri_angle_deg``.
    """
    st = BuildStats()
    K = len(kf_world_from_cam)
    cam_from_world = invert_pose(kf_world_from_cam)
    M = len(obs_kf)
    if M == 0:
        return {}, st
    # one observation per (track, keyframe): the first
    _, first = np.unique(obs_track * (K + 1) + obs_kf, return_index=True)
    sel = np.sort(first)
    sel = sel[np.lexsort((obs_kf[sel], obs_track[sel]))]  # grouped by track, keyframes in order
    tids, inv = np.unique(obs_track[sel], return_inverse=True)
    T = len(tids)
    st.tracks_in = T
    n_obs = np.bincount(inv, minlength=T)
    st.tracks_short = int((n_obs < cfg.min_track_length).sum())
    okf = obs_kf[sel]
    uv = obs_uv[sel]
    dep = obs_depth_m[sel]
    valid_d = (dep > cfg.depth_min_m) & (dep < cfg.depth_max_m)
    Xw = np.full((len(sel), 3), np.nan)
    if np.any(valid_d):
        pc = intr.backproject(uv[valid_d], dep[valid_d])
        W = kf_world_from_cam[okf[valid_d]]
        Xw[valid_d] = np.einsum("nij,nj->ni", W[:, :3, :3], pc) + W[:, :3, 3]
    Kinv = np.linalg.inv(intr.K)
    uvn = uv @ Kinv[:2, :2].T + Kinv[:2, 2]
    P_obs = cam_from_world[okf]
    active = n_obs[inv] >= cfg.min_track_length
    thr2 = cfg.max_reproj_error_px ** 2
    X = np.full((T, 3), np.nan)
    has_d = np.zeros(T, bool)

    def estimate():
        nonlocal X, has_d
        X = np.full((T, 3), np.nan)
        w = active & valid_d
        cnt = np.bincount(inv[w], minlength=T)
        has_d = cnt > 0
        sums = np.zeros((T, 3))
        np.add.at(sums, inv[w], Xw[w])
        X[has_d] = sums[has_d] / cnt[has_d, None]
        n_act = np.bincount(inv[active], minlength=T)
        need = ~has_d & (n_act >= cfg.min_track_length)
        if np.any(need):
            a_idx = np.nonzero(active & need[inv])[0]  # grouped by track (sel is sorted by track)
            dlt_grouped_tracks(a_idx, inv[a_idx], lambda idx: P_obs[idx, :3, :], uvn, X)
        return n_act

    for thr in (9.0 * thr2, 2.0 * thr2, thr2, thr2):
        estimate()
        uvp, z = _project(intr, P_obs, X[inv])
        err2 = ((uvp - uv) ** 2).sum(1)
        bad = active & ~((err2 <= thr) & (z > 1e-6))
        if not bad.any():
            break
        active &= ~bad
    n_act = estimate()
    uvp, z = _project(intr, P_obs, X[inv])
    err2 = ((uvp - uv) ** 2).sum(1)
    active &= (err2 <= thr2) & (z > 1e-6)  # what still does not fit is left out of the track
    n_act = np.bincount(inv[active], minlength=T)
    ok = (n_act >= cfg.min_track_length) & np.all(np.isfinite(X), 1)
    # triangulation angle of tracks without depth: rays of the first active observation vs the others
    centers = kf_world_from_cam[:, :3, 3]
    dl = ok & ~has_d
    if np.any(dl):
        a_idx = np.nonzero(active & dl[inv])[0]
        t_of = inv[a_idx]
        r = centers[okf[a_idx]] - X[t_of]
        r /= np.linalg.norm(r, axis=1, keepdims=True) + 1e-12
        first_of = np.full(T, -1)
        first_of[t_of[::-1]] = a_idx[::-1]  # first active observation per track
        pos = np.searchsorted(a_idx, first_of[t_of])
        cosang = np.clip((r * r[pos]).sum(1), -1, 1)
        min_cos = np.ones(T)
        np.minimum.at(min_cos, t_of, cosang)
        ok &= ~(dl & (np.degrees(np.arccos(min_cos)) < cfg.min_tri_angle_deg))
    st.tracks_rejected = int(((n_obs >= cfg.min_track_length) & ~ok).sum())
    st.tracks_from_depth = int((ok & has_d).sum())
    st.tracks_triangulated = int((ok & ~has_d).sum())
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    keep = active & ok[inv]
    k_idx = np.nonzero(keep)[0]
    t_of = inv[k_idx]
    starts = np.r_[0, np.nonzero(np.diff(t_of))[0] + 1] if len(k_idx) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(k_idx)] if len(k_idx) else np.zeros(0, int)
    for s_, e_ in zip(starts, ends):
        t = t_of[s_]
        out[int(tids[t])] = (X[t].copy(), sel[k_idx[s_:e_]])
    return out, st


def virtual_baseline_m(intr: Intrinsics, obs_depth_m: np.ndarray, cfg: RefineConfig) -> float | None:
    """Baseline of the virtual stereo camera that turns depth into a reprojection residual.

    A depth error of ``cfg.depth_sigma_rel`` (relative) at the median depth then costs as much as
    ``cfg.loss_scale_px`` pixels of reprojection error. None when no observation has depth.
    """
    d = obs_depth_m[(obs_depth_m > cfg.depth_min_m) & (obs_depth_m < cfg.depth_max_m)]
    if len(d) == 0:
        return None
    return float(cfg.loss_scale_px * np.median(d) / (intr.fx * cfg.depth_sigma_rel))


def build_reconstruction(
    intr: Intrinsics,
    kf_frames: np.ndarray,
    kf_world_from_cam: np.ndarray,
    obs_kf: np.ndarray,
    obs_track: np.ndarray,
    obs_uv: np.ndarray,
    obs_depth_m: np.ndarray,
    cfg: RefineConfig,
    image_names: list[str] | None = None,
    baseline_m: float | None = None,
    obs_depth_residual: np.ndarray | None = None,
):
    """``(reconstruction, obs_point2d_idx (M,), BuildStats)``; see the module docstring.

    ``obs_point2d_idx[m]`` is the index of observation ``m`` among its image's 2-D points.
    ``baseline_m``: RGB-D depth as a virtual right camera (ORB-SLAM's trick): every keyframe is a
    rig frame with the real image (id ``k + 1``, camera 1) and a virtual one (id ``K + k + 1``,
    camera 2, ``baseline_m`` to the right) that observes each point with depth at
    ``u - fx * baseline / depth``. Bundle adjustment then keeps the metric scale of the depths.
    Use :func:`export_model` to get the model without the virtual images.
    ``obs_depth_residual`` (M,) bool: which depths become virtual observations (default: every
    valid depth); the others only seed the point (e.g. depths interpolated from the model).
    """
    import pycolmap

    K = len(kf_frames)
    rec = pycolmap.Reconstruction()
    cam = make_camera(intr)
    order = np.argsort(obs_kf, kind="stable")
    counts = np.bincount(obs_kf, minlength=K)
    p2d = np.empty(len(obs_kf), np.int64)
    start = np.r_[0, np.cumsum(counts)[:-1]]
    p2d[order] = np.arange(len(order)) - np.repeat(start, counts)
    valid_d = (obs_depth_m > cfg.depth_min_m) & (obs_depth_m < cfg.depth_max_m)
    if obs_depth_residual is not None:
        valid_d &= np.asarray(obs_depth_residual, bool)
    if baseline_m:
        rec.add_camera(cam)
        vcam = make_camera(intr)
        vcam.camera_id = VIRTUAL_CAMERA_ID
        rec.add_camera(vcam)
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(cam.sensor_id)
        rig.add_sensor(vcam.sensor_id, pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([-baseline_m, 0.0, 0.0])))
        rec.add_rig(rig)
    else:
        rec.add_camera_with_trivial_rig(cam)
    keypoints = []
    for k in range(K):
        name = image_names[k] if image_names else f"{int(kf_frames[k]):06d}.grey.png"
        sel = order[start[k]:start[k] + counts[k]]
        kp = np.ascontiguousarray(obs_uv[sel], np.float64).reshape(-1, 2)
        keypoints.append(kp)
        img = pycolmap.Image(name=name, keypoints=kp, camera_id=CAMERA_ID, image_id=k + 1)
        if not baseline_m:
            rec.add_image_with_trivial_frame(img, _rigid_from_world_from_cam(kf_world_from_cam[k]))
            continue
        vkp = kp.copy()
        dv = valid_d[sel]
        vkp[dv, 0] -= intr.fx * baseline_m / obs_depth_m[sel][dv]
        vimg = pycolmap.Image(name=f"{int(kf_frames[k]):06d}.virtual", keypoints=vkp, camera_id=VIRTUAL_CAMERA_ID,
                              image_id=K + k + 1)
        fr = pycolmap.Frame(frame_id=k + 1, rig_id=1)
        fr.rig_from_world = _rigid_from_world_from_cam(kf_world_from_cam[k])
        img.frame_id = k + 1
        vimg.frame_id = k + 1
        fr.add_data_id(img.data_id)
        fr.add_data_id(vimg.data_id)
        rec.add_frame(fr)
        rec.add_image(img)
        rec.add_image(vimg)
        rec.register_frame(k + 1)
    points, st = initialise_points(intr, kf_world_from_cam, obs_kf, obs_track, obs_uv, obs_depth_m, cfg)
    st.keypoints = keypoints
    rec_elements.pop(id(rec), None)
    # every point's elements: its observations in the real images, then (RGB-D) those with depth in the virtual ones
    img_of = (obs_kf.astype(np.int64) + 1).tolist()
    p2d_of = p2d.tolist()
    vimg_of = (obs_kf.astype(np.int64) + K + 1).tolist()
    el_idx, el_virtual, el_pid = [], [], []  # per element: observation, virtual or not, point id
    for tid, (X, idx) in points.items():
        track = pycolmap.Track()
        il = idx.tolist()
        for m in il:
            track.add_element(img_of[m], p2d_of[m])
        vl = idx[valid_d[idx]].tolist() if baseline_m else []
        for m in vl:
            track.add_element(vimg_of[m], p2d_of[m])
        pid = rec.add_point3D(X, track)
        el_idx += il + vl
        el_virtual += [False] * len(il) + [True] * len(vl)
        el_pid += [pid] * (len(il) + len(vl))
    # element index for vectorised outlier filtering (see filter_observations)
    el_idx = np.array(el_idx, np.int64)
    virtual = np.array(el_virtual, bool)
    el_uv = np.array(obs_uv[el_idx], np.float64).reshape(-1, 2)
    if virtual.any():
        vm = el_idx[virtual]
        el_uv[virtual] = obs_uv[vm] - np.stack([intr.fx * baseline_m / obs_depth_m[vm], np.zeros(len(vm))], 1)
    img = obs_kf[el_idx].astype(np.int64) + 1
    img[virtual] += K
    rec_elements[id(rec)] = {"pid": np.array(el_pid, np.int64), "image": img, "p2d": p2d[el_idx].astype(np.int64),
                             "uv": el_uv}
    st.points = rec.num_points3D()
    st.observations = int(rec.compute_num_observations())
    log.info("reconstruction: %d keyframes, %d of %d tracks as points (%d from depth, %d triangulated), %d observations",
             K, st.points, st.tracks_in, st.tracks_from_depth, st.tracks_triangulated, st.observations)
    return rec, p2d, st


def export_model(rec, num_keyframes: int, keypoints: list | None = None):
    """A copy of ``rec`` without the virtual depth images: camera 1, images 1..K, points seen twice or more.

    ``keypoints``: the images' keypoints as built (:attr:`BuildStats.keypoints`), read from ``rec`` otherwise."""
    import pycolmap

    if not rec.exists_camera(VIRTUAL_CAMERA_ID):
        return pycolmap.Reconstruction(rec)
    out = pycolmap.Reconstruction()
    out.add_camera_with_trivial_rig(make_camera_like(rec.camera(CAMERA_ID)))
    posed = set()
    for k in range(num_keyframes):
        iid = k + 1
        if not rec.exists_image(iid):
            continue
        src = rec.image(iid)
        if keypoints is not None and k < len(keypoints) and len(keypoints[k]) == src.num_points2D():
            kp = keypoints[k]
        else:
            kp = np.array([p.xy for p in src.points2D]).reshape(-1, 2)
        img = pycolmap.Image(name=src.name, keypoints=kp, camera_id=CAMERA_ID, image_id=iid)
        if src.has_pose:
            out.add_image_with_trivial_frame(img, src.cam_from_world())
            posed.add(iid)
        else:
            out.add_image_with_trivial_frame(img)
    for pid in rec.point3D_ids():
        p = rec.point3D(pid)
        els = [(e.image_id, e.point2D_idx) for e in p.track.elements if e.image_id in posed]
        if len(els) < 2:
            continue
        track = pycolmap.Track()
        for iid, idx in els:
            track.add_element(iid, idx)
        out.add_point3D(p.xyz, track, p.color)
    out.update_point_3d_errors()
    return out


def make_camera_like(camera):
    import pycolmap

    return pycolmap.Camera(model=camera.model_name, width=camera.width, height=camera.height,
                           params=list(camera.params), camera_id=CAMERA_ID)


def mean_reprojection_error(rec) -> float:
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan")


#: per reconstruction (by id): arrays of its track elements, for vectorised outlier filtering
rec_elements: dict[int, dict] = {}


def forget(rec) -> None:
    """Release the element index of a reconstruction that is no longer bundle-adjusted."""
    rec_elements.pop(id(rec), None)


def _image_cam_from_world(rec, image_ids: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(image_ids), 1, 1))
    for n, iid in enumerate(image_ids):
        out[n, :3, :4] = rec.image(int(iid)).cam_from_world().matrix()
    return out


def filter_observations(rec, max_error_px: float) -> int:
    """Drop observations whose reprojection error exceeds ``max_error_px`` (points left with < 2 go too)."""
    E = rec_elements.get(id(rec))
    if E is None or len(E["pid"]) == 0:
        return 0
    cam = rec.camera(CAMERA_ID)
    intr = Intrinsics(cam.width, cam.height, *[float(v) for v in cam.params[:4]])
    imgs, inv_img = np.unique(E["image"], return_inverse=True)
    cfw = _image_cam_from_world(rec, imgs)
    pids, inv_pid = np.unique(E["pid"], return_inverse=True)
    if len(pids) != rec.num_points3D():  # not the reconstruction the index was made for
        log.debug("element index does not match the reconstruction; outlier filtering skipped")
        return 0
    xyz = np.array([rec.point3D(int(p)).xyz for p in pids]).reshape(-1, 3)
    uv, z = _project(intr, cfw[inv_img], xyz[inv_pid])
    err = np.linalg.norm(uv - E["uv"], axis=1)
    bad = ~((err <= max_error_px) & (z > 1e-6))
    if not bad.any():
        return 0
    removed = 0
    for n in np.nonzero(bad)[0]:
        pid = int(E["pid"][n])
        if not rec.exists_point3D(pid):
            continue
        iid, j = int(E["image"][n]), int(E["p2d"][n])
        if rec.image(iid).points2D[j].has_point3D():
            rec.delete_observation(iid, j)
            removed += 1
    keep = ~bad
    alive = np.array([rec.exists_point3D(int(p)) for p in pids])
    keep &= alive[inv_pid]
    rec_elements[id(rec)] = {k: v[keep] for k, v in E.items()}
    return removed


def _loss_type(name: str):
    import pycolmap

    return {"trivial": pycolmap.LossFunctionType.TRIVIAL, "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
            "cauchy": pycolmap.LossFunctionType.CAUCHY, "huber": pycolmap.LossFunctionType.HUBER}[name]


def _degenerate(positions: np.ndarray) -> bool:
    """Camera centres (nearly) on a line or a point: pose-prior alignment (Sim3) is ill-posed."""
    if len(positions) < 3:
        return True
    sv = np.linalg.svd(positions - positions.mean(0), compute_uv=False)
    return bool(sv[0] < 1e-6 or sv[1] < 1e-3 * sv[0])


def bundle_adjust(rec, cfg: RefineConfig, priors: dict[int, np.ndarray] | None = None,
                  constant_images: set[int] | None = None) -> dict:
    """Global BA over every registered image and point (``cfg.ba_rounds`` rounds with outlier removal).

    ``priors``: image id -> prior camera centre (world, metres): pose-prior BA (RGB-D metric scale),
    std ``cfg.prior_position_sigma_m``. Without priors: gauge fixed (first camera, one coordinate
    of the second) unless ``constant_images`` fixes poses. Returns numbers for ``stats.json``.
    """
    import pycolmap

    out = {"reproj_before_px": mean_reprojection_error(rec), "rounds": [], "removed_observations": 0}
    use_priors = bool(priors)
    if use_priors:
        pos = np.array([priors[i] for i in sorted(priors)])
        if _degenerate(pos):
            log.warning("camera centres are collinear: pose-prior BA cannot align; fixing the gauge instead")
            use_priors = False
    for r in range(cfg.ba_rounds):
        opts = pycolmap.BundleAdjustmentOptions()
        opts.refine_focal_length = cfg.refine_intrinsics
        opts.refine_principal_point = False
        opts.refine_extra_params = False
        opts.refine_sensor_from_rig = False  # the virtual depth camera is rigid
        opts.print_summary = False
        opts.ceres.loss_function_type = _loss_type(cfg.loss)
        opts.ceres.loss_function_scale = cfg.loss_scale_px
        opts.ceres.solver_options.max_num_iterations = cfg.max_iterations
        opts.ceres.solver_options.num_threads = cfg.threads
        opts.ceres.solver_options.function_tolerance = cfg.function_tolerance  # relative cost change: stop at the tail
        opts.ceres.solver_options.parameter_tolerance = 1e-8
        conf = pycolmap.BundleAdjustmentConfig()
        reg = sorted(rec.reg_image_ids())
        for iid in reg:
            conf.add_image(iid)
        if not cfg.refine_intrinsics:
            conf.set_constant_cam_intrinsics(CAMERA_ID)
        if constant_images:
            for iid in constant_images:
                if iid in reg:
                    conf.set_constant_rig_from_world_pose(rec.image(iid).frame_id)
        if use_priors:
            plist = []
            for iid in reg:
                if iid not in priors:
                    continue
                p = pycolmap.PosePrior()
                p.pose_prior_id = iid
                p.corr_data_id = rec.image(iid).data_id
                p.position = np.asarray(priors[iid], np.float64)
                p.position_covariance = np.eye(3) * cfg.prior_position_sigma_m ** 2
                p.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
                plist.append(p)
            popts = pycolmap.PosePriorBundleAdjustmentOptions()
            popts.alignment_ransac.max_error = 3.0 * cfg.prior_position_sigma_m + _prior_spread(rec, priors)
            ba = pycolmap.create_pose_prior_bundle_adjuster(opts, popts, conf, plist, rec)
        else:
            if not constant_images:
                if rec.exists_camera(VIRTUAL_CAMERA_ID):  # depth fixes the scale: fix the first pose only
                    conf.set_constant_rig_from_world_pose(rec.image(reg[0]).frame_id)
                else:
                    conf.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
            ba = pycolmap.create_default_bundle_adjuster(opts, conf, rec)
        t_solve = time.perf_counter()
        summary = ba.solve()
        t_solve = time.perf_counter() - t_solve
        removed = filter_observations(rec, cfg.max_reproj_error_px)
        out["removed_observations"] += removed
        out["rounds"].append({"termination": str(summary.termination_type).split(".")[-1],
                              "iterations": _iterations(summary), "solve_s": round(t_solve, 3),
                              "reproj_px": mean_reprojection_error(rec), "removed": removed})
        if removed <= 0.002 * max(1, out.get("observations", 0) or rec.compute_num_observations()):
            break  # (almost) nothing dropped: another round would not move anything
    out["reproj_after_px"] = mean_reprojection_error(rec)
    out["pose_priors"] = use_priors
    log.info("bundle adjustment: reprojection %.3f -> %.3f px, %d observations dropped",
             out["reproj_before_px"], out["reproj_after_px"], out["removed_observations"])
    return out


def _iterations(summary) -> int | None:
    """Ceres iterations of a solve (from its brief report: 'Iterations: N')."""
    m = re.search(r"Iterations:\s*(\d+)", summary.brief_report())
    return int(m.group(1)) if m else None


def _prior_spread(rec, priors: dict[int, np.ndarray]) -> float:
    """RANSAC threshold headroom: how far the current centres already are from the priors (90th pct)."""
    d = [np.linalg.norm(rec.image(i).projection_center() - priors[i]) for i in priors if rec.exists_image(i)]
    return float(np.percentile(d, 90)) if d else 0.0
