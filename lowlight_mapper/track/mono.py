"""Monocular back end: two-view start, PnP against a local map, new points at keyframes.

The scale is arbitrary (not observable from one camera): the two-view start fixes it so that the
median depth of the first points is 1, and it is said so in the log and in the outputs
(``scale: arbitrary`` in ``trajectory.tum``'s header and the stage summary).

1. Start of a segment: the first frame is the reference; tracks are followed until their median
   parallax passes ``mono_init_parallax_px``; then the essential matrix (RANSAC), ``recoverPose``
   (cheirality), triangulation; points must lie in front of both cameras, reproject within the
   RANSAC threshold and see each other under at least ``mono_min_angle_deg``. With at least
   ``mono_min_init_points`` of them (or, once fewer than half of the reference's tracks are left,
   ``mono_init_relaxed_points`` under ``mono_init_relaxed_angle_deg``) the map starts, the two
   frames become keyframes and the frames between them get their poses by PnP (they are ``lost``
   until then, ``tracked`` after).
2. Tracking: PnP RANSAC (seeded) + motion prior + LM on the tracks that carry a map point.
3. Keyframes (parallax / tracked share): tracks without a point are triangulated between the
   current keyframe and the oldest keyframe that saw them: with ``mono_tri_first_obs`` the track's
   first keyframe of the segment even when it has left the window (the longest baseline; in a turn the
   window spans only ~12 frames), then the window's keyframes (the last ``mono_local_map_keyframes``,
   0 = ``local_map_keyframes``; points of dead tracks outside it are forgotten), oldest first (angle at least
   ``mono_ba_min_angle_deg`` with the local bundle adjustment, else ``mono_min_angle_deg``; reprojection
   within 2 x ``ransac_threshold_px`` in both); then, with ``mono_local_ba``,
   a local bundle adjustment (pycolmap, in memory) over the last ``mono_ba_keyframes`` keyframes
   and the points they see twice or more, the oldest two keyframes held fixed (gauge and scale):
   poses of the other keyframes (their rows in the trajectory too) and points refined, points that
   still reproject worse than 2 x ``ransac_threshold_px`` in a window keyframe dropped.
4. Loss: relocalisation against recent keyframes (LK from their images + PnP), then after
   ``lost_frames_new_segment`` frames a new segment with a new two-view start (a new scale).
"""

from __future__ import annotations

import logging

import numpy as np

from ..geometry import Intrinsics, invert_pose
from .config import TrackConfig
from .vo import FrameResult, Keyframe, TrackerBase, reprojection_errors, shuffled, solve_pnp

log = logging.getLogger(__name__)


