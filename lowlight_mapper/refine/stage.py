"""The refine stage: ``20_track/`` in, a bundle-adjusted COLMAP model and a refined trajectory out.

Steps (each logged and counted in ``stats.json``):

1. load the track folder (:mod:`.trackdir`);
1b. opt-in (``ba_keyframes`` stride | parallax, ``ba_max_tracks_per_keyframe``): only a subset of the keyframes /
   tracks goes on (:func:`ba_keyframe_mask`, :func:`ba_track_mask`); the keyframes left out are posed in step 5 as
   non-keyframes are;
2. several VO segments (or ``incremental: always``): merge them into one frame
   (:mod:`.incremental`: loop matches across segments place a segment rigidly; pycolmap's
   incremental mapper on a database of KLT + loop matches for what loops do not connect);
3. loop closure on the VO poses (:mod:`.loops`): candidates near in pose (and predicted to see the
   same points), verified revisits -> pose graph;
4. one reconstruction (:mod:`.colmap`) from the (pose-graph) poses with the loop matches as shared
   tracks, bundle-adjusted: RGB-D with depth as virtual stereo residuals (metric scale;
   ``rgbd_scale: priors`` uses pose priors at the VO positions). ``ba_before_loops`` adds a BA
   before the loop search (the old two-BA flow);
4b. safeguard (:mod:`.safeguard`): RGB-D: a focal-length self-calibration tests the camera model
   (rejected -> the VO poses are kept, ``camera_rejected``); held-out tracks and step changes judge
   the result against the VO; failing with loops -> redone without them; failing without -> the VO
   poses are kept;
4c. dense depth (:mod:`.depthgraph`, ``depth_graph``; RGB-D with the recording's depth): each keyframe's depth
   cloud registered (point-to-plane ICP) to its neighbours' clouds; ``auto`` where the camera check rejected the
   BA (refines the VO poses kept), judged by held-out depth pairs; ``always`` also after an accepted BA, judged by
   the held-out colour tracks; rejected -> the poses stay;
5. every frame with a VO pose is re-anchored to its neighbouring keyframes (relative VO motion from
   the keyframe before and after, blended by time), so the TSDF uses every frame;
6. write ``sparse/{cameras,images,points3D}.bin``, ``sparse.ply`` (grey sampled at the
   observations), ``trajectory.tum``, ``loops.txt``, ``stats.json``.

Deterministic by default (``threads: 1``, fixed RANSAC seeds, stable orderings): the same track
folder gives the same poses, bit for bit.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np

from ..errors import StageError
from ..geometry import Trajectory, invert_pose
from .colmap import (build_reconstruction, bundle_adjust, export_model, forget, initialise_points, keyframe_poses,
                     mean_reprojection_error, virtual_baseline_m, VIRTUAL_CAMERA_ID)
from .config import RefineConfig
from .loops import SparseDepth, detect_loops, loop_scale, loop_edges_consistent, odometry_edges, optimise_pose_graph
from .safeguard import camera_check, first_real_images, holdout_mask, judge, residual_noise_px
from .trackdir import TrackData, load_track_dir

log = logging.getLogger(__name__)

STAGE_VERSION = 6  # 3: camera-model check in the safeguard (camera_rejected); 4: depth refinement (depth_graph:
# auto); 5: camera check with a 1 % focal tolerance + split-half test; 6: its full fit on every point up to
# 50 000 observations


def _image_names(data: TrackData) -> list[str]:
    return [f"{int(f):06d}.grey.png" for f in data.kf_frames]


def _points_per_kf(rec, K: int) -> tuple[np.ndarray, list[np.ndarray]]:
    ids = list(rec.point3D_ids())
    xyz = np.array([rec.point3D(p).xyz for p in ids]).reshape(-1, 3)
    pos = {p: i for i, p in enumerate(ids)}
    per = [[] for _ in range(K)]
    for p in ids:
        for el in rec.point3D(p).track.elements:
            if el.image_id <= K:
                per[el.image_id - 1].append(pos[p])
    return xyz, [np.array(sorted(set(v)), np.int64) for v in per]


def _initial_points_per_kf(data: TrackData, kf_poses: np.ndarray, cfg: RefineConfig):
    """Points of the tracks at the given poses (no BA; as :func:`_points_per_kf` returns them)."""
    pts, _ = initialise_points(data.intrinsics, kf_poses, data.obs_kf, data.obs_track, data.obs_uv, data.obs_depth_m,
                               cfg)
    xyz = np.array([X for X, _ in pts.values()]).reshape(-1, 3)
    per = [[] for _ in range(data.num_keyframes)]
    for i, (_, idx) in enumerate(pts.values()):
        for k in data.obs_kf[idx]:
            per[int(k)].append(i)
    return xyz, [np.array(sorted(set(v)), np.int64) for v in per]


def _scene_depth(kf_poses: np.ndarray, xyz: np.ndarray, per_kf: list[np.ndarray]) -> float | None:
    """Median depth of the points in the keyframes that see them (model units), None without points."""
    z = []
    for k, ids in enumerate(per_kf):
        if len(ids):
            cfw = invert_pose(kf_poses[k])
            z.append(xyz[ids] @ cfw[2, :3] + cfw[2, 3])
    z = np.concatenate(z) if z else np.zeros(0)
    z = z[z > 0]
    return float(np.median(z)) if len(z) else None


class _Model:
    """Builds and bundle-adjusts the reconstruction for given keyframe poses (+ loop tracks)."""

    def __init__(self, cfg: RefineConfig, data: TrackData):
        self.cfg = cfg
        self.data = data
        self.rgbd = data.mode == "rgbd"
        self.baseline = (virtual_baseline_m(data.intrinsics, data.obs_depth_m, cfg)
                         if self.rgbd and cfg.rgbd_scale in ("depth", "both") else None)
        self.use_priors = self.rgbd and (cfg.rgbd_scale in ("priors", "both") or self.baseline is None)
        self.obs_grey = np.full(len(data.obs_kf), np.nan)  # grey at each observation, filled as keyframes are loaded
        held = holdout_mask(data.obs_track, cfg.holdout_fraction) if cfg.safeguard else np.zeros(len(data.obs_kf), bool)
        if held.all():
            held[:] = False
        self.train = np.nonzero(~held)[0]  # observations bundle adjustment sees
        self.held = np.nonzero(held)[0]  # the safeguard's held-out tracks
        self.last_obs = None  # (obs_kf, point2D index, grey) of the last build
        self.noise = None  # (rec, reprojection noise px) measured right after rec's bundle adjustment
        self.first = None  # (rec, point id -> first keyframe image id), taken at the same time

    def held_out(self):
        """(obs_kf, obs_track, obs_uv, obs_depth_m) of the held-out tracks, or None."""
        if len(self.held) == 0:
            return None
        d, h = self.data, self.held
        return d.obs_kf[h], d.obs_track[h], d.obs_uv[h], d.obs_depth_m[h]

    def sampling_loader(self, load_grey):
        """``load_grey`` that also samples the grey value at the loaded keyframe's observations (for colours)."""
        if load_grey is None:
            return None
        d = self.data
        kf_of = {int(f): k for k, f in enumerate(d.kf_frames)}
        order = np.argsort(d.obs_kf, kind="stable")
        bounds = np.searchsorted(d.obs_kf[order], np.arange(d.num_keyframes + 1))

        def sample(f: int, g):  # (observation rows of keyframe f, their grey values) or None; no side effects
            k = kf_of.get(int(f))
            if g is None or k is None:
                return None
            m = order[bounds[k]:bounds[k + 1]]
            xy = np.round(d.obs_uv[m]).astype(np.int64)
            xy[:, 0] = np.clip(xy[:, 0], 0, g.shape[1] - 1)
            xy[:, 1] = np.clip(xy[:, 1], 0, g.shape[0] - 1)
            return m, g[xy[:, 1], xy[:, 0]]

        def keep(sampled) -> None:
            if sampled is not None:
                self.obs_grey[sampled[0]] = sampled[1]

        def load(f: int):
            g = load_grey(f)
            keep(sample(f, g))
            return g

        load.reads_recording = getattr(load_grey, "reads_recording", False)
        # for loop detection's worker thread: read and sample there, keep the samples here (only for the
        # keyframes it actually uses, so the points' colours are those of the sequential code)
        load.parts = (load_grey, sample, keep)
        load.thread_safe = getattr(load_grey, "thread_safe", False)
        return load

    def colour_points(self, rec, load_grey) -> int:
        """Grey colours of ``rec``'s points: the mean over the observations sampled when keyframes were loaded;
        keyframes are loaded for the points that have none yet (those covering most of them first)."""
        if self.last_obs is None:
            return 0
        obs_kf, p2d, grey = self.last_obs
        n0 = len(self.train)
        grey = grey.copy()
        grey[:n0] = np.where(np.isnan(grey[:n0]), self.obs_grey[self.train], grey[:n0])
        if load_grey is not None:
            scale = int(p2d.max()) + 1 if len(p2d) else 1
            lut = dict(zip(((obs_kf + 1) * scale + p2d).tolist(), range(len(p2d))))
            bare = []  # per point without a sampled observation: the keyframes that see it
            for pid in rec.point3D_ids():
                els = [lut.get(e.image_id * scale + e.point2D_idx) for e in rec.point3D(pid).track.elements]
                els = [m for m in els if m is not None]
                if els and not np.any(np.isfinite(grey[els])):
                    bare.append({int(obs_kf[m]) for m in els if obs_kf[m] < self.data.num_keyframes})
            while bare:
                counts: dict[int, int] = {}
                for kfs in bare:
                    for k in kfs:
                        counts[k] = counts.get(k, 0) + 1
                if not counts:
                    break
                k = min(counts, key=lambda x: (-counts[x], x))
                load_grey(int(self.data.kf_frames[k]))
                bare = [kfs for kfs in bare if k not in kfs]
            grey[:n0] = np.where(np.isnan(grey[:n0]), self.obs_grey[self.train], grey[:n0])
        value = {(int(k) + 1, int(j)): g for k, j, g in zip(obs_kf, p2d, grey) if np.isfinite(g)}
        n = 0
        for pid in rec.point3D_ids():
            p = rec.point3D(pid)
            v = [value[(e.image_id, e.point2D_idx)] for e in p.track.elements if (e.image_id, e.point2D_idx) in value]
            if v:
                g = int(round(float(np.mean(v))))
                p.color = np.array([g, g, g], np.uint8)
                n += 1
        return n

    def run(self, kf_poses: np.ndarray, loops=(), priors: np.ndarray | None = None):
        d = self.data
        tr = self.train
        obs_kf, obs_track, obs_uv, obs_depth = d.obs_kf[tr], d.obs_track[tr], d.obs_uv[tr], d.obs_depth_m[tr]
        grey = self.obs_grey[tr]
        residual = None
        if loops:
            nxt = int(d.obs_track.max()) + 1 if len(d.obs_track) else 0
            ek, et, eu, ed, er = [obs_kf], [obs_track], [obs_uv], [obs_depth], [np.ones(len(obs_kf), bool)]
            eg = [grey]
            for lp in loops:
                n = len(lp.uv_a)
                ids = np.arange(nxt, nxt + n)
                nxt += n
                # the loop point starts at its depth in keyframe a; only a measured depth becomes a residual
                ek += [np.full(n, lp.kf_a), np.full(n, lp.kf_b)]
                et += [ids, ids]
                eu += [lp.uv_a, lp.uv_b]
                ed += [lp.depth_a, np.zeros(n)]
                er += [np.full(n, bool(lp.depth_is_measured and self.cfg.loop_depth_residuals)), np.zeros(n, bool)]
                ga = np.full(n, np.nan) if lp.grey_a is None else np.asarray(lp.grey_a, np.float64)
                eg += [ga, np.full(n, np.nan)]
            obs_kf, obs_track, obs_uv, obs_depth = (np.concatenate(ek), np.concatenate(et), np.concatenate(eu),
                                                    np.concatenate(ed))
            residual = np.concatenate(er)
            grey = np.concatenate(eg)
        rec, p2d, st = build_reconstruction(d.intrinsics, d.kf_frames, kf_poses, obs_kf, obs_track, obs_uv, obs_depth,
                                            self.cfg, image_names=_image_names(d), baseline_m=self.baseline,
                                            obs_depth_residual=residual)
        self.last_obs = (obs_kf, p2d, grey)
        pri = None
        if self.use_priors:
            src = kf_poses if priors is None else priors
            pri = {k + 1: src[k, :3, 3] for k in range(d.num_keyframes)}
        ba = bundle_adjust(rec, self.cfg, pri)
        if (self.cfg.safeguard and self.cfg.camera_check and not self.cfg.refine_intrinsics
                and rec.exists_camera(VIRTUAL_CAMERA_ID)):
            # the camera check's noise estimate, while the element index makes it a vectorised pass (the same
            # number as the check's own loop over the tracks)
            self.noise = (rec, residual_noise_px(rec, d.num_keyframes))
            if self.cfg.camera_check_split:  # the split test's points per half, from the same index
                self.first = (rec, first_real_images(rec, d.num_keyframes))
        forget(rec)
        return rec, st, ba

    def noise_of(self, rec) -> float | None:
        """The reprojection noise measured right after ``rec``'s bundle adjustment (None: not this model)."""
        return self.noise[1] if self.noise is not None and self.noise[0] is rec else None

    def first_of(self, rec) -> dict | None:
        """:func:`first_real_images` of ``rec`` taken right after its bundle adjustment (None: not this model)."""
        return self.first[1] if self.first is not None and self.first[0] is rec else None


