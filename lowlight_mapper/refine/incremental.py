"""Merging VO segments into one frame.

Where the VO lost track it restarted in a new frame of its own (``kf_segment`` changes). The
segments are joined by loop matches between them (:mod:`.loops`): appearance candidates across
segments, ORB + fundamental RANSAC + PnP with depth (the recording's, or the segment's own sparse
points) give the pose of a keyframe of one segment in the frame of another; the segment is then
moved rigidly (RGB-D) or by a similarity (monocular: the scale ratio from the matched points'
depths in both segments). Segments are placed greedily from the largest one, strongest links
first. Segments no loop places (and every segment with ``incremental: always``) go to pycolmap's
incremental mapper: a COLMAP database (``pycolmap.Database``) gets one image per keyframe, the KLT
observations (and loop matches) as keypoints, matches between keyframes that share at least
``cfg.incremental_min_matches`` tracks or a loop, and their two-view geometries; the mapper's
largest model is aligned to the reference segment's VO poses (Sim(3) by Umeyama: metric again
for RGB-D) and every segment it registered is moved onto it (rigidly for RGB-D, Sim(3) for
monocular). A segment nothing reaches is appended where the previous one ended (counted as
unconnected). The cross-segment matches are returned to become shared tracks in the bundle
adjustment.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..geometry import invert_pose
from .colmap import build_reconstruction
from .config import RefineConfig
from .loops import Loop, SparseDepth, detect_loops, loop_edges_consistent, loop_scale
from .trackdir import TrackData

log = logging.getLogger(__name__)


def _sim3_poses(P: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.array(P, copy=True)
    out[:, :3, :3] = R @ P[:, :3, :3]
    out[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    return out


def merge_segments(cfg: RefineConfig, data: TrackData, kf_poses: np.ndarray, load_grey, depth_loader,
                   work_dir: Path | None = None, feature_cache: dict | None = None) -> tuple[np.ndarray, dict, list[Loop]]:
    """(keyframe poses in one frame, numbers for stats.json, cross-segment loops)."""
    segs, counts = np.unique(data.kf_segment, return_counts=True)
    info = {"segments_merged": 0, "segments_unconnected": 0, "merge_method": "loops"}
    poses = np.array(kf_poses, copy=True)
    if len(segs) < 2 and cfg.incremental != "always":
        return poses, info, []
    loops: list[Loop] = []
    if load_grey is not None:
        rec, _, _ = build_reconstruction(data.intrinsics, data.kf_frames, poses, data.obs_kf, data.obs_track,
                                         data.obs_uv, data.obs_depth_m, cfg)
        from .stage import _points_per_kf

        xyz, per_kf = _points_per_kf(rec, data.num_keyframes)
        depth_at = SparseDepth(data.intrinsics, poses, xyz, per_kf, depth_loader=depth_loader)
        found = detect_loops(data.intrinsics, data.kf_frames, data.kf_segment, poses, load_grey, depth_at, cfg,
                             cache=feature_cache)
        loops = [lp for lp in found if data.kf_segment[lp.kf_a] != data.kf_segment[lp.kf_b]]
        for lp in loops:
            lp.depth_is_measured = depth_loader is not None
        seg_depth = depth_at
    elif len(segs) > 1:
        log.warning("no keyframe images for loop matches between segments; only the incremental mapper can join them")
    ref = int(segs[np.argmax(counts)])
    placed = {ref}
    used: list[Loop] = []
    mono = data.mode == "mono"
    while len(placed) < len(segs):
        best = None
        for lp in loops:
            sa, sb = int(data.kf_segment[lp.kf_a]), int(data.kf_segment[lp.kf_b])
            if (sa in placed) != (sb in placed) and (best is None or lp.inliers > best.inliers):
                best = lp
        if best is None:
            break
        sa, sb = int(data.kf_segment[best.kf_a]), int(data.kf_segment[best.kf_b])
        if sa in placed:  # move b's segment: T_b -> T_a @ a_from_b
            target, src_k, moving = poses[best.kf_a] @ best.a_from_b, best.kf_b, sb
        else:  # move a's segment: T_a -> T_b @ b_from_a
            target, src_k, moving = poses[best.kf_b] @ invert_pose(best.a_from_b), best.kf_a, sa
        s = 1.0
        if mono:
            s = _scale_ratio(best, data, seg_depth, moving_is_b=(moving == sb))
        R = target[:3, :3] @ poses[src_k, :3, :3].T
        t = target[:3, 3] - s * R @ poses[src_k, :3, 3]
        m = data.kf_segment == moving
        poses[m] = _sim3_poses(poses[m], s, R, t)
        placed.add(moving)
        info["segments_merged"] += 1
        log.info("segment %d joined to segment %d by loop %d-%d (%d inliers, scale %.3f)", moving,
                 sa if moving == sb else sb, best.kf_a, best.kf_b, best.inliers, s)
    if cfg.incremental != "always" and len(placed) < len(segs) and not _segments_linked(data, loops):
        # the mapper's database holds KLT matches (within a segment unless a track spans two) and the loops'
        # matches: with neither between segments no model can join them (it took 30 s for nothing on a video)
        log.info("incremental mapping skipped: no track or loop match links the segments")
        info["incremental"] = "skipped: no matches between segments"
    elif cfg.incremental == "always" or len(placed) < len(segs):
        try:
            moved, n_reg, mapped_poses = incremental_mapping_merge(cfg, data, poses, loops, ref, placed, work_dir)
        except Exception as e:  # the mapper is a fallback; the loops' placement stands
            log.warning("incremental mapping failed (%s: %s); keeping the loop-based placement", type(e).__name__, e)
            moved, n_reg, mapped_poses = {}, 0, {}
        for sgi, (Tm, reg) in moved.items():
            m = data.kf_segment == sgi
            poses[m] = _sim3_poses(poses[m], Tm.s, Tm.R, Tm.t)
            if sgi not in placed:
                placed.add(sgi)
                info["segments_merged"] += 1
        if cfg.incremental == "always" and mapped_poses:
            for k, T in mapped_poses.items():  # the mapper's keyframe poses initialise the BA
                poses[k] = T
            info["merge_method"] = "incremental"
        if moved:
            info["merge_method"] = "loops+incremental"
        info["incremental_registered_keyframes"] = int(n_reg)  # in the mapper's largest model
    # segments no loop reaches: start where the previous keyframe ended
    for sgi in segs:
        sgi = int(sgi)
        if sgi in placed:
            continue
        m = np.nonzero(data.kf_segment == sgi)[0]
        prev = m[0] - 1
        if prev >= 0:
            delta = poses[prev] @ invert_pose(poses[m[0]])
            poses[m] = delta @ poses[m]
        placed.add(sgi)
        info["segments_unconnected"] += 1
    used = loop_edges_consistent(loops, poses)
    return poses, info, used


def _segments_linked(data: TrackData, loops: list[Loop]) -> bool:
    """Whether a KLT track or a loop's matches join keyframes of two different segments."""
    if any(data.kf_segment[lp.kf_a] != data.kf_segment[lp.kf_b] for lp in loops):
        return True
    seg = data.kf_segment[data.obs_kf]
    o = np.lexsort((seg, data.obs_track))
    t, sg = data.obs_track[o], seg[o]
    return bool(np.any((t[1:] == t[:-1]) & (sg[1:] != sg[:-1])))


