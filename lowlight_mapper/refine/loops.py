"""Loop closure: revisits among keyframes far apart in time, verified geometrically, and a pose graph.

1. Appearance: every keyframe's enhanced grey frame (FrameStore) gets a small global descriptor
   (a blurred, normalised thumbnail) and ORB features. Keyframes at least
   ``cfg.loop_min_gap_keyframes`` apart are candidates; the ``cfg.loop_candidates`` most similar
   earlier keyframes of each keyframe are verified.
2. Geometry: ORB matches (mutual, ratio test) -> fundamental-matrix RANSAC -> PnP RANSAC with the
   matched points' depth in the older keyframe (the recording's depth when a Sequence with depth
   is given, else the depth of the nearest sparse-model points seen there). A loop needs
   ``cfg.loop_min_inliers`` PnP inliers; it yields the relative pose and the inlier matches.
3. :func:`optimise_pose_graph`: SE(3) pose graph (odometry edges from the current keyframe poses,
   loop edges from PnP, robust loss) moves the keyframes so the loop closes; the refine stage then
   rebuilds the model with the loop matches as shared tracks and bundle-adjusts again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..geometry import Intrinsics, invert_pose, so3_log
from .config import RefineConfig

log = logging.getLogger(__name__)


@dataclass
class Loop:
    """A verified revisit: keyframe ``b`` (later) sees what keyframe ``a`` (earlier) saw."""

    kf_a: int
    kf_b: int
    inliers: int
    similarity: float
    a_from_b: np.ndarray  # (4, 4) relative pose: world_from_cam_a^-1 @ world_from_cam_b
    uv_a: np.ndarray  # (n, 2) inlier matches
    uv_b: np.ndarray
    depth_a: np.ndarray  # (n,) depth used at a (metres in the model's scale)
    depth_is_measured: bool = False  # depth_a from the recording's depth images (not the sparse model)
    grey_a: np.ndarray | None = None  # (n,) grey value at uv_a (the sparse cloud's colours)


@dataclass
class _KfFeatures:
    kps: np.ndarray  # (n, 2)
    desc: np.ndarray | None  # (n, 32) uint8
    glob: np.ndarray  # global descriptor
    kp_grey: np.ndarray | None = None  # (n,) uint8 grey at the keypoints
    kp_depth: np.ndarray | None = None  # (n,) depth at the keypoints from the recording (0 = none), when it has depth


def _features(grey: np.ndarray, n_features: int) -> _KfFeatures:
    import cv2

    orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    kps, desc = orb.detectAndCompute(grey, None)
    pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    small = cv2.resize(cv2.GaussianBlur(grey, (0, 0), 2.0), (40, 30), interpolation=cv2.INTER_AREA).astype(np.float64)
    g = small.ravel() - small.mean()
    g /= np.linalg.norm(g) + 1e-9
    xy = np.clip(np.round(pts).astype(np.int64), 0, [grey.shape[1] - 1, grey.shape[0] - 1]) if len(pts) else pts
    kp_grey = grey[xy[:, 1], xy[:, 0]] if len(pts) else np.zeros(0, np.uint8)
    return _KfFeatures(pts, desc, g, kp_grey)


def _match(d1: np.ndarray, d2: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """Nearest neighbours with Lowe's ratio test, at most one per feature of ``d2``: (n, 2) index pairs."""
    import cv2

    if d1 is None or d2 is None or len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    m12 = bf.knnMatch(d1, d2, k=2)
    best: dict[int, tuple[float, int]] = {}  # one match per train feature: the closest (cheap stand-in for mutual)
    for m in m12:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            j = m[0].trainIdx
            if j not in best or m[0].distance < best[j][0]:
                best[j] = (m[0].distance, m[0].queryIdx)
    out = sorted((q, j) for j, (_, q) in best.items())
    return np.array(out, np.int64).reshape(-1, 2)