def _reanchor(data: TrackData, kf_refined: np.ndarray) -> Trajectory:
    """Refined poses for every frame with a VO pose: VO motion from the keyframes before/after, blended by time.

    The neighbours are found per frame; the products and the slerp run batched (the same floating-point operations
    per frame as one ``Slerp`` per frame: the trajectory is bit for bit the one of the per-frame loop)."""
    from scipy.spatial.transform import Rotation

    fidx, ts, vo = data.frame_pose_table()
    kf_frames = data.kf_frames
    kf_vo = data.kf_world_from_cam
    seg_of_frame = dict(zip(data.frame_index.tolist(), data.frame_segment.tolist()))
    kf_t = dict(zip(fidx.tolist(), ts.tolist()))
    same_of: dict = {}
    rows, kp_of, kn_of, w_of = [], [], [], []
    for n, (f, t) in enumerate(zip(fidx.tolist(), ts.tolist())):
        s = seg_of_frame.get(int(f))
        same = same_of.get(s)
        if same is None:
            same = same_of[s] = np.nonzero(data.kf_segment == s)[0] if s is not None else np.arange(len(kf_frames))
        if len(same) == 0:
            continue
        before = same[kf_frames[same] <= f]
        after = same[kf_frames[same] >= f]
        kp = int(before[-1]) if len(before) else -1
        kn = int(after[0]) if len(after) else -1
        w = -1.0  # one neighbour (or the frame is a keyframe): its re-anchored pose
        if kp >= 0 and kn >= 0 and kp != kn:
            ta = kf_t.get(int(kf_frames[kp]), None)
            tb = kf_t.get(int(kf_frames[kn]), None)
            w = 0.5 if ta is None or tb is None or tb <= ta else float(np.clip((t - ta) / (tb - ta), 0, 1))
        elif kp < 0:
            kp, kn = kn, -1
        rows.append(n)
        kp_of.append(kp)
        kn_of.append(kn)
        w_of.append(w)
    if not rows:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    rows, kp_of, kn_of, w_of = np.array(rows), np.array(kp_of), np.array(kn_of), np.array(w_of)
    anchor = np.array([kf_refined[k] @ invert_pose(kf_vo[k]) for k in range(len(kf_frames))]).reshape(-1, 4, 4)
    out_T = anchor[kp_of] @ vo[rows]
    two = w_of >= 0
    if np.any(two):
        A = out_T[two]
        B = anchor[kn_of[two]] @ vo[rows[two]]
        w = w_of[two]
        ra, rb = Rotation.from_matrix(A[:, :3, :3]), Rotation.from_matrix(B[:, :3, :3])
        rot = ra * Rotation.from_rotvec((ra.inv() * rb).as_rotvec() * w[:, None])  # Slerp([0, 1], [a, b])(w)
        T = np.tile(np.eye(4), (len(w), 1, 1))
        T[:, :3, :3] = rot.as_matrix()
        T[:, :3, 3] = (1 - w)[:, None] * A[:, :3, 3] + w[:, None] * B[:, :3, 3]
        out_T[two] = T
    return Trajectory(ts[rows], out_T)