def _scale_ratio(lp: Loop, data: TrackData, depth_at: SparseDepth, moving_is_b: bool) -> float:
    """Monocular: scale of the placed segment over the moving one, from the loop points' depths in both."""
    r = loop_scale(lp, data.intrinsics, depth_at)  # a's scale / b's scale
    return r if moving_is_b else 1.0 / r


def write_database(path: Path, data: TrackData, loops: list[Loop], min_matches: int, max_gap: int = 8) -> int:
    """COLMAP database of the keyframes: KLT (+ loop) keypoints, matches, two-view geometries; returns #pairs."""
    import pycolmap

    from .colmap import make_camera

    K = data.num_keyframes
    order = np.argsort(data.obs_kf, kind="stable")
    counts = np.bincount(data.obs_kf, minlength=K)
    start = np.r_[0, np.cumsum(counts)[:-1]]
    p2d = np.empty(len(data.obs_kf), np.int64)
    p2d[order] = np.arange(len(order)) - np.repeat(start, counts)
    kps = [data.obs_uv[order[start[k]:start[k] + counts[k]]] for k in range(K)]
    pairs: dict[tuple[int, int], list] = {}
    # KLT: keyframes that share tracks (up to max_gap keyframes apart)
    o2 = np.lexsort((data.obs_kf, data.obs_track))
    tr, kf, pt = data.obs_track[o2], data.obs_kf[o2], p2d[o2]
    for g in range(1, max_gap + 1):
        same = (tr[g:] == tr[:-g])
        i = np.nonzero(same)[0]
        for a, b, pa, pb in zip(kf[i], kf[i + g], pt[i], pt[i + g]):
            pairs.setdefault((int(a), int(b)), []).append((int(pa), int(pb)))
    # loops: their matches become extra keypoints of both keyframes
    for lp in loops:
        a, b = lp.kf_a, lp.kf_b
        ia = len(kps[a]) + np.arange(len(lp.uv_a))
        ib = len(kps[b]) + np.arange(len(lp.uv_b))
        kps[a] = np.vstack([kps[a], lp.uv_a])
        kps[b] = np.vstack([kps[b], lp.uv_b])
        pairs.setdefault((a, b), []).extend(zip(ia.tolist(), ib.tolist()))
    if path.exists():
        path.unlink()
    db = pycolmap.Database.open(str(path))
    try:
        cam = make_camera(data.intrinsics)
        cam.has_prior_focal_length = True
        db.write_camera(cam, use_camera_id=True)
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(cam.sensor_id)
        db.write_rig(rig, use_rig_id=True)
        for k in range(K):
            img = pycolmap.Image(name=f"{int(data.kf_frames[k]):06d}.grey.png", camera_id=1, image_id=k + 1)
            fr = pycolmap.Frame(frame_id=k + 1, rig_id=1)
            fr.add_data_id(img.data_id)
            db.write_frame(fr, use_frame_id=True)
            img.frame_id = k + 1
            db.write_image(img, use_image_id=True)
            db.write_keypoints(k + 1, np.asarray(kps[k], np.float32).reshape(-1, 2))
        n = 0
        for (a, b), mm in pairs.items():
            if len(mm) < min_matches:
                continue
            mm = np.unique(np.array(mm, np.uint32), axis=0)
            db.write_matches(a + 1, b + 1, mm)
            tvg = pycolmap.estimate_calibrated_two_view_geometry(cam, np.asarray(kps[a], np.float64), cam,
                                                                 np.asarray(kps[b], np.float64), mm)
            db.write_two_view_geometry(a + 1, b + 1, tvg)
            n += 1
    finally:
        db.close()
    return n