class SparseDepth:
    """Depth at arbitrary pixels of a keyframe from the sparse model's points seen there (or the real depth image)."""

    def __init__(self, intr: Intrinsics, kf_world_from_cam: np.ndarray, points_xyz: np.ndarray, points_kf: list[np.ndarray],
                 depth_loader=None, radius_px: float = 12.0):
        self.intr = intr
        self.poses = kf_world_from_cam
        self.points_xyz = points_xyz
        self.points_kf = points_kf  # per keyframe: indices of points seen there
        self.depth_loader = depth_loader  # keyframe index -> (H, W) depth_m registered to the image, or None
        self._cache: dict[int, np.ndarray | None] = {}
        self.radius = radius_px

    def __call__(self, k: int, uv: np.ndarray) -> np.ndarray:
        if self.depth_loader is not None and k not in self._cache:
            self._cache[k] = self.depth_loader(k)
        d = self._cache.get(k)
        if d is not None:  # median of a 5x5 window; none at depth edges (corners often sit on them)
            x = np.round(uv[:, 0]).astype(int)
            y = np.round(uv[:, 1]).astype(int)
            win = []
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    win.append(d[np.clip(y + dy, 0, d.shape[0] - 1), np.clip(x + dx, 0, d.shape[1] - 1)])
            w = np.stack(win, 1).astype(np.float64)
            w[w <= 0] = np.nan
            import warnings

            n_ok = np.isfinite(w).sum(1)
            w[n_ok == 0] = 0.0  # no valid depth at all: median 0 (rejected below) without all-NaN warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                med = np.nanmedian(w, 1)
                spread = np.nanmax(w, 1) - np.nanmin(w, 1)
            ok = (n_ok >= 13) & (spread < 0.03 * med)
            return np.where(ok, med, 0.0)
        from scipy.spatial import cKDTree

        ids = self.points_kf[k]
        if len(ids) < 3:
            return np.zeros(len(uv))
        cfw = invert_pose(self.poses[k])
        pc = self.points_xyz[ids] @ cfw[:3, :3].T + cfw[:3, 3]
        ok = pc[:, 2] > 1e-6
        pc = pc[ok]
        proj = self.intr.project(pc)
        tree = cKDTree(proj)
        dist, nn = tree.query(uv, k=3, distance_upper_bound=self.radius)
        out = np.zeros(len(uv))
        for i in range(len(uv)):
            good = np.isfinite(dist[i])
            if good.sum() >= 2:
                z = pc[nn[i][good], 2]
                if z.max() - z.min() < 0.1 * z.mean():  # neighbours agree: a smooth surface
                    w = 1.0 / (dist[i][good] + 1.0)
                    out[i] = float((w * z).sum() / w.sum())
        return out


def loop_candidate_pairs(
    kf_world_from_cam: np.ndarray,
    kf_segment: np.ndarray,
    min_gap: int,
    radius: float | None,
    drift_fraction: float = 0.05,
    max_view_angle_deg: float = 70.0,
) -> list[np.ndarray]:
    """Per keyframe ``b``: the earlier keyframes ``a`` worth an appearance check (sorted).

    ``a`` must be ``min_gap`` keyframes back (or in another VO segment, whose pose says nothing).
    With ``radius`` (model units), same-segment candidates must also be near where the current
    poses put them: camera centres within ``radius + drift_fraction * path length from a to b``
    (drift grows with the walk) and optical axes within ``max_view_angle_deg`` (rotation drifts
    slowly). That keeps loop detection from matching every keyframe against every other.
    """
    T = np.asarray(kf_world_from_cam)
    K = len(T)
    C = T[:, :3, 3]
    Z = T[:, :3, 2]
    step = np.r_[0.0, np.linalg.norm(np.diff(C, axis=0), axis=1)]
    step[1:][kf_segment[1:] != kf_segment[:-1]] = 0.0
    path = np.cumsum(step)
    cos_max = np.cos(np.radians(max_view_angle_deg))
    out = []
    for b in range(K):
        a = np.arange(b)
        other = kf_segment[a] != kf_segment[b]
        far = (b - a >= min_gap) & ~other
        if radius is not None and np.any(far):
            d = np.linalg.norm(C[a] - C[b], axis=1)
            near = d <= radius + drift_fraction * (path[b] - path[a])
            facing = Z[a] @ Z[b] >= cos_max
            far &= near & facing
        out.append(a[far | other])
    return out