def _write_model(rec, out_dir: Path) -> None:
    sparse = out_dir / "sparse"
    tmp = out_dir / f".sparse.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    if sparse.exists():
        shutil.rmtree(sparse)
    os.replace(tmp, sparse)
    ply_tmp = out_dir / f".sparse.ply.tmp-{os.getpid()}"
    rec.export_PLY(str(ply_tmp))
    os.replace(ply_tmp, out_dir / "sparse.ply")


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def refine_stage(cfg: RefineConfig, seq, frames, track_dir: str | Path, out_dir: str | Path) -> dict:
    """Refine the track stage's output; see the module docstring. Returns the numbers of ``stats.json``."""
    t0 = time.perf_counter()
    cfg.validate()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    few = _too_few_keyframes(Path(track_dir))
    if few is not None:
        return _pass_through(Path(track_dir), out_dir, few, t0)
    data = load_track_dir(track_dir)
    K = data.num_keyframes
    stats: dict = {"mode": data.mode, "keyframes": K, "frames_with_pose": len(data.trajectory),
                   "observations_in": int(len(data.obs_kf)), "tracks_in": int(len(np.unique(data.obs_track))),
                   "segments_in": int(len(data.segments)), "loops_found": 0, "segments_merged": 0}
    timings: dict = {}
    if cfg.ba_keyframes != "all":  # ---- 1b. fewer keyframes in the BA (opt-in) ----------------------------
        t = time.perf_counter()
        keep = ba_keyframe_mask(cfg, data)
        data = data.subset_keyframes(keep)
        cfg, stats["ba_keyframes"] = _scaled_loop_config(cfg, K, data.num_keyframes)
        stats["ba_keyframes"].update(mode=cfg.ba_keyframes, kept=data.num_keyframes, observations=len(data.obs_kf))
        log.info("refine: %d of %d keyframes bundle-adjusted (ba_keyframes: %s), %d of %d observations; the others "
                 "are re-anchored as non-keyframes", data.num_keyframes, K, cfg.ba_keyframes, len(data.obs_kf),
                 stats["observations_in"])
        K = data.num_keyframes
        timings["ba_keyframes_s"] = round(time.perf_counter() - t, 3)
    if cfg.ba_max_tracks_per_keyframe > 0:
        t = time.perf_counter()
        n0 = len(data.obs_kf)
        data = data.subset_observations(ba_track_mask(cfg, data))
        stats["ba_tracks"] = {"max_per_keyframe": cfg.ba_max_tracks_per_keyframe, "observations": len(data.obs_kf),
                              "tracks": int(len(np.unique(data.obs_track)))}
        log.info("refine: %d of %d observations in the BA (ba_max_tracks_per_keyframe %d)", len(data.obs_kf), n0,
                 cfg.ba_max_tracks_per_keyframe)
        timings["ba_tracks_s"] = round(time.perf_counter() - t, 3)
    kf_poses = data.kf_world_from_cam.copy()
    depth_loader = _depth_loader(seq, data, depth_only=frames is not None)
    clouds: dict = {}  # keyframe -> the depth step's pixels, kept whenever a keyframe's depth is read (loops read some)
    raw_depth_loader = depth_loader
    if depth_loader is not None and cfg.depth_graph != "never" and data.mode == "rgbd":
        depth_loader = _cloud_keeping_loader(depth_loader, data, cfg, clouds)
    if cfg.depth_edge_check and depth_loader is not None and data.mode == "rgbd":
        t = time.perf_counter()
        stats["depth_at_edges_dropped"] = _drop_edge_depths(data, depth_loader)
        timings["depth_check_s"] = round(time.perf_counter() - t, 3)
    model = _Model(cfg, data)
    stats["rgbd_scale"] = ("depth" if model.baseline else "") + ("+priors" if model.use_priors else "")
    stats["virtual_baseline_m"] = model.baseline
    loops_all = []

    # ---- 2. segments ---------------------------------------------------------------------------
    n_seg = len(data.segments)
    want_merge = cfg.enabled and (cfg.incremental == "always" or (cfg.incremental == "auto" and n_seg > 1))
    load_grey = model.sampling_loader(_grey_loader(frames, seq, data))
    feat_cache: dict = {}  # keyframe ORB features, shared by segment merging and loop closure
    if want_merge:
        from .incremental import merge_segments

        t = time.perf_counter()
        kf_poses, merge_info, seg_loops = merge_segments(cfg, data, kf_poses, load_grey, depth_loader,
                                                         work_dir=out_dir / ".incremental", feature_cache=feat_cache)
        shutil.rmtree(out_dir / ".incremental", ignore_errors=True)
        stats.update(merge_info)
        loops_all += seg_loops
        timings["merge_s"] = round(time.perf_counter() - t, 3)

    kf_vo = kf_poses.copy()  # what the refinement must not be worse than (VO, segments merged)
    seg_links = list(loops_all)
    if not cfg.enabled:
        rec, st, _ = _build_only(model, kf_poses)
        ba = {"reproj_before_px": mean_reprojection_error(rec), "reproj_after_px": mean_reprojection_error(rec)}
    else:
        want_loops = cfg.loop_closure and load_grey is not None
        rec = None
        ba = None
        detected = list(loops_all)  # every verified loop (the depth graph's loop edges, kept or not by the safeguard)
        if cfg.ba_before_loops or not want_loops:
            # ---- 3. bundle adjustment at the VO (merged) poses -----------------------------------
            t = time.perf_counter()
            rec, st, ba = model.run(kf_poses, loops_all)
            kf_poses = keyframe_poses(rec, K, kf_poses)
            timings["ba_s"] = round(time.perf_counter() - t, 3)
        # ---- 4. loop closure -> pose graph -> one bundle adjustment -------------------------------
        if want_loops:
            t = time.perf_counter()
            xyz, per_kf = _points_per_kf(rec, K) if rec is not None else _initial_points_per_kf(data, kf_poses, cfg)
            depth_at = SparseDepth(data.intrinsics, kf_poses, xyz, per_kf, depth_loader=depth_loader)
            found = detect_loops(data.intrinsics, data.kf_frames, data.kf_segment, kf_poses, load_grey, depth_at, cfg,
                                 cache=feat_cache, scene_depth=_scene_depth(kf_poses, xyz, per_kf))
            measured = depth_loader is not None
            for lp in found:
                lp.depth_is_measured = measured
            found = loop_edges_consistent(found, kf_poses)
            fresh = {(lp.kf_a, lp.kf_b) for lp in found}
            found += [lp for lp in loops_all if (lp.kf_a, lp.kf_b) not in fresh]  # segment links found earlier
            timings["loop_detect_s"] = round(time.perf_counter() - t, 3)
            kf_start = kf_poses
            if found:
                t = time.perf_counter()
                mono = data.mode == "mono"
                edges = []
                for lp in found:
                    Z = lp.a_from_b.copy()
                    if mono:  # the scale drift between the loop's ends
                        Z[:3, :3] *= loop_scale(lp, data.intrinsics, depth_at)
                    edges.append((lp.kf_a, lp.kf_b, Z))
                kf_start = optimise_pose_graph(kf_poses, odometry_edges(kf_poses, data.kf_segment), edges, sim3=mono,
                                               sigma_rot_deg=cfg.pgo_sigma_deg, sigma_trans_m=cfg.pgo_sigma_m,
                                               loop_sigma_scale=cfg.pgo_loop_sigma_scale)
                timings["pose_graph_s"] = round(time.perf_counter() - t, 3)
            if found or rec is None:
                t = time.perf_counter()
                rec, st, ba2 = model.run(kf_start, found)
                kf_poses = keyframe_poses(rec, K, kf_start)
                if ba is None:
                    ba = ba2
                else:
                    ba["loop_ba"] = ba2
                    ba["reproj_after_px"] = ba2["reproj_after_px"]
                timings["loop_ba_s" if found else "ba_s"] = round(time.perf_counter() - t, 3)
            loops_all = found
            detected = list(found)
        stats["reproj_vo_px"] = ba["reproj_before_px"]
        # ---- 4b. safeguard: never worse than VO ----------------------------------------------------
        if cfg.safeguard:
            t = time.perf_counter()
            rec, st, ba, kf_poses, loops_all, guard = _safeguard(cfg, model, data, kf_vo, kf_poses, rec, st, ba,
                                                                 loops_all, seg_links)
            stats["safeguard"] = guard
            timings["safeguard_s"] = round(time.perf_counter() - t, 3)
        stats["loops_found"] = len(loops_all)
        # ---- 4c. dense-depth refinement (RGB-D) ----------------------------------------------------
        rejected = stats.get("safeguard", {}).get("decision") == "camera_rejected"
        if cfg.depth_graph == "always" or (cfg.depth_graph == "auto" and rejected):
            t = time.perf_counter()
            res = _depth_graph(cfg, data, kf_poses, raw_depth_loader, detected, loops_all, model, rec,
                               stats.get("safeguard"), clouds)
            if res is not None:
                kf_poses, stats["depth_graph"] = res
                if stats["depth_graph"]["decision"] == "accepted":  # the model holds the poses written
                    rec, st, _ = _build_only(model, kf_poses)
                    ba = dict(ba, reproj_after_px=mean_reprojection_error(rec))
            timings["depth_graph_s"] = round(time.perf_counter() - t, 3)
        elif cfg.depth_graph == "auto":
            log.info("depth graph: not run (auto: only where the camera check rejects the BA; it was %s)",
                     stats.get("safeguard", {}).get("decision", "not judged"))
    model_out = export_model(rec, K, st.keypoints)
    stats.update({"points": int(model_out.num_points3D()), "observations": int(model_out.compute_num_observations()),
                  "tracks_triangulated": int(st.points), "tracks_rejected": int(st.tracks_rejected),
                  "tracks_short": int(st.tracks_short),
                  "reproj_before_px": ba["reproj_before_px"], "reproj_after_px": ba["reproj_after_px"],
                  "reproj_model_px": mean_reprojection_error(model_out), "ba": ba,
                  "camera_in": data.intrinsics.to_dict(),
                  "camera_out": {"model": "PINHOLE", "params_fx_fy_cx_cy": [float(v) for v in model_out.camera(1).params]}})
    # ---- 5. every frame ------------------------------------------------------------------------
    traj = _reanchor(data, kf_poses)
    if len(traj) == 0:
        raise StageError(f"{track_dir}: no frame could be re-anchored to a keyframe")
    # ---- 6. files ------------------------------------------------------------------------------
    t = time.perf_counter()
    stats["points_coloured"] = model.colour_points(model_out, load_grey) if frames is not None or seq is not None else 0
    timings["colour_s"] = round(time.perf_counter() - t, 3)
    _last_frame.clear()
    _write_model(model_out, out_dir)
    traj.write_tum(out_dir / "trajectory.tum", header="refined by lowlight-mapper refine (pycolmap bundle adjustment)")
    lines = ["# kf_a kf_b frame_a frame_b inliers similarity  (keyframe indices into tracks.npz)"]
    kf_index = data.extra.get("kf_index")  # ba_keyframes: the kept keyframes' indices into tracks.npz
    for lp in loops_all:
        a, b = (lp.kf_a, lp.kf_b) if kf_index is None else (int(kf_index[lp.kf_a]), int(kf_index[lp.kf_b]))
        lines.append(f"{a} {b} {int(data.kf_frames[lp.kf_a])} {int(data.kf_frames[lp.kf_b])} "
                     f"{lp.inliers} {lp.similarity:.4f}")
    _write_text(out_dir / "loops.txt", "\n".join(lines) + "\n")
    stats["frames_out"] = len(traj)
    timings["total_s"] = round(time.perf_counter() - t0, 3)
    stats["time"] = timings
    _write_text(out_dir / "stats.json", json.dumps(stats, indent=2, default=_json) + "\n")
    log.info("refine: %d keyframes, %d points, %d loops, reprojection %.2f -> %.2f px, safeguard %s, %.1f s",
             stats["keyframes"], stats["points"], stats["loops_found"], stats["reproj_before_px"],
             stats["reproj_after_px"],
             stats.get("safeguard", {}).get("decision", "off"), timings["total_s"])
    out = {"keyframes": stats["keyframes"], "frames": len(traj), "points": stats["points"],
           "loops_found": stats["loops_found"],
           "segments_merged": stats["segments_merged"], "reproj_before_px": stats["reproj_before_px"],
           "reproj_after_px": stats["reproj_after_px"], "seconds": timings["total_s"],
           "safeguard": stats.get("safeguard", {}).get("decision", "off"),
           "depth_graph": stats.get("depth_graph", {}).get("decision", "not run"),
           "files": ["sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin", "sparse.ply", "trajectory.tum",
                     "loops.txt", "stats.json"]}
    if "ba_keyframes" in stats:
        out["ba_keyframes"] = stats["ba_keyframes"]["kept"]
    return out