@contextmanager
def colmap_log_quiet():
    """COLMAP's own (glog) log lines only at DEBUG: the incremental mapper writes ~5 lines per image it registers to
    stderr, hundreds in a run. Errors still show."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    if not log.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 2  # glog: 0 INFO, 1 WARNING, 2 ERROR
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def incremental_mapping_merge(cfg: RefineConfig, data: TrackData, poses: np.ndarray, loops: list[Loop], ref: int,
                              placed: set[int], work_dir: Path | None) -> tuple[dict, int, dict]:
    """Run pycolmap's incremental mapper.

    Returns ``({segment: (Sim3 onto the merged frame, #registered)}, #registered keyframes,
    {keyframe: world_from_cam in the merged frame})`` (the last only with ``incremental: always``).
    """
    import tempfile

    import pycolmap

    from ..geometry import Sim3, umeyama

    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="refine-incremental-")
        work_dir = Path(tmp.name)
    work_dir = Path(work_dir)
    (work_dir / "models").mkdir(parents=True, exist_ok=True)
    try:
        n_pairs = write_database(work_dir / "database.db", data, loops, cfg.incremental_min_matches)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.ba_refine_focal_length = cfg.refine_intrinsics
        opts.ba_refine_extra_params = False
        opts.ba_refine_principal_point = False
        opts.min_model_size = 3
        opts.num_threads = cfg.threads  # 1 (default): the mapper gives the same model every run
        opts.random_seed = 0
        opts.extract_colors = False  # the database has no image files
        opts.mapper.init_min_tri_angle = 4.0  # keyframes of a walk: short baselines
        with colmap_log_quiet():
            recs = pycolmap.incremental_mapping(str(work_dir / "database.db"), str(work_dir), str(work_dir / "models"),
                                                opts)
    finally:
        if tmp is not None:
            tmp.cleanup()
    if not recs:
        log.warning("incremental mapping: no model from %d keyframe pairs", n_pairs)
        return {}, 0, {}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    K = data.num_keyframes
    mapped = {}
    for iid in rec.reg_image_ids():
        if 1 <= iid <= K:
            mapped[iid - 1] = rec.image(iid).projection_center(), rec.image(iid).cam_from_world().matrix()
    log.info("incremental mapping: %d models, the largest registers %d of %d keyframes (%d pairs)", len(recs),
             len(mapped), K, n_pairs)
    # merged frame <- mapper frame: from the placed segments' keyframes (already in the merged, metric frame)
    anchor = [k for k in mapped if int(data.kf_segment[k]) in placed]
    if len(anchor) < 3:
        return {}, len(mapped), {}
    src = np.array([mapped[k][0] for k in anchor])
    dst = poses[anchor, :3, 3]
    to_merged = umeyama(src, dst, with_scale=True)
    out = {}
    mono = data.mode == "mono"
    mp: dict = {}
    if cfg.incremental == "always":
        for k, (_, cfw) in mapped.items():
            T = np.eye(4)
            T[:3, :4] = cfw
            mp[k] = Sim3(1.0, to_merged.R, to_merged.t).apply_poses(np.linalg.inv(T)[None])[0]
            mp[k][:3, 3] = to_merged.apply_points(mapped[k][0][None])[0]
    for sgi in np.unique(data.kf_segment):
        sgi = int(sgi)
        ks = [k for k in mapped if int(data.kf_segment[k]) == sgi]
        if len(ks) < 3 or (sgi in placed and cfg.incremental != "always") or sgi == ref:
            continue
        target = to_merged.apply_points(np.array([mapped[k][0] for k in ks]))
        R_tgt = np.stack([to_merged.R @ mapped[k][1][:3, :3].T for k in ks])  # world_from_cam rotations
        M = np.einsum("kij,klj->il", R_tgt, poses[ks, :3, :3])  # sum of R_tgt R_vo^T
        U, _, Vt = np.linalg.svd(M)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        p = poses[ks, :3, 3] @ R.T
        s_ = 1.0
        if mono:
            pc, tc = p - p.mean(0), target - target.mean(0)
            s_ = float((pc * tc).sum() / max((pc * pc).sum(), 1e-12))
        out[sgi] = (Sim3(s_, R, target.mean(0) - s_ * p.mean(0)), len(ks))
    return out, len(mapped), mp