def predicted_overlap(intr: Intrinsics, kf_world_from_cam: np.ndarray, b: int, cand: np.ndarray,
                      points_xyz: np.ndarray, points_kf: list[np.ndarray], max_points: int = 150) -> np.ndarray:
    """Share of keyframe ``b``'s points that the current poses put inside each candidate's view (len(cand),).

    A point counts when it lies in front of candidate ``a``, projects into its image and is
    between 0.4x and 2.5x as far from ``a`` as from ``b`` (the scale range ORB matches over).
    """
    ids = points_kf[b] if b < len(points_kf) else np.zeros(0, np.int64)
    if len(ids) == 0 or len(cand) == 0:
        return np.zeros(len(cand))
    if len(ids) > max_points:
        ids = ids[np.linspace(0, len(ids) - 1, max_points).astype(np.int64)]
    X = points_xyz[ids]
    cfw_b = invert_pose(kf_world_from_cam[b])
    zb = X @ cfw_b[2, :3] + cfw_b[2, 3]
    cfw = invert_pose(kf_world_from_cam[cand])  # (n, 4, 4)
    R, t = cfw[:, None, :3, :3], cfw[:, None, :3, 3]  # (n, 1, 3, 3), (n, 1, 3)

    def row(i: int) -> np.ndarray:  # coordinate i of every point in every candidate camera, (n, p)
        # the sums of np.einsum("nij,pj->npi", R, X) in its order, (x0 + x2) + x1 (bit for bit, tested),
        # 5x faster than einsum's generic loop for these small shapes
        return (R[..., i, 0] * X[:, 0] + R[..., i, 2] * X[:, 2]) + R[..., i, 1] * X[:, 1] + t[..., i]

    z = row(2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * row(0) / z + intr.cx
        v = intr.fy * row(1) / z + intr.cy
        ratio = z / zb[None, :]
    inside = (z > 1e-6) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height) & (ratio > 0.4) & (ratio < 2.5)
    return inside.mean(1)


def _best_candidates(keep: np.ndarray, score: np.ndarray, n: int) -> np.ndarray:
    """Indices of the kept candidates, best score first (stable), at most ``n``."""
    idx = np.nonzero(keep)[0]
    return idx[np.argsort(-score[idx], kind="stable")][:n]


class _Prefetch:
    """Describes keyframes (:func:`_features`) in a worker thread, in the order :func:`detect_loops` will ask.

    The order is a guess (a query keyframe, then its candidates by predicted overlap; a keyframe skipped after an
    accepted loop is described for nothing); :meth:`take` hands over a finished or running description, or, for
    one the worker has not started, cancels it so that the caller describes it at once. The features are the same
    either way (a pure function of the image). Only for loaders marked ``thread_safe`` (the FrameStore's) and
    with more than one core.
    """

    def __init__(self, load_grey, n_features: int, cache: dict, kf_frames: np.ndarray, plan: list, geometric: bool,
                 n_candidates: int):
        import os

        self.futures: dict = {}
        self.pool = None
        self.keep = None
        self.used = self.planned = 0
        if not getattr(load_grey, "thread_safe", False) or (os.cpu_count() or 1) < 2 or len(plan) < 2:
            return
        order: list[int] = []
        seen: set[int] = set()

        def want(k: int) -> None:
            if k not in seen and int(kf_frames[k]) not in cache:
                seen.add(k)
                order.append(k)

        for b, cand, same, keep, score in plan:
            want(b)
            if not geometric or np.any(~same & keep):  # appearance candidates: all of them are described
                for a in range(max(0, b - 3), b):
                    want(a)
                for i in np.nonzero(keep)[0]:
                    want(int(cand[i]))
            else:
                for i in _best_candidates(keep, score, n_candidates):
                    want(int(cand[i]))
        if len(order) < 2:
            return
        from concurrent.futures import ThreadPoolExecutor

        read, sample, self.keep = getattr(load_grey, "parts", (load_grey, lambda f, g: None, lambda sampled: None))
        read(int(kf_frames[order[0]]))  # opens the store's index and memory map here, before the worker reads it

        def describe(f: int):
            g = read(f)
            return None if g is None else _features(g, n_features), sample(f, g)

        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="loop-features")
        self.futures = {k: self.pool.submit(describe, int(kf_frames[k])) for k in order}
        self.planned = len(order)

    def take(self, k: int) -> tuple[bool, _KfFeatures | None]:
        """``(True, features)`` of keyframe ``k`` when the worker has (or is) describing it, else ``(False, None)``."""
        fut = self.futures.pop(k, None)
        if fut is None or fut.cancel():
            return False, None
        feats, sampled = fut.result()
        self.keep(sampled)  # what load_grey would have recorded, had this thread read the keyframe
        self.used += 1
        return True, feats

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
            log.debug("loop closure: %d of %d keyframe descriptions came from the worker thread", self.used,
                      self.planned)
        self.futures = {}


