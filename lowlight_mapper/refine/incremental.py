"""Merging VO segments into one frame.

Where the VO lost track it restarted in a new frame of its own (``kf_segment`` changes). The
segments are joined by loop matches between them (:mod:`.loops`): appearance candidates across
segments, ORB + fundamental RANSAC + PnP with depth (the recording's, or the segment's own sparse
points) give the pose of a keyframe of one segment in the frame of another; the segment is then
moved rigidly (RGB-D) or by a similarity (monocular: the scale ratio from the matched points'
depths in both segments). Segments are placed greedily from the largest one, strongest links
first; a segment no loop reaches is appended where the previous one ended (and counted as not
merged). The cross-segment matches are returned to become shared tracks in the bundle adjustment.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..geometry import invert_pose
from .colmap import build_reconstruction
from .config import RefineConfig
from .loops import Loop, SparseDepth, detect_loops, loop_edges_consistent
from .trackdir import TrackData

log = logging.getLogger(__name__)


def _sim3_poses(P: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.array(P, copy=True)
    out[:, :3, :3] = R @ P[:, :3, :3]
    out[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    return out


def merge_segments(cfg: RefineConfig, data: TrackData, kf_poses: np.ndarray, load_grey, depth_loader,
                   work_dir: Path | None = None) -> tuple[np.ndarray, dict, list[Loop]]:
    """(keyframe poses in one frame, numbers for stats.json, cross-segment loops)."""
    segs, counts = np.unique(data.kf_segment, return_counts=True)
    info = {"segments_merged": 0, "segments_unconnected": 0, "merge_method": "loops"}
    poses = np.array(kf_poses, copy=True)
    if len(segs) < 2:
        return poses, info, []
    loops: list[Loop] = []
    if load_grey is not None:
        rec, _, _ = build_reconstruction(data.intrinsics, data.kf_frames, poses, data.obs_kf, data.obs_track,
                                         data.obs_uv, data.obs_depth_m, cfg)
        from .stage import _points_per_kf

        xyz, per_kf = _points_per_kf(rec, data.num_keyframes)
        depth_at = SparseDepth(data.intrinsics, poses, xyz, per_kf, depth_loader=depth_loader)
        found = detect_loops(data.intrinsics, data.kf_frames, data.kf_segment, poses, load_grey, depth_at, cfg)
        loops = [lp for lp in found if data.kf_segment[lp.kf_a] != data.kf_segment[lp.kf_b]]
        for lp in loops:
            lp.depth_is_measured = depth_loader is not None
        seg_depth = depth_at
    else:
        log.warning("segments cannot be merged without the enhanced frames; appending them end to end")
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
            uv_m, Xa = best.uv_b, None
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


def _scale_ratio(lp: Loop, data: TrackData, depth_at: SparseDepth, moving_is_b: bool) -> float:
    """Monocular: scale of the placed segment over the moving one, from the loop points' depths in both."""
    Xa = data.intrinsics.backproject(lp.uv_a, lp.depth_a)
    b_from_a = invert_pose(lp.a_from_b)
    zb_in_a_scale = (Xa @ b_from_a[:3, :3].T + b_from_a[:3, 3])[:, 2]
    zb_own = depth_at(lp.kf_b, lp.uv_b)
    ok = (zb_own > 0) & (zb_in_a_scale > 0)
    if ok.sum() < 5:
        return 1.0
    r = float(np.median(zb_in_a_scale[ok] / zb_own[ok]))  # a's scale / b's scale
    return r if moving_is_b else 1.0 / r
