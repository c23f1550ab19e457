"""Dense-depth refinement of the keyframe poses (RGB-D): point-to-plane ICP of each keyframe's depth.

Why: the sparse bundle adjustment minimises colour reprojection error and is only as good as the colour
camera model (7-Scenes' assumed fx = 525 is 1-2 % off, see ``safeguard.camera_check``). Dense depth
back-projected with the registered depth's intrinsics does not depend on the colour focal length and does
not darken.

:func:`refine_with_depth_graph`:

1. per keyframe a cloud from its depth image (:func:`keyframe_cloud`: every ``depth_graph_stride``-th pixel,
   depths in ``[depth_min_m, depth_graph_max_depth_m]``, normals from the pixel grid, ``depth_graph_voxel_m``);
2. ``depth_graph_mode: window`` (default; frame-to-local-model, as KinectFusion registers frames to its model):
   each keyframe (its cloud at ``depth_graph_source_voxel_factor`` x voxel) is registered to the clouds of its
   ``depth_graph_window`` neighbours on each side at the input poses; one Jacobi pass.
   ``pairs`` (Open3D multiway registration): pairwise ICP edges (consecutive + ``depth_graph_neighbours`` + the
   verified loops), information from ``get_information_matrix_from_point_clouds``, Open3D's
   ``global_optimization`` (LM + line process; non-consecutive edges "uncertain"); measured worse on the kitchens
   (pairwise errors accumulate; see docs/notes/refine.md);
3. a registration is an outlier when its overlap (fitness) is under ``depth_graph_min_fitness`` or ICP moved it
   more than ``depth_graph_max_change_m`` / ``_deg``; directions the geometry does not constrain (a wall, a
   corridor) keep their start (:func:`_keep_degenerate`);
4. judgement (:func:`_judge`): the held-out colour tracks where the caller says the camera model passed its
   check (``judge_colour``), else held-out depth pairs (keyframes never in each other's model, truncated
   point-to-plane distance), plus the step-change limit; rejected -> the input poses.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ..geometry import Intrinsics, invert_pose, so3_log
from .config import RefineConfig

log = logging.getLogger(__name__)


def strided_depth(depth_m: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """The pixels :func:`keyframe_cloud` uses (every ``depth_graph_stride``-th in u and v), copied: 1/16 of the image."""
    s = max(1, int(cfg.depth_graph_stride))
    return np.array(depth_m[::s, ::s], np.float32)


def keyframe_cloud(depth_m: np.ndarray, intr: Intrinsics, cfg: RefineConfig, prestrided: bool = False):
    """Open3D point cloud (camera frame, metres) with normals from one depth image, or None if too few points.

    Points on the ``depth_graph_stride`` pixel grid; normals from the grid's central differences (the cross product
    of the horizontal and vertical tangents, oriented to the camera; none across depth jumps over 5 %), then a
    voxel filter (``depth_graph_voxel_m``) that averages points and normals per voxel. The grid normals span
    2 x stride pixels (8 px: 1.5-4.5 cm at 1-3 m), like Open3D's ``estimate_normals`` over ~2 voxels, 10x cheaper.
    ``prestrided``: ``depth_m`` is :func:`strided_depth`'s output already."""
    import open3d as o3d

    s = max(1, int(cfg.depth_graph_stride))
    d = np.asarray(depth_m, np.float64) if prestrided else np.asarray(depth_m, np.float64)[::s, ::s]
    v, u = np.mgrid[0:d.shape[0] * s:s, 0:d.shape[1] * s:s]
    ok = np.isfinite(d) & (d > cfg.depth_min_m) & (d < cfg.depth_graph_max_depth_m)
    if ok.sum() < 100:
        return None
    z = np.where(ok, d, 0.0)
    P = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], -1)
    tx = P[1:-1, 2:] - P[1:-1, :-2]
    ty = P[2:, 1:-1] - P[:-2, 1:-1]
    zc = z[1:-1, 1:-1]
    good = (ok[1:-1, 1:-1] & ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1]
            & (np.abs(tx[..., 2]) < 0.05 * zc) & (np.abs(ty[..., 2]) < 0.05 * zc))
    n = np.cross(tx[good], ty[good])
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 0
    pts = P[1:-1, 1:-1][good][keep]
    n = n[keep] / norm[keep, None]
    n *= -np.sign(np.einsum("ij,ij->i", n, pts))[:, None]  # towards the camera (the origin)
    if len(pts) < 100:
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(n)
    pc = pc.voxel_down_sample(cfg.depth_graph_voxel_m)
    if len(pc.points) < 50:
        return None
    pc.normalize_normals()
    return pc