def triangulate(K: np.ndarray, cfw_a: np.ndarray, cfw_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
                max_err_px: float, min_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear triangulation of pixel pairs seen from cameras ``a`` and ``b`` (cam_from_world each).

    Returns (points (N, 3) world, ok mask): in front of both cameras, reprojection error below
    ``max_err_px`` in both, triangulation angle above ``min_angle_deg``.
    """
    import cv2

    if len(uv_a) == 0:
        return np.zeros((0, 3)), np.zeros(0, bool)
    Pa = K @ cfw_a[:3, :]
    Pb = K @ cfw_b[:3, :]
    X = cv2.triangulatePoints(Pa, Pb, uv_a.T.astype(np.float64), uv_b.T.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (X[:3] / X[3]).T
    ok = np.isfinite(X).all(axis=1)
    X = np.where(ok[:, None], X, 0.0)
    ea = reprojection_errors(K, cfw_a, X, uv_a)
    eb = reprojection_errors(K, cfw_b, X, uv_b)
    ok &= (ea < max_err_px) & (eb < max_err_px)
    ca = invert_pose(cfw_a)[:3, 3]
    cb = invert_pose(cfw_b)[:3, 3]
    ra, rb = X - ca, X - cb
    with np.errstate(divide="ignore", invalid="ignore"):
        cosang = np.sum(ra * rb, axis=1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    ok &= cosang < np.cos(np.radians(min_angle_deg))
    return X, ok


class MonoTracker(TrackerBase):
    """Monocular KLT VO with an arbitrary scale (see the module docstring)."""

    mode = "mono"

    def __init__(self, cfg: TrackConfig, intrinsics: Intrinsics):
        super().__init__(cfg, intrinsics)
        self.map_xyz: dict[int, np.ndarray] = {}
        self.map_kf: dict[int, int] = {}
        self.ref = None  # two-view start: (index, timestamp, ids, uv, grey, base_pose)
        self.pending: list[tuple[FrameResult, np.ndarray, np.ndarray]] = []  # frames waiting for the start
        self.initialised = False
        self._scale_logged = False
        self.first_kf: dict[int, int] = {}  # track id -> index (in self.keyframes) of its first keyframe observation

    # ---- keyframes and map -------------------------------------------------------------------
    def _add_keyframe(self, index, timestamp, pose, ids, uv, grey) -> Keyframe:
        kf = Keyframe(index, timestamp, self.segment, pose.copy(), ids.copy(), uv.astype(np.float64).copy(),
                      np.zeros(len(ids)), grey=grey)
        kf.extra["pos"] = {int(t): k for k, t in enumerate(ids.tolist())}
        self.keyframes.append(kf)
        n = len(self.keyframes) - 1
        fk = self.first_kf
        for t in kf.extra["pos"]:
            if t not in fk or self.keyframes[fk[t]].segment != self.segment:
                fk[t] = n
        return kf

    def _triangulate_new(self, kf: Keyframe) -> int:
        """Triangulate kf's tracks that have no point: with ``mono_tri_first_obs`` first against the keyframe that
        saw the track first when that one is older than the window (the longest baseline), then against the older
        keyframes of the window, oldest first."""
        cfg = self.cfg
        n_win = cfg.mono_local_map_keyframes or cfg.local_map_keyframes
        older = [k for k in self.recent_keyframes(n_win + 1) if k is not kf][::-1]  # oldest first
        todo = {int(t): i for i, t in enumerate(kf.ids.tolist()) if int(t) not in self.map_xyz}
        cfw_b = invert_pose(kf.world_from_cam)
        min_angle = cfg.mono_ba_min_angle_deg if cfg.mono_local_ba else cfg.mono_min_angle_deg
        groups: list[tuple[Keyframe, list[tuple[int, int, int]]]] = []
        if cfg.mono_tri_first_obs:
            # tracks first seen by a keyframe older than the window: that observation first (the longest baseline)
            win = {id(k) for k in older}
            by_kf: dict[int, list[tuple[int, int, int]]] = {}
            for t, i in todo.items():
                j = self.first_kf.get(t)
                if j is not None:
                    a_kf = self.keyframes[j]
                    if a_kf is not kf and id(a_kf) not in win and a_kf.segment == kf.segment:
                        by_kf.setdefault(j, []).append((t, i, a_kf.extra["pos"][t]))
            groups = [(self.keyframes[j], pairs) for j, pairs in sorted(by_kf.items())]
        added = 0
        for a_kf, pairs in groups + [(k, None) for k in older]:
            if not todo:
                break
            if pairs is None:
                pairs = [(t, i, a_kf.extra["pos"][t]) for t, i in todo.items() if t in a_kf.extra["pos"]]
            else:
                pairs = [p for p in pairs if p[0] in todo]
            if not pairs:
                continue
            X, good = triangulate(self.K, invert_pose(a_kf.world_from_cam), cfw_b, a_kf.uv[[p[2] for p in pairs]],
                                  kf.uv[[p[1] for p in pairs]], 2.0 * cfg.ransac_threshold_px, min_angle)
            for (t, _, _), x, g in zip(pairs, X, good):
                if g:
                    self.map_xyz[t] = x
                    self.map_kf[t] = len(self.keyframes) - 1
                    todo.pop(t, None)
                    added += 1
        kf.extra["xyz"] = {int(t): self.map_xyz[int(t)] for t in kf.ids.tolist() if int(t) in self.map_xyz}
        # forget points of dead tracks outside the window
        live = set(kf.ids.tolist())
        oldest = len(self.keyframes) - 1 - n_win
        for t in [t for t, k in self.map_kf.items() if k < oldest and t not in live]:
            del self.map_xyz[t]
            del self.map_kf[t]
        for t in [t for t in self.first_kf if t not in live]:
            del self.first_kf[t]
        self.release_images(max(cfg.reloc_keyframes, 2))
        return added

    def _local_ba(self) -> dict | None:
        """Local bundle adjustment over the last ``mono_ba_keyframes`` keyframes of the segment (the oldest two
        fixed) and the map points they see at least twice; poses, points and the keyframes' ``xyz`` updated,
        points that still reproject badly dropped. Returns numbers for the log, None when nothing ran."""
        import pycolmap

        cfg = self.cfg
        win = self.recent_keyframes(cfg.mono_ba_keyframes)[::-1]  # oldest first
        if len(win) < 3:
            return None
        mx = self.map_xyz
        obs: dict[int, list[tuple[int, int]]] = {}
        kps, kp_ids = [], []  # per window keyframe: its keypoints (the tracks with a map point) and their ids
        for j, kf in enumerate(win):
            ids = kf.ids.tolist()
            sel = [i for i, t in enumerate(ids) if t in mx]
            kps.append(np.ascontiguousarray(kf.uv[sel], np.float64).reshape(-1, 2))
            kp_ids.append([ids[i] for i in sel])
            for p2d, t in enumerate(kp_ids[-1]):
                obs.setdefault(t, []).append((j + 1, p2d))
        tids = [t for t, els in obs.items() if len(els) >= 2]
        if len(tids) < 10:
            return None
        rec = pycolmap.Reconstruction()
        intr = self.intr
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=int(intr.width),
                                                        height=int(intr.height),
                                                        params=[intr.fx, intr.fy, intr.cx, intr.cy], camera_id=1))
        for j, kf in enumerate(win):
            img = pycolmap.Image(name=f"{j}", keypoints=kps[j], camera_id=1, image_id=j + 1)
            rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(invert_pose(kf.world_from_cam)[:3, :4]))
        pid_of = {}
        for t in tids:
            track = pycolmap.Track()
            for iid, p2d in obs[t]:
                track.add_element(iid, p2d)
            pid_of[t] = rec.add_point3D(mx[t], track)
        opts = pycolmap.BundleAdjustmentOptions()
        opts.refine_focal_length = False
        opts.refine_principal_point = False
        opts.refine_extra_params = False
        opts.print_summary = False
        opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        opts.ceres.loss_function_scale = cfg.mono_ba_loss_px
        opts.ceres.solver_options.max_num_iterations = cfg.mono_ba_iterations
        opts.ceres.solver_options.num_threads = 1
        conf = pycolmap.BundleAdjustmentConfig()
        for j in range(len(win)):
            conf.add_image(j + 1)
        conf.set_constant_cam_intrinsics(1)
        conf.set_constant_rig_from_world_pose(rec.image(1).frame_id)
        conf.set_constant_rig_from_world_pose(rec.image(2).frame_id)
        try:
            pycolmap.create_default_bundle_adjuster(opts, conf, rec).solve()
        except (RuntimeError, ValueError) as e:  # the tracker never raises for a bad frame: keep the poses
            log.warning("monocular local bundle adjustment failed (%s); poses kept", e)
            return None
        cfws = []
        for j in range(len(win)):
            cfw = np.eye(4)
            cfw[:3, :4] = rec.image(j + 1).cam_from_world().matrix()
            cfws.append(cfw)
        if not all(np.isfinite(c).all() for c in cfws):
            log.warning("monocular local bundle adjustment gave non-finite poses; poses kept")
            return None
        for j in range(2, len(win)):
            win[j].world_from_cam = invert_pose(cfws[j])
        # every observation's reprojection error after the adjustment (per image, vectorised)
        X = np.array([rec.point3D(pid_of[t]).xyz for t in tids], np.float64).reshape(-1, 3)
        bad = ~np.isfinite(X).all(axis=1)
        k_of = {t: k for k, t in enumerate(tids)}
        for j in range(len(win)):
            ks = np.array([k_of.get(t, -1) for t in kp_ids[j]], np.int64)
            m = ks >= 0
            err = reprojection_errors(self.K, cfws[j], X[ks[m]], kps[j][m])
            bad[ks[m][~(err < 2.0 * cfg.ransac_threshold_px)]] = True
        for k, t in enumerate(tids):
            if bad[k]:
                del mx[t]
                del self.map_kf[t]
            else:
                mx[t] = X[k]
        dropped = int(bad.sum())
        for kf in win:
            kf.extra["xyz"] = {t: mx[t] for t in kf.ids.tolist() if t in mx}
            r = kf.extra.get("result")
            if r is not None and r.world_from_cam is not None:
                r.world_from_cam = kf.world_from_cam.copy()
        return {"keyframes": len(win), "points": len(tids), "dropped": dropped}

    def _correspondences(self, ids, uv):
        sel = np.array([i for i, t in enumerate(ids.tolist()) if t in self.map_xyz], np.int64)
        if len(sel) == 0:
            return sel, np.zeros((0, 3)), np.zeros((0, 2))
        return sel, np.stack([self.map_xyz[int(t)] for t in ids[sel]]), uv[sel].astype(np.float64)

    # ---- two-view start ----------------------------------------------------------------------
    def _try_initialise(self, index, timestamp, ids, uv, grey) -> np.ndarray | None:
        import cv2

        cfg = self.cfg
        r_index, r_ts, r_ids, r_uv, r_grey, base = self.ref
        common, ia, ib = np.intersect1d(ids, r_ids, assume_unique=True, return_indices=True)
        if len(common) < cfg.mono_min_init_points:
            return None
        p1, p0 = uv[ia].astype(np.float64), r_uv[ib].astype(np.float64)
        if np.median(np.linalg.norm(p1 - p0, axis=1)) < cfg.mono_init_parallax_px:
            return None
        perm, (p0, p1) = shuffled(p0, p1)  # seeded RANSAC samples (see vo.seed_rng)
        common = common[perm]
        E, mask = cv2.findEssentialMat(p0, p1, self.K, method=cv2.RANSAC, prob=0.999,
                                       threshold=cfg.ransac_threshold_px)
        if E is None or E.shape != (3, 3):
            return None
        n_in, R, t, mask2 = cv2.recoverPose(E, p0, p1, self.K, mask=mask.copy())
        if n_in < cfg.mono_min_init_points:
            return None
        cur_from_ref = np.eye(4)
        cur_from_ref[:3, :3], cur_from_ref[:3, 3] = R, t.reshape(3)
        inl = mask2.reshape(-1) > 0
        X, good = triangulate(self.K, np.eye(4), cur_from_ref, p0[inl], p1[inl], 2.0 * cfg.ransac_threshold_px,
                              cfg.mono_min_angle_deg)
        if good.sum() < cfg.mono_min_init_points:
            if len(common) >= 0.5 * len(r_ids) or cfg.mono_init_relaxed_angle_deg >= cfg.mono_min_angle_deg:
                return None
            # the reference is losing its tracks: a shorter baseline's start beats waiting for none
            X, good = triangulate(self.K, np.eye(4), cur_from_ref, p0[inl], p1[inl],
                                  2.0 * cfg.ransac_threshold_px, cfg.mono_init_relaxed_angle_deg)
            if good.sum() < cfg.mono_init_relaxed_points:
                return None
        # scale: median depth of the first points = 1 (arbitrary, said so)
        s = 1.0 / float(np.median(X[good, 2]))
        X = X * s
        cur_from_ref[:3, 3] *= s
        # into the world: the reference camera sits at ``base``
        Xw = X @ base[:3, :3].T + base[:3, 3]
        pose_cur = base @ invert_pose(cur_from_ref)
        kf0 = self._add_keyframe(r_index, r_ts, base, r_ids, r_uv, r_grey)
        tid = common[inl][good]
        for t_, x in zip(tid.tolist(), Xw[good]):
            self.map_xyz[int(t_)] = x
            self.map_kf[int(t_)] = 0 if len(self.keyframes) == 1 else len(self.keyframes) - 1
        kf0.extra["xyz"] = {int(t_): self.map_xyz[int(t_)] for t_ in r_ids.tolist() if int(t_) in self.map_xyz}
        if not self._scale_logged:
            log.info("monocular start at frames %d-%d with %d points: the scale is arbitrary "
                     "(median depth of the first points = 1)", r_index, index, int(good.sum()))
            self._scale_logged = True
        return pose_cur

    # ---- relocalisation ----------------------------------------------------------------------
    def relocalise(self):
        cfg = self.cfg
        best = (None, 0, None, None)
        for kf in self.recent_keyframes(cfg.reloc_keyframes):
            xyz = kf.extra.get("xyz", {})
            if kf.grey is None or len(xyz) < cfg.min_inliers:
                continue
            sel = np.array([i for i, t in enumerate(kf.ids.tolist()) if int(t) in xyz], np.int64)
            uv, ok = self.fe.flow_from(kf.grey, kf.uv[sel].astype(np.float32))
            if ok.sum() < cfg.min_inliers:
                continue
            ids = kf.ids[sel][ok]
            obj = np.stack([xyz[int(t)] for t in ids])
            pose, inl = solve_pnp(self.K, obj, uv[ok].astype(np.float64), cfg, None)
            if pose is not None and inl.sum() >= max(cfg.min_inliers, 0.3 * len(inl)) and inl.sum() > best[1]:
                best = (pose, int(inl.sum()), ids[inl], uv[ok][inl])
        if best[0] is None:
            return None, 0
        cur = self.fe.ids, self.fe.uv
        keep = ~np.isin(cur[0], best[2])
        self.fe.set_tracks(np.concatenate([best[2], cur[0][keep]])[: cfg.max_corners],
                           np.concatenate([best[3], cur[1][keep]])[: cfg.max_corners])
        return best[0], best[1]

    # ---- per frame ---------------------------------------------------------------------------
    def process(self, index: int, timestamp: float, grey: np.ndarray, depth_m=None) -> FrameResult:
        cfg = self.cfg
        tr, done = self.begin_frame(index, timestamp, grey)
        ids, uv = tr.ids, tr.uv

        if not self.initialised:
            if self.ref is None or self.lost_count > cfg.lost_frames_new_segment:
                if len(ids) < cfg.mono_min_init_points:
                    self.mark_lost()
                    return done("lost", None)
                base = np.eye(4) if self.last_pose is None else self.last_pose
                self._abandon_reference()
                if self.segment < 0 or (self.keyframes and self.keyframes[-1].segment == self.segment):
                    self.segment += 1  # a reference that never started leaves its segment number to the next
                self.ref = (index, timestamp, ids.copy(), uv.copy(), grey, base)
                self.pending = []
                self.lost_count = 0
                self.velocity = np.eye(4)
                r = done("new_segment", base.copy(), keyframe=False, source="init")
                self._ref_result = r  # becomes a keyframe when the two-view start succeeds
                return r
            # the reference is losing its tracks: restart from this frame
            common = np.intersect1d(ids, self.ref[2], assume_unique=True)
            if len(common) < cfg.mono_min_init_points:
                self.lost_count = cfg.lost_frames_new_segment + 1
                self.pending = []
                return done("lost", None)
            pose = self._try_initialise(index, timestamp, ids, uv, grey)
            if pose is None:
                r = done("lost", None, source="waiting")
                self.pending.append((r, ids.copy(), uv.copy()))
                return r
            self.initialised = True
            self.last_pose = pose
            self.velocity = np.eye(4)
            kf = self._add_keyframe(index, timestamp, pose, ids, uv, grey)
            kf.extra["xyz"] = {int(t): self.map_xyz[int(t)] for t in ids.tolist() if int(t) in self.map_xyz}
            self._backfill()
            self._ref_result.keyframe = True
            n = len(kf.extra["xyz"])
            return done("tracked", pose.copy(), keyframe=True, inliers=n, source="init")

        pred = self.predicted_pose()
        sel, obj, img = self._correspondences(ids, uv)
        pose, inl = solve_pnp(self.K, obj, img, cfg, pred) if len(sel) >= 6 else (None, np.zeros(len(sel), bool))
        n_in = int(inl.sum())
        weak = pose is None or n_in < cfg.min_inliers or n_in < cfg.min_inlier_ratio * max(len(sel), 1)
        status, source = "tracked", "pnp"
        if not weak:
            self.fe.drop(ids[sel[~inl]])
            self.accept_pose(pose)
        else:
            pose, n_in = self.relocalise()
            if pose is None:
                self.mark_lost()
                if self.lost_count > cfg.lost_frames_new_segment:
                    self._new_segment()
                return done("lost", None)
            status, source = "relocalised", "reloc-pnp"
            self.last_pose = pose
            self.velocity = np.eye(4)
        self.lost_count = 0
        ids, uv = self.fe.ids, self.fe.uv
        par, share = self.parallax(ids, uv)
        is_kf = status == "relocalised" or par > cfg.keyframe_parallax_px or share < cfg.keyframe_min_tracked
        kf = None
        if is_kf:
            kf = self._add_keyframe(index, timestamp, pose, ids, uv, grey)
            self._triangulate_new(kf)
            ba = self._local_ba() if cfg.mono_local_ba else None
            if ba is not None:
                log.debug("local BA at frame %d: %d keyframes, %d points, %d dropped", index, ba["keyframes"],
                          ba["points"], ba["dropped"])
                pose = kf.world_from_cam.copy()
                self.last_pose = pose
        r = done(status, pose.copy(), keyframe=is_kf, inliers=n_in,
                 parallax=par if np.isfinite(par) else -1.0, source=source)
        if kf is not None:
            kf.extra["result"] = r
        return r

    def _abandon_reference(self) -> None:
        """A reference frame whose two-view start never came has no pose: it reads ``lost``."""
        r = getattr(self, "_ref_result", None)
        if r is not None and not self.initialised and not r.keyframe:
            r.world_from_cam = None
            r.status = "lost"
        self._ref_result = None

    def finalise(self, results: list[FrameResult]) -> list[FrameResult]:
        """End of the recording: a pending reference (no start yet) gets no pose."""
        self._abandon_reference()
        return results

    def _new_segment(self) -> None:
        log.info("monocular tracking lost for %d frames: a new segment starts (with a new scale)", self.lost_count)
        self.initialised = False
        self.ref = None
        self.map_xyz.clear()
        self.map_kf.clear()
        self.first_kf.clear()
        self.fe.reset()

    def _backfill(self) -> None:
        """Poses of the frames between the reference and the start, by PnP against the new map."""
        for r, ids, uv in self.pending:
            sel, obj, img = self._correspondences(ids, uv)
            if len(sel) < 6:
                continue
            pose, inl = solve_pnp(self.K, obj, img, self.cfg, None)
            if pose is not None and inl.sum() >= self.cfg.min_inliers:
                r.world_from_cam = pose
                r.status = "tracked"
                r.inliers = int(inl.sum())
                r.source = "backfill"
        self.pending = []