def ba_keyframe_mask(cfg: RefineConfig, data: TrackData) -> np.ndarray:
    """(K,) bool: the keyframes ``cfg.ba_keyframes`` keeps in the bundle adjustment (all for ``all``).

    Per VO segment, its first and last keyframe always. ``stride``: every ``ba_keyframe_stride``-th. ``parallax``:
    walking the segment, the candidate keyframe ``j`` is compared with the last kept one over the tracks both see;
    when ``j`` shares fewer than ``ba_keyframe_min_shared`` of the kept one's tracks or their median displacement
    exceeds ``ba_keyframe_parallax_px``, keyframe ``j - 1`` is kept (so kept neighbours stay within the limits;
    ``j`` itself when ``j - 1`` is the kept one)."""
    K = data.num_keyframes
    keep = np.zeros(K, bool)
    if cfg.ba_keyframes == "all":
        keep[:] = True
        return keep
    order = np.argsort(data.obs_kf, kind="stable")
    bounds = np.searchsorted(data.obs_kf[order], np.arange(K + 1))

    def tracks(k: int):
        m = order[bounds[k]:bounds[k + 1]]
        t = data.obs_track[m]
        u, first = np.unique(t, return_index=True)  # a track once per keyframe
        return u, data.obs_uv[m[first]]

    for seg in np.unique(data.kf_segment):
        ks = np.nonzero(data.kf_segment == seg)[0]
        keep[ks[0]] = keep[ks[-1]] = True
        if cfg.ba_keyframes == "stride":
            keep[ks[::cfg.ba_keyframe_stride]] = True
            continue
        last = int(ks[0])
        t_last, uv_last = tracks(last)
        j_i = 1
        while j_i < len(ks):
            j = int(ks[j_i])
            t_j, uv_j = tracks(j)
            common, ia, ib = np.intersect1d(t_last, t_j, assume_unique=True, return_indices=True)
            share = len(common) / max(len(t_last), 1)
            moved = float(np.median(np.linalg.norm(uv_j[ib] - uv_last[ia], axis=1))) if len(common) else np.inf
            if share < cfg.ba_keyframe_min_shared or moved > cfg.ba_keyframe_parallax_px:
                prev = int(ks[j_i - 1])
                new = j if prev == last else prev
                keep[new] = True
                last = new
                t_last, uv_last = tracks(last)
                if new == prev:
                    continue  # compare j again with the keyframe just kept
            j_i += 1
    return keep