def register_pair(cloud_a, cloud_b, a_from_b_init: np.ndarray, cfg: RefineConfig, information: bool = True) -> dict:
    """Point-to-plane ICP of keyframe b's cloud onto a's from an initial ``a_from_b``.

    Returns ``a_from_b`` (refined), ``information`` (6x6, Open3D's order: rotation, translation), ``fitness``,
    ``rmse``, ``change_m``, ``change_deg`` (the ICP correction) and ``ok`` (fitness and change within limits)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    dist = cfg.depth_graph_max_corr_factor * cfg.depth_graph_voxel_m
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=cfg.depth_graph_voxel_m))
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                      max_iteration=int(cfg.depth_graph_icp_iterations))
    res = reg.registration_icp(cloud_b, cloud_a, dist, np.asarray(a_from_b_init, np.float64), est, crit)
    T = np.asarray(res.transformation).copy()
    degenerate = 0
    c = np.asarray(res.correspondence_set)
    if len(c) >= 6 and cfg.depth_graph_min_constraint > 0:
        T, degenerate = _keep_degenerate(T, a_from_b_init, np.asarray(cloud_a.points)[c[:, 1]],
                                         np.asarray(cloud_a.normals)[c[:, 1]], cfg.depth_graph_min_constraint)
    delta = invert_pose(a_from_b_init) @ T
    change_m = float(np.linalg.norm(delta[:3, 3]))
    change_deg = float(np.degrees(np.linalg.norm(so3_log(delta[:3, :3]))))
    info = (np.asarray(reg.get_information_matrix_from_point_clouds(cloud_b, cloud_a, dist, T)).copy()
            if information else None)
    ok = (res.fitness >= cfg.depth_graph_min_fitness and change_m <= cfg.depth_graph_max_change_m
          and change_deg <= cfg.depth_graph_max_change_deg and np.isfinite(T).all())
    return {"a_from_b": T, "information": info, "fitness": float(res.fitness), "rmse": float(res.inlier_rmse),
            "degenerate_directions": degenerate,
            "change_m": change_m, "change_deg": change_deg, "ok": bool(ok)}


def _keep_degenerate(T: np.ndarray, T_init: np.ndarray, q: np.ndarray, n: np.ndarray, min_share: float):
    """Degeneracy-aware ICP result (Zhang, Kaess, Singh, ICRA 2016, "solution remapping"): along the directions
    of the 6-DoF motion that the matched points and normals ``q``, ``n`` (target frame) hardly constrain (a wall,
    a corridor: eigenvalues of the point-to-plane information under ``min_share``, rotation scaled by the points'
    spread about their centroid), ICP's step is noise; the correction keeps only the constrained directions.
    Returns (T, number of degenerate directions)."""
    from scipy.spatial.transform import Rotation

    cen = q.mean(0)
    L = float(np.sqrt(np.mean(np.sum((q - cen) ** 2, 1)))) or 1.0
    J = np.hstack([np.cross(q - cen, n) / L, n])
    w, V = np.linalg.eigh(J.T @ J / len(q))
    w = w / max(w.sum(), 1e-12) * 2.0  # a fully constrained motion has shares ~1/3 per direction (x2: six)
    bad = V[:, w < min_share]
    if bad.shape[1] == 0:
        return T, 0
    D = T @ invert_pose(T_init)  # ICP's correction in the target frame; about the centroid:
    Rd, td = D[:3, :3], D[:3, 3]
    xi = np.r_[Rotation.from_matrix(Rd).as_rotvec() * L, Rd @ cen + td - cen]
    xi -= bad @ (bad.T @ xi)
    R = Rotation.from_rotvec(xi[:3] / L).as_matrix()
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = xi[3:] + cen - R @ cen
    return out @ T_init, int(bad.shape[1])


def _consistency(clouds, poses: np.ndarray, pairs, dist: float, sources=None) -> float:
    """Mean truncated squared point-to-plane distance (m^2) of the pairs' clouds at the poses: for each point of
    b, ``min(r, dist)^2`` with r its distance along a's normal at the nearest point of a within ``dist``, ``dist^2``
    without one (no overlap counts as inconsistent); lower is more consistent."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    cost, n = 0.0, 0
    for a, b in pairs:
        T = invert_pose(poses[a]) @ poses[b]
        src = clouds[b] if sources is None else sources[b]
        ev = reg.evaluate_registration(src, clouds[a], dist, T)
        c = np.asarray(ev.correspondence_set)
        nb = len(src.points)
        if len(c):
            p = np.asarray(src.points)[c[:, 0]] @ T[:3, :3].T + T[:3, 3]
            q = np.asarray(clouds[a].points)[c[:, 1]]
            nrm = np.asarray(clouds[a].normals)[c[:, 1]]
            r = np.minimum(np.abs(np.einsum("ij,ij->i", p - q, nrm)), dist)
            cost += (float(np.sum(r ** 2)) + (nb - len(c)) * dist ** 2) / nb
        else:
            cost += dist ** 2
        n += 1
    return cost / n if n else float("nan")