class _MatchAhead:
    """Matches a query's next candidate in a worker thread while this thread matches and verifies the current one.

    Only candidates whose features are already described (in ``cache``: looking them up has no side effect,
    unlike :func:`detect_loops`' ``feat``) and that pass the appearance gate are started; :meth:`take` hands over
    a started match or computes it here. Matching is a pure function of the two descriptor sets (OpenCV
    releases the GIL), so the matches, hence the loops, are the same as one after the other; a match whose
    candidate is never reached (an accepted loop ended the query) is dropped, never stored.
    """

    def __init__(self, cache: dict, kf_frames: np.ndarray):
        import os

        self.cache, self.kf_frames = cache, kf_frames
        self.pending: dict = {}
        self.pool = None
        self.used = self.started = 0
        if (os.cpu_count() or 1) >= 2:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="loop-match")

    def start(self, i: int, cand: np.ndarray, appearance: np.ndarray, ref: float, fb: _KfFeatures, b: int) -> None:
        if self.pool is None:
            return
        a = int(cand[i])
        fa = self.cache.get(int(self.kf_frames[a]))
        if fa is None or (appearance[i] and float(fb.glob @ fa.glob) < 0.5 * ref):
            return  # not described yet (or nothing to describe), or the gate would skip it
        key = ("matches", int(self.kf_frames[a]), int(self.kf_frames[b]))
        if key not in self.cache and key not in self.pending:
            self.pending[key] = self.pool.submit(_match, fa.desc, fb.desc)
            self.started += 1

    def take(self, key: tuple, fa: _KfFeatures, fb: _KfFeatures) -> np.ndarray:
        fut = self.pending.pop(key, None)
        for k in [k for k in self.pending if k[2] != key[2]]:  # another query's leftovers
            self.pending.pop(k).cancel()
        if fut is None:
            return _match(fa.desc, fb.desc)
        self.used += 1
        return fut.result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
            log.debug("loop closure: %d of %d matchings started ahead were used", self.used, self.started)
        self.pending = {}