def ba_track_mask(cfg: RefineConfig, data: TrackData) -> np.ndarray:
    """(M,) bool over the observations: the tracks ``ba_max_tracks_per_keyframe`` keeps (all when 0). Longest tracks
    first (ties: lower id); a track is kept while one of its keyframes has fewer kept tracks than the limit; the
    safeguard's held-out tracks always stay (it judges on the same tracks as without the limit)."""
    n = cfg.ba_max_tracks_per_keyframe
    if n <= 0 or len(data.obs_kf) == 0:
        return np.ones(len(data.obs_kf), bool)
    tid, inv = np.unique(data.obs_track, return_inverse=True)
    length = np.bincount(inv, minlength=len(tid))
    order = np.lexsort((tid, -length))
    by_track = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[by_track], np.arange(len(tid) + 1))
    count = np.zeros(data.num_keyframes, np.int64)
    keep_t = np.zeros(len(tid), bool)
    held = holdout_mask(tid, cfg.holdout_fraction) if cfg.safeguard else np.zeros(len(tid), bool)
    keep_t |= held
    for i in order:
        if held[i]:
            continue
        kfs = data.obs_kf[by_track[bounds[i]:bounds[i + 1]]]
        if np.any(count[kfs] < n):
            keep_t[i] = True
            count[kfs] += 1
    return keep_t[inv]