def _window_model(clouds, poses: np.ndarray, i: int, w: int, kf_segment: np.ndarray, vox: float):
    """Keyframe i's local model: the clouds of keyframes i-w..i+w of its segment (not i) at the poses, in world."""
    import open3d as o3d

    m = o3d.geometry.PointCloud()
    for j in range(max(0, i - w), min(len(clouds), i + w + 1)):
        if j != i and clouds[j] is not None and kf_segment[j] == kf_segment[i]:
            c = o3d.geometry.PointCloud(clouds[j])
            c.transform(poses[j])
            m += c
    return m if len(m.points) else None


def _edges(kf_segment: np.ndarray, k_extra: int, loops) -> list[tuple[int, int, str]]:
    K = len(kf_segment)
    out = []
    for i in range(K):
        for j in range(i + 1, min(K, i + 2 + k_extra)):
            if kf_segment[j] != kf_segment[i]:
                break
            out.append((i, j, "odometry" if j == i + 1 else "neighbour"))
    have = {(a, b) for a, b, _ in out}
    for lp in loops:
        a, b = sorted((int(lp.kf_a), int(lp.kf_b)))
        if (a, b) not in have:
            out.append((a, b, "loop"))
            have.add((a, b))
    return out


def refine_with_depth_graph(cfg: RefineConfig, intr: Intrinsics, kf_poses: np.ndarray, kf_segment: np.ndarray,
                            depth_loader, loops=(), loops_measured=(), clouds=None, judge_colour=None):
    """Keyframe poses refined by the dense-depth pose graph (see the module docstring).

    ``kf_poses``: (K, 4, 4) world_from_cam to start from (VO or bundle-adjusted); ``depth_loader(k)`` returns
    keyframe k's depth image (metres, colour camera) or None; ``loops``: verified :class:`.loops.Loop` s whose
    keyframe pairs become edges started from the current poses (loops the poses hold), ``loops_measured``: loops
    the poses do not hold (e.g. dropped by the safeguard), started from the loop's measured relative pose (both
    pairs mode only). Returns ``(poses, info)``: the input poses when the result is rejected or cannot
    be built (``info["decision"]`` says why)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    K = len(kf_poses)
    info: dict = {"keyframes": K}
    known = dict(clouds or {})  # strided depth read already (keyframe -> strided_depth or None)
    info["depth_reused"] = len(known)
    clouds = []
    for k in range(K):
        if k in known:
            d = known[k]
            clouds.append(None if d is None else keyframe_cloud(d, intr, cfg, prestrided=True))
            continue
        d = depth_loader(k)
        clouds.append(None if d is None else keyframe_cloud(d, intr, cfg))
    have = np.array([c is not None for c in clouds])
    info["clouds"] = int(have.sum())
    info["cloud_points_median"] = int(np.median([len(c.points) for c in clouds if c is not None])) if have.any() else 0
    t1 = time.perf_counter()
    info["clouds_s"] = round(t1 - t0, 3)
    if have.sum() < 2:
        info["decision"] = "no_depth"
        log.info("depth graph: fewer than 2 keyframes with depth, skipped")
        return kf_poses.copy(), info
    if cfg.depth_graph_mode == "window":
        return _refine_window(cfg, kf_poses, kf_segment, clouds, have, info, t0, t1, judge_colour)
    held = {tuple(sorted((int(lp.kf_a), int(lp.kf_b)))) for lp in loops}
    loop_meas = {tuple(sorted((int(lp.kf_a), int(lp.kf_b)))):
                 (lp.a_from_b if lp.kf_a < lp.kf_b else invert_pose(lp.a_from_b)) for lp in loops_measured}
    loop_meas = {k: v for k, v in loop_meas.items() if k not in held}
    edges = _edges(kf_segment, int(cfg.depth_graph_neighbours), list(loops) + list(loops_measured))
    results = []
    counts = {"odometry": [0, 0], "neighbour": [0, 0], "loop": [0, 0]}  # [accepted, rejected]
    for a, b, kind in edges:
        if not (have[a] and have[b]):
            results.append((a, b, kind, None))
            continue
        init = invert_pose(kf_poses[a]) @ kf_poses[b]
        if kind == "loop" and (a, b) in loop_meas:
            init = loop_meas[(a, b)]
        r = register_pair(clouds[a], clouds[b], init, cfg)
        results.append((a, b, kind, r))
        counts[kind][0 if r["ok"] else 1] += 1
    good_info = [r["information"] for _, _, kind, r in results if r is not None and r["ok"] and kind == "odometry"]
    med_info = np.median(np.stack(good_info), 0) if good_info else None
    pg = reg.PoseGraph()
    for k in range(K):
        pg.nodes.append(reg.PoseGraphNode(np.asarray(kf_poses[k], np.float64)))
    n_fallback = 0
    for a, b, kind, r in results:
        if r is not None and r["ok"]:
            pg.edges.append(reg.PoseGraphEdge(b, a, r["a_from_b"], r["information"], uncertain=kind != "odometry"))
        elif kind == "odometry" and med_info is not None:  # keep the chain: the current relative pose
            pg.edges.append(reg.PoseGraphEdge(b, a, invert_pose(kf_poses[a]) @ kf_poses[b], med_info, uncertain=False))
            n_fallback += 1
    info["edges"] = {k: {"accepted": v[0], "rejected": v[1]} for k, v in counts.items()}
    info["odometry_fallback"] = n_fallback
    fit = [r["fitness"] for _, _, _, r in results if r is not None and r["ok"]]
    info["fitness_median"] = float(np.median(fit)) if fit else None
    t2 = time.perf_counter()
    info["icp_s"] = round(t2 - t1, 3)
    if med_info is None:
        info["decision"] = "no_edges"
        log.warning("depth graph: no consecutive keyframe pair registered, skipped")
        return kf_poses.copy(), info
    dist = cfg.depth_graph_max_corr_factor * cfg.depth_graph_voxel_m
    option = reg.GlobalOptimizationOption(max_correspondence_distance=dist, edge_prune_threshold=0.25,
                                          preference_loop_closure=cfg.depth_graph_loop_preference, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    out = np.stack([np.asarray(n.pose) for n in pg.nodes])
    info["edges_kept"] = len(pg.edges)
    t3 = time.perf_counter()
    info["optimise_s"] = round(t3 - t2, 3)
    return _judge(cfg, kf_poses, out, kf_segment, clouds, have, info, t0, t3, int(cfg.depth_graph_neighbours) + 2,
                  judge_colour)


def _refine_window(cfg: RefineConfig, kf_poses, kf_segment, clouds, have, info, t0, t1, judge_colour):
    """Frame-to-local-model: every keyframe's cloud registered (point-to-plane ICP) to the clouds of its
    ``depth_graph_window`` neighbours on each side at the input poses (KinectFusion-like frame-to-model, one
    Jacobi pass: all keyframes against models at the input poses)."""
    K = len(kf_poses)
    w = int(cfg.depth_graph_window)
    out = kf_poses.copy()
    src_vox = cfg.depth_graph_source_voxel_factor * cfg.depth_graph_voxel_m
    sources = [None if c is None else (c.voxel_down_sample(src_vox) if src_vox > cfg.depth_graph_voxel_m else c)
               for c in clouds]
    acc = rej = 0
    fit = []
    for i in range(K):
        if not have[i]:
            continue
        m = _window_model(clouds, kf_poses, i, w, kf_segment, cfg.depth_graph_voxel_m)
        if m is None:
            continue
        # "a" = the model (world frame), "b" = keyframe i
        r = register_pair(m, sources[i], kf_poses[i], cfg, information=False)
        if r["ok"]:
            out[i] = r["a_from_b"]
            acc += 1
            fit.append(r["fitness"])
        else:
            rej += 1
    info["registrations"] = {"accepted": acc, "rejected": rej}
    info["fitness_median"] = float(np.median(fit)) if fit else None
    t2 = time.perf_counter()
    info["icp_s"] = round(t2 - t1, 3)
    if acc == 0:
        info["decision"] = "no_edges"
        log.warning("depth graph: no keyframe registered to its local model, skipped")
        return kf_poses.copy(), info
    return _judge(cfg, kf_poses, out, kf_segment, clouds, have, info, t0, t2, w + 2, judge_colour, sources)


def _judge(cfg: RefineConfig, kf_in, out, kf_segment, clouds, have, info, t0, t_start, gap: int, judge_colour,
           sources=None):
    """Keep ``out`` only if it is not worse than ``kf_in``: the held-out colour tracks when ``judge_colour`` (a
    callable poses -> safeguard verdict, given where the camera model passed its check), else held-out depth:
    keyframe pairs ``gap`` apart (no edge / not in each other's model) by truncated point-to-plane distance;
    both with the step-change limit."""
    K = len(kf_in)
    dist = cfg.depth_graph_max_corr_factor * cfg.depth_graph_voxel_m
    # every 2nd keyframe's pair (neighbouring pairs overlap in what they test); b's side at the source resolution
    pairs = [(i, i + gap) for i in range(0, K - gap, 2)
             if have[i] and have[i + gap] and kf_segment[i] == kf_segment[i + gap]]
    c_in = _consistency(clouds, kf_in, pairs, dist, sources)
    c_out = _consistency(clouds, out, pairs, dist, sources)
    steps_in = np.einsum("nij,njk->nik", invert_pose(kf_in[:-1]), kf_in[1:])
    steps_out = np.einsum("nij,njk->nik", invert_pose(out[:-1]), out[1:])
    same = kf_segment[:-1] == kf_segment[1:]
    dt = np.linalg.norm(steps_in[:, :3, 3] - steps_out[:, :3, 3], axis=1)[same]
    dr = np.array([np.degrees(np.linalg.norm(so3_log(A[:3, :3].T @ B[:3, :3]))) for A, B in zip(steps_in, steps_out)])
    dr = dr[same] if len(dr) else dr
    lim = cfg.max_step_change_sigmas
    beyond = int(np.sum((dt > lim * cfg.pgo_sigma_m) | (dr > lim * cfg.pgo_sigma_deg)))
    info.update({"holdout_pairs": len(pairs), "holdout_in_mm2": 1e6 * c_in, "holdout_out_mm2": 1e6 * c_out,
                 "step_change_max_m": float(dt.max()) if len(dt) else 0.0, "steps_beyond_limit": beyond})
    depth_ok = not pairs or not np.isfinite(c_in) or c_out <= c_in * (1 + cfg.depth_graph_tolerance)
    if judge_colour is not None:
        verdict = judge_colour(out)
        info["judged_by"] = "held-out colour tracks (camera model passed its check)"
        info["colour_check"] = verdict
        ok = bool(verdict["ok"]) and beyond == 0
    else:
        info["judged_by"] = "held-out depth pairs"
        ok = depth_ok and beyond == 0
    info["decision"] = "accepted" if ok else "rejected"
    info["judge_s"] = round(time.perf_counter() - t_start, 3)
    info["total_s"] = round(time.perf_counter() - t0, 3)
    log.info("depth graph (%s): %d clouds, held-out depth consistency %.3f -> %.3f mm^2 over %d pairs, judged by %s: %s "
             "(%.1f s)", cfg.depth_graph_mode, info["clouds"], 1e6 * c_in, 1e6 * c_out, len(pairs), info["judged_by"],
             info["decision"], info["total_s"])
    if not ok:
        log.warning("depth graph: rejected (%s; %d steps beyond the limit); poses kept", info["judged_by"], beyond)
        return kf_in.copy(), info
    return out, info