def detect_loops(
    intr: Intrinsics,
    kf_frames: np.ndarray,
    kf_segment: np.ndarray,
    kf_world_from_cam: np.ndarray,
    load_grey,
    depth_at: SparseDepth,
    cfg: RefineConfig,
    seed: int = 0,
    cache: dict | None = None,
    scene_depth: float | None = None,
) -> list[Loop]:
    """Find and verify revisits (see the module docstring). ``load_grey(frame_index) -> (H, W) uint8 or None``.

    ``cache`` (a dict kept by the caller) holds the keyframes' features between calls.
    ``scene_depth`` (median depth of the scene, model units): gates same-segment candidates to
    ``cfg.loop_search_radius`` scene depths of the current pose (None: no gate).
    """
    import cv2

    K = len(kf_frames)
    cache = {} if cache is None else cache
    radius = None if scene_depth is None or cfg.loop_search_radius <= 0 else cfg.loop_search_radius * scene_depth
    geometric = radius is not None and len(depth_at.points_kf) == K
    cand_of = loop_candidate_pairs(kf_world_from_cam, kf_segment, cfg.loop_min_gap_keyframes, radius,
                                   cfg.loop_drift_fraction, cfg.loop_max_view_angle_deg)
    n_pairs = sum(len(c) for c in cand_of)
    if n_pairs == 0:
        log.info("loop closure: no candidate revisits among %d keyframes", K)
        return []
    # the query keyframes and what each keeps (the current poses' predicted overlap decides same-segment
    # candidates); planned up front so that a worker thread can describe the keyframes the loop below will ask
    # for while this thread matches and verifies (ORB releases the GIL)
    plan: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    for b in range(K):
        cand = cand_of[b]
        # revisits within a segment are queried every loop_query_stride-th keyframe, other segments (what
        # segment merging needs) every loop_query_stride_segments-th
        on_same, on_other = b % cfg.loop_query_stride == 0, b % cfg.loop_query_stride_segments == 0
        if len(cand) == 0 or not (on_same or on_other):
            continue
        if not (on_same and on_other):
            cand = cand[(kf_segment[cand] == kf_segment[b]) == on_same]
            if len(cand) == 0:
                continue
        same = kf_segment[cand] == kf_segment[b]
        score = np.zeros(len(cand))
        keep = np.ones(len(cand), bool)
        if geometric and np.any(same):
            # same segment: the overlap the current poses predict decides (appearance is checked below)
            ov = predicted_overlap(intr, kf_world_from_cam, b, cand[same], depth_at.points_xyz, depth_at.points_kf)
            keep[same] = ov >= cfg.loop_min_overlap
            score[same] = 2.0 + ov
        if np.any(keep):
            plan.append((b, cand, same, keep, score))
    feats: dict[int, _KfFeatures | None] = {}
    ahead = _Prefetch(load_grey, cfg.loop_features, cache, kf_frames, plan, geometric, cfg.loop_candidates)

    def feat(k: int) -> _KfFeatures | None:  # loaded and described on first use
        if k not in feats:
            f = int(kf_frames[k])
            if f not in cache:
                got, fk = ahead.take(k)
                if not got:
                    g = load_grey(f)
                    fk = None if g is None else _features(g, cfg.loop_features)
                cache[f] = fk
                if cache[f] is not None and depth_at.depth_loader is not None and getattr(load_grey, "reads_recording",
                                                                                            False):
                    # grey came from the recording: its depth at the keypoints now (one read of the frame)
                    cache[f].kp_depth = depth_at(k, cache[f].kps)
                    depth_at._cache.pop(k, None)
            feats[k] = cache[f]
        return feats[k]

    ahead_match = _MatchAhead(cache, kf_frames)
    Kcv = intr.K
    loops: list[Loop] = []
    cv2.setRNGSeed(seed)
    verified = 0
    skip_until = -1
    from ..progress import progress

    try:
        for b, cand, same, keep, score in progress(plan, total=len(plan), desc="refine: loops", unit="keyframe"):
            if b <= skip_until:
                continue
            fb = feat(b)
            if fb is None:
                continue
            appearance = ~same | (not geometric)
            ref = 0.0
            if np.any(appearance & keep):  # appearance only: thumbnail similarity, relative to the recent neighbours
                near = [feat(a) for a in range(max(0, b - 3), b)]
                near = [x for x in near if x is not None]
                ref = float(np.median([fb.glob @ x.glob for x in near])) if near else 0.0
                for i in np.nonzero(appearance & keep)[0]:
                    fa = feat(int(cand[i]))
                    score[i] = -1.0 if fa is None else float(fb.glob @ fa.glob)
            accepted = 0
            best = _best_candidates(keep, score, cfg.loop_candidates).tolist()
            for j, i in enumerate(best):
                a = int(cand[i])
                fa = feat(a)
                if fa is None:
                    continue
                similarity = float(fb.glob @ fa.glob)
                if appearance[i] and similarity < 0.5 * ref:
                    continue
                key = ("matches", int(kf_frames[a]), int(kf_frames[b]))
                if key not in cache:
                    if j + 1 < len(best):
                        ahead_match.start(best[j + 1], cand, appearance, ref, fb, b)
                    cache[key] = ahead_match.take(key, fa, fb)
                verified += 1
                loop = _verify(intr, Kcv, a, b, fa, fb, depth_at, cfg, similarity, cache[key])
                if loop is not None:
                    loops.append(loop)
                    accepted += 1
                    if accepted >= cfg.loop_max_per_keyframe:
                        break
            if accepted:
                skip_until = b + cfg.loop_query_skip
    finally:
        ahead.close()
        ahead_match.close()
    n_desc = sum(x is not None for x in feats.values())
    log.info("loop closure: %d verified loops among %d keyframes (%d candidate pairs near in pose, %d keyframes "
             "described, %d pairs matched)", len(loops), K, n_pairs, n_desc, verified)
    return loops


