"""RGB-D back end: KLT tracks with depth, PnP against the keyframe's local map, ICP when colour fails.

Per frame:
1. the front end tracks/replenishes corners (persistent ids);
2. tracks that carry a 3-D map point (back-projected with depth at the keyframe where the track
   was first seen with valid depth, kept while the track lives and for ``local_map_keyframes``
   keyframes) give 2-D/3-D pairs; PnP RANSAC (seeded) and the constant-velocity prediction compete
   for the inliers, Levenberg-Marquardt refines on them; outlier tracks are dropped;
3. colour weak (fewer than ``min_inliers`` inliers or a small inlier share): point-to-plane ICP of
   the frame's depth against the keyframe's (Open3D tensor ICP on voxel-downsampled clouds),
   initialised with the PnP pose or the prediction, carries the pose: depth does not darken;
4. nothing works: the frame is ``lost``; the next frames try to relocalise (LK from the recent
   keyframes' images + PnP, then ICP against the last keyframe); lost longer than
   ``lost_frames_new_segment`` frames: a new segment starts at the last known pose.
Keyframes when the median parallax since the last keyframe passes ``keyframe_parallax_px``, the
share of its tracks still alive drops below ``keyframe_min_tracked`` or fewer than
``keyframe_min_map_points`` live tracks carry a 3-D point.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from ..geometry import Intrinsics, invert_pose
from .config import TrackConfig
from .vo import FrameResult, Keyframe, TrackerBase, motion_too_large, refine_pose_rgbd, solve_pnp

log = logging.getLogger(__name__)


def sample_depth(depth_m: np.ndarray, uv: np.ndarray, dmin: float, dmax: float) -> np.ndarray:
    """Depth at pixels (N, 2): the 2x2 bilinear neighbours must all be valid and agree within 3 %.

    Returns (N,) metres, 0 where invalid (holes, edges of objects, out of range).
    """
    h, w = depth_m.shape
    if len(uv) == 0:
        return np.zeros(0)
    x = np.clip(uv[:, 0], 0, w - 2)
    y = np.clip(uv[:, 1], 0, h - 2)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    d00 = depth_m[y0, x0].astype(np.float64)
    d01 = depth_m[y0, x0 + 1].astype(np.float64)
    d10 = depth_m[y0 + 1, x0].astype(np.float64)
    d11 = depth_m[y0 + 1, x0 + 1].astype(np.float64)
    stack = np.stack([d00, d01, d10, d11], axis=1)
    valid = np.all((stack > dmin) & (stack < dmax), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = (stack.max(1) - stack.min(1)) / np.maximum(stack.min(1), 1e-6)
    valid &= spread < 0.03
    d = (d00 * (1 - fx) * (1 - fy) + d01 * fx * (1 - fy) + d10 * (1 - fx) * fy + d11 * fx * fy)
    return np.where(valid, d, 0.0)


def _vertex_normal_maps(depth_m: np.ndarray, intr: Intrinsics, step: int, dmin: float, dmax: float):
    """Vertex map (h, w, 3) and normal map (h, w, 3) of every ``step``-th pixel; NaN where invalid."""
    d = depth_m[::step, ::step].astype(np.float64)
    h, w = d.shape
    jj, ii = np.meshgrid(np.arange(w) * step, np.arange(h) * step)
    V = np.stack([(jj - intr.cx) / intr.fx * d, (ii - intr.cy) / intr.fy * d, d], axis=-1)
    bad = ~((d > dmin) & (d < dmax))
    V[bad] = np.nan
    dx = np.full_like(V, np.nan)
    dy = np.full_like(V, np.nan)
    dx[:, 1:-1] = V[:, 2:] - V[:, :-2]
    dy[1:-1] = V[2:] - V[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
        # neighbours across a depth jump do not make a plane
        jump = (np.linalg.norm(dx, axis=-1) > 0.1 * d * step / 2) | (np.linalg.norm(dy, axis=-1) > 0.1 * d * step / 2)
    n[jump] = np.nan
    return V, n


class RGBDTracker(TrackerBase):
    """Metric RGB-D visual odometry (see the module docstring)."""

    mode = "rgbd"
    defer_detection = True  # PnP + the depth refinement run while the new corners are detected

    def __init__(self, cfg: TrackConfig, intrinsics: Intrinsics):
        if cfg.rgbd_ransac_threshold_px > 0:
            cfg = replace(cfg, ransac_threshold_px=cfg.rgbd_ransac_threshold_px)
        super().__init__(cfg, intrinsics)
        self.map_xyz: dict[int, np.ndarray] = {}  # track id -> world point
        self.map_kf: dict[int, int] = {}  # track id -> keyframe number that created it
        self.map_w: dict[int, float] = {}  # track id -> accumulated weight (map_point_fusion)
        self._o3d = None

    # ---- depth geometry ----------------------------------------------------------------------
    def _cloud(self, depth_m: np.ndarray, normals: bool):
        import open3d as o3d

        cfg = self.cfg
        step = 4 if depth_m.shape[1] >= 480 else 2
        d = depth_m[::step, ::step]
        v, u = np.nonzero((d > cfg.depth_min_m) & (d < min(cfg.depth_max_m, 4.0)))
        z = d[v, u].astype(np.float64)
        uv = np.stack([u * step, v * step], axis=1).astype(np.float64)
        pts = self.intr.backproject(uv, z)
        if len(pts) < 100:
            return None
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts.astype(np.float32)))
        pc = pc.voxel_down_sample(cfg.icp_voxel_m)
        if len(pc.point.positions) < 50:
            return None
        if normals:
            pc.estimate_normals(max_nn=16, radius=3.0 * cfg.icp_voxel_m)
        return pc

    def icp(self, depth_m: np.ndarray, kf: Keyframe, init_world_from_cam: np.ndarray) -> tuple[np.ndarray | None, float]:
        """Point-to-plane ICP of ``depth_m`` against keyframe ``kf``; (world_from_cam or None, fitness)."""
        if kf.depth_image is None:
            return None, 0.0
        init = invert_pose(kf.world_from_cam) @ init_world_from_cam  # kf_from_cur
        if self.cfg.icp_method == "open3d":
            T, fit = self._icp_open3d(depth_m, kf, init)
        else:
            T, fit = self._icp_projective(depth_m, kf, init)
        if T is None or fit < self.cfg.icp_min_fitness:
            return None, fit
        return kf.world_from_cam @ T, fit

    def _icp_projective(self, depth_m: np.ndarray, kf: Keyframe, init: np.ndarray) -> tuple[np.ndarray | None, float]:
        """Projective-association point-to-plane ICP (KinectFusion style) with a prior on the initial pose.

        Target: the keyframe's vertex and normal maps on a grid of every ``step``-th pixel; source:
        the frame's depth on the same grid. Gauss-Newton on Huber-weighted point-to-plane residuals;
        a weak prior (``icp_prior`` x the number of matches) pulls towards ``init``, so directions the
        geometry does not constrain (a flat wall) keep the constant-velocity prediction instead of
        sliding.
        """
        from ..geometry import make_pose, so3_exp

        cfg = self.cfg
        step = 4 if depth_m.shape[1] >= 480 else 2
        if kf.cloud is None:
            kf.cloud = _vertex_normal_maps(kf.depth_image, self.intr, step, cfg.depth_min_m, min(cfg.depth_max_m, 4.0))
        V, Nm = kf.cloud
        d = depth_m[::step, ::step]
        v, u = np.nonzero((d > cfg.depth_min_m) & (d < min(cfg.depth_max_m, 4.0)))
        if len(v) < 100:
            return None, 0.0
        if len(v) > 6000:  # enough for 6 unknowns; keeps the cost bounded
            keep = np.linspace(0, len(v) - 1, 6000).astype(np.int64)
            v, u = v[keep], u[keep]
        P = self.intr.backproject(np.stack([u * step, v * step], 1).astype(np.float64), d[v, u].astype(np.float64))
        T = init.copy()
        xi_acc = np.zeros(6)
        h, w = V.shape[:2]
        fx, fy, cx, cy = self.intr.fx, self.intr.fy, self.intr.cx, self.intr.cy
        huber = 0.01
        fit = 0.0
        for it in range(cfg.icp_iterations):
            Q = P @ T[:3, :3].T + T[:3, 3]
            z = Q[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                ju = np.rint((fx * Q[:, 0] / z + cx) / step)
                iv = np.rint((fy * Q[:, 1] / z + cy) / step)
            ok = (z > 0.05) & (ju >= 0) & (ju < w) & (iv >= 0) & (iv < h)
            ju, iv = ju[ok].astype(np.int64), iv[ok].astype(np.int64)
            q = Q[ok]
            vt = V[iv, ju]
            nt = Nm[iv, ju]
            r = np.sum(nt * (q - vt), axis=1)
            good = np.isfinite(r) & (np.linalg.norm(q - vt, axis=1) < cfg.icp_max_dist_m)
            n_good = int(good.sum())
            fit = n_good / len(P)
            if n_good < 50:
                return None, fit
            q, nt, r = q[good], nt[good], r[good]
            wgt = np.where(np.abs(r) < huber, 1.0, huber / np.abs(r))
            J = np.concatenate([np.cross(q, nt), nt], axis=1)  # d r / d (omega, t)
            H = (J * wgt[:, None]).T @ J
            g = (J * wgt[:, None]).T @ r
            lam = cfg.icp_prior * n_good * 1e-4
            H += lam * np.eye(6)
            g += lam * xi_acc
            try:
                dx = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                return None, fit
            T = make_pose(so3_exp(dx[:3]), dx[3:]) @ T
            xi_acc += dx
            if np.linalg.norm(dx[:3]) < 1e-5 and np.linalg.norm(dx[3:]) < 1e-5:
                break
        return T, fit

    def _icp_open3d(self, depth_m: np.ndarray, kf: Keyframe, init: np.ndarray) -> tuple[np.ndarray | None, float]:
        """Open3D tensor point-to-plane ICP on voxel-downsampled clouds (KD-tree association)."""
        import open3d as o3d

        cfg = self.cfg
        if kf.extra.get("o3d_cloud") is None:
            kf.extra["o3d_cloud"] = self._cloud(kf.depth_image, normals=True) or False
        tgt = kf.extra["o3d_cloud"]
        src = self._cloud(depth_m, normals=False)
        if tgt is False or src is None:
            return None, 0.0
        reg = o3d.t.pipelines.registration
        try:
            res = reg.icp(src, tgt, cfg.icp_max_dist_m, o3d.core.Tensor(init),
                          reg.TransformationEstimationPointToPlane(),
                          reg.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5,
                                                     max_iteration=cfg.icp_iterations))
        except RuntimeError as e:  # degenerate clouds
            log.debug("ICP failed: %s", e)
            return None, 0.0
        return res.transformation.numpy().astype(np.float64), float(res.fitness)

    # ---- map ---------------------------------------------------------------------------------
    def _correspondences(self, ids: np.ndarray, uv: np.ndarray):
        sel = [i for i, t in enumerate(ids.tolist()) if t in self.map_xyz]
        if not sel:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2))
        sel = np.asarray(sel, np.int64)
        obj = np.stack([self.map_xyz[int(t)] for t in ids[sel]])
        return sel, obj, uv[sel].astype(np.float64)

    def _make_keyframe(self, index: int, timestamp: float, pose: np.ndarray, ids: np.ndarray, uv: np.ndarray,
                       grey: np.ndarray, depth_m: np.ndarray | None) -> Keyframe:
        cfg = self.cfg
        d = sample_depth(depth_m, uv, cfg.depth_min_m, cfg.depth_max_m) if depth_m is not None else np.zeros(len(ids))
        kf = Keyframe(index, timestamp, self.segment, pose.copy(), ids.copy(), uv.astype(np.float64).copy(), d,
                      grey=grey, depth_image=depth_m)
        kf_no = len(self.keyframes)
        good = d > 0
        if good.any():
            pw = self.intr.backproject(uv[good], d[good]) @ pose[:3, :3].T + pose[:3, 3]
            wgt = 1.0 / np.square(0.003 + 0.0015 * np.square(d[good]))  # inverse depth-noise variance
            for t, p, wt in zip(ids[good].tolist(), pw, wgt):
                if t not in self.map_xyz:
                    self.map_xyz[t] = p
                    self.map_kf[t] = kf_no
                    self.map_w[t] = wt
                elif cfg.map_point_fusion:  # weighted mean over the keyframes that measured it
                    w0 = self.map_w[t]
                    self.map_xyz[t] = (w0 * self.map_xyz[t] + wt * p) / (w0 + wt)
                    self.map_w[t] = w0 + wt
        kf.extra["xyz"] = {t: self.map_xyz[t] for t in ids.tolist() if t in self.map_xyz}
        self.keyframes.append(kf)
        # forget map points of dead tracks outside the local window
        live = set(ids.tolist())
        oldest = kf_no - cfg.local_map_keyframes
        for t in [t for t, k in self.map_kf.items() if k < oldest and t not in live]:
            del self.map_xyz[t]
            del self.map_kf[t]
            self.map_w.pop(t, None)
        self.release_images(max(cfg.reloc_keyframes, 2))
        return kf

    # ---- relocalisation ----------------------------------------------------------------------
    def relocalise(self, depth_m: np.ndarray | None) -> tuple[np.ndarray | None, int, str]:
        cfg = self.cfg
        best = (None, 0, "", None, None)
        for kf in self.recent_keyframes(cfg.reloc_keyframes):
            if kf.grey is None:
                continue
            xyz = kf.extra.get("xyz", {})
            sel = np.array([i for i, t in enumerate(kf.ids.tolist()) if t in xyz], np.int64)
            if len(sel) < cfg.min_inliers:
                continue
            uv, ok = self.fe.flow_from(kf.grey, kf.uv[sel].astype(np.float32))
            if ok.sum() < cfg.min_inliers:
                continue
            ids = kf.ids[sel][ok]
            obj = np.stack([xyz[int(t)] for t in ids])
            pose, inl = solve_pnp(self.K, obj, uv[ok].astype(np.float64), cfg, None)
            if pose is not None and inl.sum() >= max(cfg.min_inliers, 0.3 * len(inl)) and inl.sum() > best[1]:
                best = (pose, int(inl.sum()), "reloc-pnp", ids[inl], uv[ok][inl])
        if best[0] is not None:
            ids, uv = best[3], best[4]
            cur = self.fe.ids, self.fe.uv
            keep = ~np.isin(cur[0], ids)
            self.fe.set_tracks(np.concatenate([ids, cur[0][keep]])[: cfg.max_corners],
                               np.concatenate([uv, cur[1][keep]])[: cfg.max_corners])
            return best[0], best[1], best[2]
        # depth alone only bridges short gaps: after a long one the last pose is no valid start
        # (and a symmetric room looks alike from many poses)
        if (depth_m is not None and cfg.icp_fallback and self.keyframes and self.last_pose is not None
                and self.lost_count <= cfg.reloc_icp_max_lost):
            kf = self.recent_keyframes(1)
            if kf:
                pose, fit = self.icp(depth_m, kf[0], self.last_pose)
                if pose is not None and fit >= max(cfg.icp_min_fitness, 0.5):
                    return pose, 0, "reloc-icp"
        return None, 0, ""

    # ---- per frame ---------------------------------------------------------------------------
    def process(self, index: int, timestamp: float, grey: np.ndarray, depth_m: np.ndarray | None) -> FrameResult:
        cfg = self.cfg
        tr, done = self.begin_frame(index, timestamp, grey)
        ids, uv = tr.ids, tr.uv

        def start_segment():
            self.fe.complete()
            ids, uv = self.fe.ids, self.fe.uv
            start = np.eye(4) if self.last_pose is None else self.last_pose
            d = sample_depth(depth_m, uv, cfg.depth_min_m, cfg.depth_max_m) if depth_m is not None else np.zeros(len(ids))
            if (d > 0).sum() < cfg.min_inliers and self.segment >= 0:
                self.mark_lost()
                return done("lost", None)
            self.segment += 1
            self.lost_count = 0
            self.velocity = np.eye(4)
            self.last_pose = start
            if self.segment > 0:
                log.info("frame %d: new segment %d", index, self.segment)
            self._make_keyframe(index, timestamp, start, ids, uv, grey, depth_m)
            return done("new_segment", start.copy(), keyframe=True, inliers=int((d > 0).sum()), source="init")

        if self.segment < 0:  # the first frame
            return start_segment()

        pred = self.predicted_pose()
        sel, obj, img = self._correspondences(ids, uv)
        pose, inl = solve_pnp(self.K, obj, img, cfg, pred) if len(sel) >= 6 else (None, np.zeros(len(sel), bool))
        n_in = int(inl.sum())
        weak = pose is None or n_in < cfg.min_inliers or n_in < cfg.min_inlier_ratio * max(len(sel), 1)
        if pose is not None and self.last_pose is not None and motion_too_large(self.last_pose, pose, cfg.max_motion_m):
            pose, weak, n_in = None, True, 0
        if pose is not None and not weak:
            self.fe.drop(ids[sel[~inl]])
            if cfg.depth_weight > 0 and depth_m is not None:
                d_cur = sample_depth(depth_m, img[inl], cfg.depth_min_m, cfg.depth_max_m)
                pose = refine_pose_rgbd(self.K, obj[inl], img[inl], d_cur, pose, cfg.depth_weight,
                                        huber_px=cfg.ransac_threshold_px)
        source = "pnp" if pose is not None else ""
        self.fe.complete()  # the new corners of this frame (detected meanwhile in the front end's thread)
        if weak and cfg.icp_fallback and depth_m is not None and self.lost_count == 0:
            kf = self.recent_keyframes(1)
            init = pose if pose is not None else pred
            if kf and init is not None:
                p_icp, fit = self.icp(depth_m, kf[0], init)
                log.debug("frame %d: ICP fallback fitness %.3f (%s)", index, fit, "ok" if p_icp is not None else "rejected")
                if p_icp is not None and not motion_too_large(self.last_pose, p_icp, cfg.max_motion_m):
                    pose, source, weak = p_icp, "icp", False
        status = "tracked"
        if weak or pose is None:
            pose, n_in, source = self.relocalise(depth_m)
            if pose is None:
                if self.lost_count >= cfg.lost_frames_new_segment:
                    # lost too long and nothing to relocalise against: a new segment from here
                    self.lost_count += 1
                    return start_segment()
                self.mark_lost()
                return done("lost", None, inliers=n_in)
            status = "relocalised"
            self.velocity = np.eye(4)
            self.lost_count = 0
            ids, uv = self.fe.ids, self.fe.uv
        if status == "tracked":
            self.accept_pose(pose)
        else:
            self.last_pose = pose
        self.lost_count = 0
        ids, uv = self.fe.ids, self.fe.uv
        par, share = self.parallax(ids, uv)
        n_map = sum(1 for t in ids.tolist() if t in self.map_xyz)
        # few tracks with 3-D points: a keyframe helps only when enough new corners can get one
        starving = n_map < cfg.keyframe_min_map_points and len(ids) - n_map >= max(10, cfg.keyframe_min_map_points // 3)
        if source in ("icp", "reloc-icp"):
            # depth carried the pose: keep the ICP target unless the view moved on or new corners can anchor
            kf_last = self.recent_keyframes(1)
            moved = bool(kf_last) and motion_too_large(kf_last[0].world_from_cam, pose, 0.15, 10.0)
            is_kf = moved or starving
        else:
            is_kf = (status == "relocalised" or par > cfg.keyframe_parallax_px or share < cfg.keyframe_min_tracked
                     or starving)
        if is_kf:
            self._make_keyframe(index, timestamp, pose, ids, uv, grey, depth_m)
        return done(status, pose.copy(), keyframe=is_kf, inliers=n_in, parallax=par if np.isfinite(par) else -1.0,
                    source=source)