def _scaled_loop_config(cfg: RefineConfig, k_all: int, k_kept: int) -> tuple[RefineConfig, dict]:
    """``cfg`` with the loop search's keyframe counts scaled by ``k_kept / k_all`` (``ba_keyframe_scale_loops``),
    and the values used."""
    from dataclasses import replace

    lowest = {"loop_min_gap_keyframes": 2, "loop_query_stride": 1, "loop_query_stride_segments": 1,
              "loop_query_skip": 0}
    if cfg.ba_keyframe_scale_loops and k_kept < k_all:
        r = k_kept / k_all
        cfg = replace(cfg, **{n: max(lo, int(round(getattr(cfg, n) * r))) for n, lo in lowest.items()})
    return cfg, {n: getattr(cfg, n) for n in lowest}


def _cloud_keeping_loader(depth_loader, data: TrackData, cfg: RefineConfig, kept: dict):
    """``depth_loader`` that also keeps the pixels the depth step uses (1/16 of the image), so no depth is read twice."""
    from .depthgraph import strided_depth

    def load(k: int):
        d = depth_loader(k)
        if k not in kept:
            kept[k] = None if d is None else strided_depth(d, cfg)
        return d

    return load


def _depth_graph(cfg: RefineConfig, data: TrackData, kf_poses, depth_loader, detected, loops_in_poses, model, rec,
                 guard: dict | None, clouds: dict | None = None):
    """Step 4c: the dense-depth refinement on the poses the BA / safeguard kept; None (logged) when it cannot run.

    Judged against its input by the held-out colour tracks where the camera model passed its check (colour
    evidence is then unbiased), else (``camera_rejected``: the colour focal is off, reprojection would penalise
    any depth-based pose) by held-out depth pairs."""
    from .depthgraph import refine_with_depth_graph

    if data.mode != "rgbd":
        log.info("depth graph: skipped (monocular recording: no depth)")
        return None
    if depth_loader is None:
        log.info("depth graph: skipped (no depth images: the recording is needed, e.g. --recording)")
        return None
    kept = {id(lp) for lp in loops_in_poses}
    in_poses = [lp for lp in detected if id(lp) in kept]
    not_in = [lp for lp in detected if id(lp) not in kept]
    # loops the poses hold start from the poses; loops the safeguard dropped start from their measured pose
    judge_colour = None
    held = model.held_out()
    camera_ok = guard is not None and guard.get("camera", {"ok": True}).get("ok", True) \
        and guard.get("decision") != "camera_rejected"
    if cfg.safeguard and camera_ok and held is not None:
        intr_rec = _camera_of(rec, data)
        kf_in = kf_poses.copy()

        def judge_colour(poses):
            return judge(cfg, intr_rec, kf_in, poses, data.kf_segment, held, intr_refined=intr_rec)

    return refine_with_depth_graph(cfg, data.intrinsics, kf_poses, data.kf_segment, depth_loader, in_poses,
                                   loops_measured=not_in, judge_colour=judge_colour, clouds=clouds)