def _verify(intr, Kcv, a, b, fa: _KfFeatures, fb: _KfFeatures, depth_at, cfg: RefineConfig, similarity: float,
            m: np.ndarray):
    import cv2

    if len(m) < cfg.loop_min_inliers:
        return None
    pa, pb = fa.kps[m[:, 0]], fb.kps[m[:, 1]]
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, cfg.loop_pnp_threshold_px, 0.999)
    if F is None or mask is None or int(mask.sum()) < cfg.loop_min_inliers:
        return None
    keep = mask.ravel().astype(bool)
    pa, pb = pa[keep], pb[keep]
    if fa.kp_depth is None and depth_at.depth_loader is not None:
        fa.kp_depth = depth_at(a, fa.kps)  # once per keyframe, only for those that get this far
        depth_at._cache.pop(a, None)
    da = fa.kp_depth[m[:, 0]][keep] if fa.kp_depth is not None else depth_at(a, pa)
    ok = (da > cfg.depth_min_m) & (da < cfg.depth_max_m)
    if ok.sum() < cfg.loop_min_inliers:
        return None
    Xa = intr.backproject(pa[ok], da[ok])
    res = cv2.solvePnPRansac(Xa, pb[ok], Kcv, None, reprojectionError=cfg.loop_pnp_threshold_px, iterationsCount=500,
                             confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    success, rvec, tvec, inl = res
    if not success or inl is None or len(inl) < cfg.loop_min_inliers:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(Xa[inl], pb[ok][inl], Kcv, None, rvec, tvec)
    b_from_a = np.eye(4)
    b_from_a[:3, :3] = cv2.Rodrigues(rvec)[0]
    b_from_a[:3, 3] = tvec.ravel()
    idx = np.nonzero(ok)[0][inl]
    ga = fa.kp_grey[m[:, 0]][keep][idx] if fa.kp_grey is not None else None
    return Loop(a, b, int(len(inl)), similarity, invert_pose(b_from_a), pa[idx], pb[idx], da[idx], grey_a=ga)


# --------------------------------------------------------------------------------------------
# pose graph
# --------------------------------------------------------------------------------------------


def _sim3_inv(S: np.ndarray) -> np.ndarray:
    """Inverse of similarity matrices (..., 4, 4) ``[sR t; 0 1]``."""
    A = S[..., :3, :3]
    s2 = np.einsum("...ij,...ij->...", A, A) / 3.0  # s^2 (rows of sR have norm s)
    out = np.zeros_like(S)
    Ai = np.swapaxes(A, -1, -2) / s2[..., None, None]
    out[..., :3, :3] = Ai
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Ai, S[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _pose_graph_problem(T0: np.ndarray, edges: list[tuple[int, int, np.ndarray]], n_odo: int, sigma_rot_deg: float,
                        sigma_trans_m: float, sigma_log_scale: float, sim3: bool, fixed: int, loop_sigma_scale: float):
    """The least-squares problem of :func:`optimise_pose_graph`: ``(resid, jac, nodes, n)``.

    ``resid(x)`` is the (dof E,) residual vector, ``jac(x)`` its sparse Jacobian by forward differences, ``nodes(x)``
    the (K, 4, 4) node matrices, ``n`` the number of unknowns. The Jacobian takes the step of SciPy's ``2-point``
    rule (``sqrt(eps) sign(x) max(1, |x|)``, as represented) per unknown, but perturbs every node at once and
    evaluates only the edges: each edge depends on its two end nodes, so one pass per degree of freedom and edge end
    gives every entry (2 dof edge passes, against one full residual per column group and a sparse assembly per
    group in ``approx_derivative``; a translation step leaves the rotations bit for bit, so those passes compute
    the translation rows only). The entries equal ``approx_derivative(resid, x, sparsity=...)``'s bit for bit (tested).
    """
    from scipy.sparse import csr_matrix
    from scipy.spatial.transform import Rotation

    K, E = len(T0), len(edges)
    ei = np.array([e[0] for e in edges])
    ej = np.array([e[1] for e in edges])
    Zinv = _sim3_inv(np.stack([e[2] for e in edges]))
    ks = np.r_[np.ones(n_odo), np.full(E - n_odo, loop_sigma_scale)][:, None]  # loop edges: looser or tighter
    wr = 1.0 / (np.radians(sigma_rot_deg) * ks)
    wt = 1.0 / (sigma_trans_m * ks)
    ws = 1.0 / (sigma_log_scale * ks[:, 0])
    dof = 7 if sim3 else 6
    free = np.array([k for k in range(K) if k != fixed])
    col = -np.ones(K, np.int64)
    col[free] = np.arange(len(free))

    def unknowns(x):
        X = np.zeros((K, dof))
        X[free] = x.reshape(-1, dof)
        return X

    def node_matrices(X):
        D = np.tile(np.eye(4), (K, 1, 1))
        sc = np.exp(X[:, 6]) if sim3 else np.ones(K)
        D[:, :3, :3] = Rotation.from_rotvec(X[:, :3]).as_matrix() * sc[:, None, None]
        D[:, :3, 3] = X[:, 3:6]
        return T0 @ D

    def edge_residuals(Si, Sj):  # (E, dof)
        Rel = Zinv @ _sim3_inv(Si) @ Sj
        A = Rel[:, :3, :3]
        s = np.cbrt(np.linalg.det(A))
        r = [Rotation.from_matrix(A / s[:, None, None]).as_rotvec() * wr, Rel[:, :3, 3] * wt]
        if sim3:
            r.append((np.log(s) * ws)[:, None])
        return np.concatenate(r, 1)

    def edge_translations(Si, Sj):  # the translation rows of edge_residuals
        return (Zinv @ _sim3_inv(Si) @ Sj)[:, :3, 3] * wt

    last: dict = {}  # the latest resid(x): least_squares asks for the Jacobian at the x it just evaluated

    def resid(x):
        S = node_matrices(unknowns(x))
        f = edge_residuals(S[ei], S[ej])
        last.update(x=np.array(x, copy=True), S=S, f=f)
        return f.ravel()

    # the Jacobian's pattern: edge e's dof rows x the dof columns of each free end (i ends, then j ends)
    ok_i, ok_j = col[ei] >= 0, col[ej] >= 0
    d_ = np.arange(dof)

    def entries(e_idx, node_col):
        r = np.broadcast_to(dof * e_idx[:, None, None] + d_[None, :, None], (len(e_idx), dof, dof))
        c = np.broadcast_to(dof * node_col[:, None, None] + d_[None, None, :], (len(e_idx), dof, dof))
        return r.ravel(), c.ravel()

    ri, ci = entries(np.nonzero(ok_i)[0], col[ei[ok_i]])
    rj, cj = entries(np.nonzero(ok_j)[0], col[ej[ok_j]])
    rows, cols = np.r_[ri, rj], np.r_[ci, cj]
    rel_step = np.finfo(np.float64).eps ** 0.5

    def jac(x):
        X = unknowns(x)
        if "x" in last and np.array_equal(last["x"], x):
            S, f0 = last["S"], last["f"]
        else:
            S = node_matrices(X)
            f0 = edge_residuals(S[ei], S[ej])
        h = rel_step * ((X >= 0).astype(float) * 2 - 1) * np.maximum(1.0, np.abs(X))
        dX = (X + h) - X
        Gi = np.zeros((E, dof, dof))  # [edge, residual row, unknown of the i end]
        Gj = np.zeros((E, dof, dof))
        for d in range(dof):
            Xp = X.copy()
            Xp[free, d] = X[free, d] + h[free, d]
            Sp = node_matrices(Xp)  # each node's matrix depends on its own unknowns only
            if 3 <= d < 6:
                Gi[:, 3:6, d] = (edge_translations(Sp[ei], S[ej]) - f0[:, 3:6]) / dX[ei, d][:, None]
                Gj[:, 3:6, d] = (edge_translations(S[ei], Sp[ej]) - f0[:, 3:6]) / dX[ej, d][:, None]
            else:
                Gi[:, :, d] = (edge_residuals(Sp[ei], S[ej]) - f0) / dX[ei, d][:, None]
                Gj[:, :, d] = (edge_residuals(S[ei], Sp[ej]) - f0) / dX[ej, d][:, None]
        data = np.r_[Gi[ok_i].ravel(), Gj[ok_j].ravel()]
        return csr_matrix((data, (rows, cols)), shape=(dof * E, dof * len(free)))

    return resid, jac, (lambda x: node_matrices(unknowns(x))), dof * len(free)


def optimise_pose_graph(
    kf_world_from_cam: np.ndarray,
    odometry: list[tuple[int, int, np.ndarray]],
    loops: list[tuple[int, int, np.ndarray]],
    sigma_rot_deg: float = 0.5,
    sigma_trans_m: float = 0.02,
    sigma_log_scale: float = 0.01,
    sim3: bool = False,
    fixed: int = 0,
    loop_sigma_scale: float = 1.0,
) -> np.ndarray:
    """SE(3) (or, monocular, Sim(3)) pose-graph optimisation; edges ``(i, j, i_from_j)``; new (K, 4, 4) poses.

    Nodes are ``S_k = S0_k @ Exp(x_k)``; residual of an edge: ``Log(Z^-1 S_i^-1 S_j)`` (rotation
    vector, translation, and with ``sim3`` the log of the scale) divided by the sigmas. Loop
    edges go through a soft-L1 loss so one wrong loop cannot bend the walk. Node ``fixed`` is the
    gauge. With ``sim3`` a loop edge's matrix may carry a scale (``s R`` block): the scale drift
    between its ends; the returned poses are rigid (the node scales only moved the positions).
    The Jacobian: :func:`_pose_graph_problem` (the same entries as SciPy's sparse finite differences,
    2x faster on the demo, 1.8x on 1354 keyframes; the poses bit for bit the same).
    """
    from scipy.optimize import least_squares

    T0 = np.asarray(kf_world_from_cam, np.float64)
    K = len(T0)
    if not loops:
        return T0.copy()
    edges = list(odometry) + list(loops)
    resid, jac, nodes, n = _pose_graph_problem(T0, edges, len(odometry), sigma_rot_deg, sigma_trans_m, sigma_log_scale,
                                               sim3, fixed, loop_sigma_scale)
    x0 = np.zeros(n)
    r0 = resid(x0)
    sol = least_squares(resid, x0, jac=jac, method="trf", loss="soft_l1", f_scale=3.0, x_scale="jac", max_nfev=100)
    log.info("pose graph (%s): %d keyframes, %d odometry + %d loop edges, cost %.1f -> %.1f",
             "Sim3" if sim3 else "SE3", K, len(odometry), len(loops), 0.5 * float((r0 ** 2).sum()),
             0.5 * float((sol.fun ** 2).sum()))
    S = nodes(sol.x)
    out = np.array(S, copy=True)
    sc = np.cbrt(np.linalg.det(S[:, :3, :3]))
    out[:, :3, :3] = S[:, :3, :3] / sc[:, None, None]
    return out


def loop_scale(lp: "Loop", intr: Intrinsics, depth_at) -> float:
    """Monocular: scale of keyframe b's map in units of a's, from the loop points' depths in both."""
    Xa = intr.backproject(lp.uv_a, lp.depth_a)
    b_from_a = invert_pose(lp.a_from_b)
    zb_a = (Xa @ b_from_a[:3, :3].T + b_from_a[:3, 3])[:, 2]
    zb_b = depth_at(lp.kf_b, lp.uv_b)
    ok = (zb_b > 0) & (zb_a > 0)
    if ok.sum() < 5:
        return 1.0
    return float(np.median(zb_a[ok] / zb_b[ok]))


def odometry_edges(kf_world_from_cam: np.ndarray, kf_segment: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    """Consecutive keyframes of the same segment, with their current relative pose."""
    T = kf_world_from_cam
    return [(k, k + 1, invert_pose(T[k]) @ T[k + 1]) for k in range(len(T) - 1) if kf_segment[k] == kf_segment[k + 1]]


def loop_edges_consistent(loops: list[Loop], kf_world_from_cam: np.ndarray, max_rot_deg: float = 30.0) -> list[Loop]:
    """Drop loops whose relative rotation disagrees grossly with the current estimate (rotation drifts slowly)."""
    out = []
    for lp in loops:
        cur = invert_pose(kf_world_from_cam[lp.kf_a]) @ kf_world_from_cam[lp.kf_b]
        d = np.degrees(np.linalg.norm(so3_log(cur[:3, :3].T @ lp.a_from_b[:3, :3])))
        if d <= max_rot_deg:
            out.append(lp)
    return out


__all__ = ["Loop", "SparseDepth", "detect_loops", "loop_candidate_pairs", "optimise_pose_graph", "odometry_edges", "loop_edges_consistent",
           "loop_scale"]