def _too_few_keyframes(track_dir: Path) -> int | None:
    """Number of keyframes when it is under 2 (nothing to bundle-adjust), else None."""
    npz = track_dir / "tracks.npz"
    if not npz.is_file():
        return None  # load_track_dir raises the precise error
    try:
        with np.load(npz, allow_pickle=False) as z:
            k = len(z["kf_frames"]) if "kf_frames" in z.files else None
    except (ValueError, OSError):
        return None
    return k if k is not None and k < 2 else None


def _pass_through(track_dir: Path, out_dir: Path, n_kf: int, t0: float) -> dict:
    """Fewer than two keyframes (e.g. a monocular camera that never moved enough to initialise):
    nothing to refine. Keep the VO trajectory as it is, write an empty model, say so in the stats."""
    import pycolmap

    from ..geometry import Intrinsics, Trajectory

    reason = f"only {n_kf} keyframe(s) in {track_dir / 'tracks.npz'}: nothing to refine, VO poses kept"
    log.warning("refine: %s", reason)
    src = track_dir / "trajectory.tum"
    traj = Trajectory.read_tum(src, allow_empty=True) if src.is_file() and src.stat().st_size > 0 else None
    if traj is not None and len(traj) == 0:
        traj = None
        reason += " (no frame has a pose: tracking never started)"
    if traj is not None:
        traj.write_tum(out_dir / "trajectory.tum", header="not refined: " + reason)
    else:  # no pose to keep (read_tum reads every pose line there is, or raises)
        _write_text(out_dir / "trajectory.tum", "# not refined: " + reason + "\n")
    rec = pycolmap.Reconstruction()
    ij = track_dir / "intrinsics.json"
    if ij.is_file():
        k = Intrinsics.from_dict(json.loads(ij.read_text()))
        cam = pycolmap.Camera(model="PINHOLE", width=k.width, height=k.height, params=[k.fx, k.fy, k.cx, k.cy],
                              camera_id=1)
        rec.add_camera(cam)
    (out_dir / "sparse").mkdir(exist_ok=True)
    rec.write(str(out_dir / "sparse"))
    _write_text(out_dir / "sparse.ply", "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                "property float y\nproperty float z\nend_header\n")
    _write_text(out_dir / "loops.txt", "# kf_a kf_b frame_a frame_b inliers similarity  (keyframe indices into tracks.npz)\n")
    n = 0 if traj is None else len(traj)
    stats = {"skipped": reason, "keyframes": n_kf, "frames_out": n, "points": 0, "loops_found": 0,
             "segments_merged": 0, "time": {"total_s": round(time.perf_counter() - t0, 3)}}
    _write_text(out_dir / "stats.json", json.dumps(stats, indent=2) + "\n")
    return {"keyframes": n_kf, "frames": n, "points": 0, "loops_found": 0, "segments_merged": 0,
            "skipped": reason, "seconds": stats["time"]["total_s"],
            "files": ["sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin", "sparse.ply", "trajectory.tum",
                      "loops.txt", "stats.json"]}


def _drop_edge_depths(data: TrackData, depth_loader) -> int:
    """RGB-D: forget observation depths that sit on a depth edge (5x5 window spread > 3 %) or disagree
    with the recording's depth there; corners like edges, and one pixel off an edge is the background."""
    probe = SparseDepth(data.intrinsics, data.kf_world_from_cam, np.zeros((0, 3)), [], depth_loader=depth_loader)
    dropped = 0
    depth = data.obs_depth_m.copy()
    for k in range(data.num_keyframes):
        m = np.nonzero((data.obs_kf == k) & (depth > 0))[0]
        if len(m) == 0:
            continue
        d = probe(k, data.obs_uv[m])
        if not np.any(d > 0) and probe._cache.get(k) is None:
            continue  # no depth image for this keyframe: keep the tracker's values
        bad = ~((d > 0) & (np.abs(d - depth[m]) < 0.03 * d))
        depth[m[bad]] = 0.0
        dropped += int(bad.sum())
        probe._cache.pop(k, None)
    data.obs_depth_m = depth
    log.info("depth check: %d of %d observation depths on depth edges dropped", dropped, int((data.obs_depth_m >= 0).sum()))
    return dropped


def _json(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _safeguard(cfg: RefineConfig, model: _Model, data: TrackData, kf_vo, kf_poses, rec, st, ba, loops, seg_links):
    """Judge the refinement against the VO (see :mod:`.safeguard`); redo without loops, else keep the VO poses."""
    held = model.held_out()
    cam = None
    if cfg.camera_check and not cfg.refine_intrinsics and rec.exists_camera(VIRTUAL_CAMERA_ID):
        cam = camera_check(cfg, rec, data.num_keyframes, split=False,  # the split half: on the kept refinement below
                           noise_px=model.noise_of(rec))
        if not cam["ok"]:  # BA on a camera model the data reject: not trusted over the VO (loops or not)
            log.warning("safeguard: the camera model is not confirmed (%s); keeping the VO poses. Set camera.fx/fy or "
                        "refine.refine_intrinsics to use the bundle adjustment", cam["message"])
            return _keep_vo(model, kf_vo, ba, seg_links, {"decision": "camera_rejected", "camera": cam, "checks": []})
    verdict = judge(cfg, data.intrinsics, kf_vo, kf_poses, data.kf_segment, held, intr_refined=_camera_of(rec, data))
    guard = {"decision": "accepted", "checks": [verdict]}
    if cam is not None:
        guard["camera"] = cam
    if verdict["ok"] and not _split_ok(cfg, model, rec, data, guard):
        return _keep_vo(model, kf_vo, ba, seg_links, guard)
    if verdict["ok"]:
        log.info("safeguard: refinement accepted (held-out tracks %.3f -> %.3f px, largest step change %.3f m)",
                 verdict.get("holdout_vo_px", float("nan")), verdict.get("holdout_refined_px", float("nan")),
                 verdict.get("step_change_max_m", float("nan")))
        return rec, st, ba, kf_poses, loops, guard
    log.warning("safeguard: refinement rejected: %s", "; ".join(verdict["reasons"]))
    fresh = [lp for lp in loops if all(lp is not s for s in seg_links)]
    if fresh:  # the loops bent it: bundle-adjust the VO poses with the segment links only
        rec2, st2, ba2 = model.run(kf_vo, seg_links)
        kf2 = keyframe_poses(rec2, data.num_keyframes, kf_vo)
        v2 = judge(cfg, data.intrinsics, kf_vo, kf2, data.kf_segment, held, intr_refined=_camera_of(rec2, data))
        guard["checks"].append(v2)
        if v2["ok"] and not _split_ok(cfg, model, rec2, data, guard):
            return _keep_vo(model, kf_vo, ba, seg_links, guard)
        if v2["ok"]:
            log.warning("safeguard: kept the bundle adjustment without the %d loop(s)", len(fresh))
            guard["decision"] = "loops_rejected"
            guard["loops_rejected"] = len(fresh)
            ba2["rejected_loop_ba"] = {k: v for k, v in ba.items() if k != "loop_ba"}
            return rec2, st2, ba2, kf2, list(seg_links), guard
    log.warning("safeguard: keeping the VO poses (the model holds the VO poses and their triangulated tracks)")
    guard["decision"] = "vo_kept"
    return _keep_vo(model, kf_vo, ba, seg_links, guard)


def _split_ok(cfg: RefineConfig, model: _Model, rec, data: TrackData, guard: dict) -> bool:
    """The camera check's split-half test on the refinement about to be kept (``guard['camera']`` updated; a
    failure sets the decision ``camera_rejected``)."""
    cam = guard.get("camera")
    if cam is None or not cfg.camera_check_split:
        return True
    from .safeguard import camera_split_check

    guard["camera"] = cam = camera_split_check(cfg, rec, data.num_keyframes, cam, first=model.first_of(rec))
    if cam["ok"]:
        return True
    log.warning("safeguard: the camera model is not confirmed (%s); keeping the VO poses. Set camera.fx/fy or "
                "refine.refine_intrinsics to use the bundle adjustment", cam["message"])
    guard["decision"] = "camera_rejected"
    return False


def _keep_vo(model: _Model, kf_vo, ba: dict, seg_links, guard: dict):
    """The safeguard's result when the VO poses are kept: the model rebuilt at them, the rejected BA's figures."""
    rec, st, _ = _build_only(model, kf_vo)
    ba_kept = {"reproj_before_px": ba["reproj_before_px"], "reproj_after_px": mean_reprojection_error(rec),
               "rejected": {k: v for k, v in ba.items() if k != "loop_ba"}}
    return rec, st, ba_kept, kf_vo.copy(), list(seg_links), guard


def _camera_of(rec, data: TrackData):
    """The model's camera 1 as Intrinsics (fx, fy change with ``refine_intrinsics``)."""
    from ..geometry import Intrinsics

    fx, fy, cx, cy = [float(v) for v in rec.camera(1).params[:4]]
    return Intrinsics(data.intrinsics.width, data.intrinsics.height, fx, fy, cx, cy)


def _build_only(model: _Model, kf_poses):
    d = model.data
    tr = model.train
    rec, p2d, st = build_reconstruction(d.intrinsics, d.kf_frames, kf_poses, d.obs_kf[tr], d.obs_track[tr], d.obs_uv[tr],
                                        d.obs_depth_m[tr], model.cfg, image_names=_image_names(d))
    model.last_obs = (d.obs_kf[tr], p2d, model.obs_grey[tr])
    return rec, st, None


def _grey_loader(frames, seq=None, data: TrackData | None = None):
    """Keyframe grey images: the enhanced FrameStore, else the recording's own frames (random access)."""
    if frames is not None:
        def load(f: int):
            return frames.grey(f) if f in frames else None

        load.thread_safe = True  # reads of a written store (once its index and memory map are open: the caller's first read)
        return load
    if seq is None or not getattr(seq, "random_access", False):
        return None
    intr = data.intrinsics if data is not None else None

    def load_seq(f: int):
        fr = _read_frame(seq, f)
        g = None if fr is None else fr.grey_u8
        if g is None:
            return None
        if intr is not None and g is not None and g.shape != (intr.height, intr.width):
            return None
        return g

    load_seq.reads_recording = True
    return load_seq


_last_frame: dict = {}  # one frame of one sequence: grey and depth of a keyframe are read once, not twice


def _read_frame(seq, f: int, depth_only: bool = False):
    """Frame ``f`` of ``seq`` (the last one read is kept); ``depth_only``: without decoding colour
    where the reader can skip it (grey then comes from the enhanced FrameStore)."""
    key = (id(seq), int(f), bool(depth_only))
    if _last_frame.get("key") != key:
        try:
            if depth_only and getattr(seq, "partial_random_access", False):
                fr = next(iter(seq.iter_frames([int(f)], color=False, depth=True)), None)
            else:
                fr = seq[int(f)]
        except (IndexError, TypeError):
            return None
        _last_frame.clear()
        _last_frame.update(key=key, frame=fr)
    return _last_frame["frame"]


def _depth_loader(seq, data: TrackData, depth_only: bool = False):
    if seq is None or not getattr(seq, "has_depth", False) or not getattr(seq, "random_access", False):
        return None
    intr = data.intrinsics

    def load(k: int):
        fr = _read_frame(seq, int(data.kf_frames[k]), depth_only)
        if fr is None:
            return None
        d = fr.depth_m
        if d is None or d.shape != (intr.height, intr.width):
            return None
        return d

    return load
