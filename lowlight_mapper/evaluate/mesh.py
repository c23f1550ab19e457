"""Mesh accuracy against a ground-truth surface (Tanks and Temples style, Knapitsch et al. 2017).

Both surfaces are sampled uniformly by area (``samples`` points each, fixed seed). ``d(a, B)`` is
the distance of a sample to the other surface: exact point-to-triangle distance when that surface
is a mesh (Open3D ``RaycastingScene.compute_distance``; no bias from sample spacing), distance to
the nearest point when it is a point cloud:

- accuracy: mean (and median, 90th percentile) of ``d(r, GT)`` over reconstruction samples ``r``;
- completeness: mean (median, 90th pct.) of ``d(g, REC)`` over ground-truth samples ``g``;
- chamfer: ``(accuracy + completeness) / 2`` (the mean of the two means, metres);
- precision: share of reconstruction samples within ``threshold`` of GT; recall: share of GT samples
  within ``threshold`` of the reconstruction; F-score = 2PR / (P + R).

A partial scan is not penalised for walls it never saw when GT is cropped first (``crop``):
``"bbox"`` keeps GT samples inside the reconstruction's axis-aligned box grown by 2 x threshold;
``"observed"`` keeps GT samples that at least one camera of the trajectory saw (inside the image, in
the depth range and not hidden behind other GT surface: ray-cast visibility; ``min_views`` sets
how many cameras must have seen it). ``"none"`` uses all of GT. With a crop, GT is sampled densely
enough that about ``samples`` points fall within 0.5 m of the reconstruction's box, so a small
scan of a big site is still measured with enough samples; ``gt_kept_fraction`` is the share of
those that survive the crop. The result says which was used. ``icp=True`` first aligns the reconstruction to GT
(point-to-plane ICP with a Tukey kernel, coarse to fine), reporting the transform.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger(__name__)

CROPS = ("none", "bbox", "observed")


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly distributed by area on a triangle mesh (deterministic for a seed)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError("mesh has zero area")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(t), size=n, p=area / total)
    r1 = np.sqrt(rng.random(n))[:, None]
    r2 = rng.random(n)[:, None]
    return (1 - r1) * a[idx] + r1 * (1 - r2) * b[idx] + r1 * r2 * c[idx]


def load_surface(path: str | Path, samples: int, seed: int = 0) -> tuple[np.ndarray, object | None]:
    """Sample a mesh file, or take the points of a point-cloud file; returns (points, legacy mesh or None)."""
    import open3d as o3d

    from ..fuse.clean import read_mesh

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    mesh = None
    try:
        mesh = read_mesh(path)
    except InputError:
        mesh = None
    if mesh is not None and len(mesh.triangles):
        try:
            return sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.triangles), samples, seed), mesh
        except ValueError as e:
            raise InputError(path, str(e)) from None
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise InputError(path, "neither a mesh with triangles nor a point cloud")
    if not np.all(np.isfinite(pts)):
        raise InputError(path, "non-finite coordinates")
    if len(pts) > samples:
        pts = pts[np.random.default_rng(seed).choice(len(pts), samples, replace=False)]
    return pts, None


def icp_align(source_pts: np.ndarray, target_pts: np.ndarray, threshold: float, init: np.ndarray | None = None,
              max_dist: float | None = None) -> tuple[np.ndarray, dict]:
    """Point-to-plane ICP (Tukey kernel) of ``source`` onto ``target``, coarse to fine; (4x4, info)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source_pts))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target_pts))
    start = max_dist if max_dist is not None else max(10 * threshold, 0.1)
    vox = max(threshold / 2, 0.005)
    src_d, tgt_d = src.voxel_down_sample(vox), tgt.voxel_down_sample(vox)
    tgt_d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * vox, max_nn=30))
    T = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    res = None
    for d in (start, start / 2.5, max(start / 6, 2 * threshold)):
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=d))
        res = reg.registration_icp(src_d, tgt_d, d, T, est, reg.ICPConvergenceCriteria(max_iteration=50))
        T = np.asarray(res.transformation)
    info = {"fitness": float(res.fitness), "inlier_rmse": float(res.inlier_rmse),
            "transform": T.round(6).tolist(), "max_correspondence_m": float(start)}
    return T, info


def trajectory_alignment(estimate, reference, max_dt: float = 0.02) -> tuple[np.ndarray, dict]:
    """SE(3) (Umeyama, no scale) taking an estimated trajectory onto a reference one (associated by time).

    Used to bring a reconstruction from the tracker's world frame into the GT mesh's frame before
    ICP. Returns (4x4 gt_from_estimate, info).
    """
    from ..geometry import associate_timestamps, umeyama

    ia, ib = associate_timestamps(estimate.timestamps, reference.timestamps, max_diff=max_dt)
    if len(ia) < 3:
        raise ValueError(f"only {len(ia)} poses of the two trajectories share a timestamp (max_dt {max_dt} s)")
    sim = umeyama(estimate.positions_xyz[ia], reference.positions_xyz[ib], with_scale=False)
    T = sim.matrix()
    res = reference.positions_xyz[ib] - (estimate.positions_xyz[ia] @ sim.R.T + sim.t)
    return T, {"pairs": int(len(ia)), "rmse_m": float(np.sqrt((res ** 2).sum(1).mean()))}


def observed_mask(gt_mesh, points: np.ndarray, world_from_cam: np.ndarray, intrinsics, depth_min: float = 0.1,
                  depth_max: float = 4.0, tol: float = 0.03, max_views: int = 150, min_views: int = 1) -> np.ndarray:
    """Which ``points`` (on ``gt_mesh``) at least ``min_views`` of the cameras (at most ``max_views``
    of them, evenly spread) saw: in the image, in the depth range, not occluded."""
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt_mesh))
    T = np.asarray(world_from_cam).reshape(-1, 4, 4)
    if len(T) > max_views:
        T = T[np.linspace(0, len(T) - 1, max_views).round().astype(int)]
    k = intrinsics
    # ray-cast at half resolution: enough for visibility and 4x cheaper
    s = 0.5
    w, h = int(round(k.width * s)), int(round(k.height * s))
    Ks = np.array([[k.fx * s, 0, (k.cx + 0.5) * s - 0.5], [0, k.fy * s, (k.cy + 0.5) * s - 0.5], [0, 0, 1]])
    seen = np.zeros(len(points), np.int32)

    def visible(wfc: np.ndarray) -> np.ndarray:
        """Indices of the points camera ``wfc`` sees."""
        cfw = np.linalg.inv(wfc)
        rays = scene.create_rays_pinhole(o3c.Tensor(Ks), o3c.Tensor(cfw), w, h)
        ans = scene.cast_rays(rays)
        r = rays.numpy()
        t = ans["t_hit"].numpy()
        hitp = r[..., :3] + r[..., 3:] * np.where(np.isfinite(t), t, 0)[..., None]
        zmap = np.where(np.isfinite(t), (hitp @ cfw[:3, :3].T + cfw[:3, 3])[..., 2], np.inf)
        pc = points @ cfw[:3, :3].T + cfw[:3, 3]
        z = pc[:, 2]
        ok = (z > depth_min) & (z < depth_max)
        u = np.full(len(z), -1)
        v = np.full(len(z), -1)
        u[ok] = np.round(Ks[0, 0] * pc[ok, 0] / z[ok] + Ks[0, 2]).astype(int)
        v[ok] = np.round(Ks[1, 1] * pc[ok, 1] / z[ok] + Ks[1, 2]).astype(int)
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(ok)[0]
        vis = z[idx] <= zmap[v[idx], u[idx]] + tol
        return idx[vis]

    # views in two threads: one's numpy work overlaps the other's ray casting (both release the GIL);
    # the counts are sums of integers, so the order of the views does not matter
    from concurrent.futures import ThreadPoolExecutor

    scene.cast_rays(o3c.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)))  # the scene commits on first use
    with ThreadPoolExecutor(max_workers=2) as pool:
        for idx in pool.map(visible, T):
            seen[idx] += 1
    return seen >= min_views


def distance_to(points: np.ndarray, mesh=None, cloud: np.ndarray | None = None,
                transform: np.ndarray | None = None) -> np.ndarray:
    """Unsigned distance of ``points`` to a legacy mesh (exact) or else to a point set (nearest point).

    ``transform`` (4x4) is applied to the mesh first.
    """
    if mesh is not None and len(mesh.triangles):
        import open3d as o3d
        import open3d.core as o3c

        tm = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
        if transform is not None:
            tm = tm.transform(o3c.Tensor(np.asarray(transform, dtype=np.float64)))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(tm.to(o3c.Device("CPU:0")))
        d = scene.compute_distance(o3c.Tensor(np.asarray(points, dtype=np.float32))).numpy()
        return d.astype(np.float64)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(cloud).query(points, workers=-1)
    return d


def surface_metrics(rec_pts: np.ndarray, gt_pts: np.ndarray, threshold: float, rec_mesh=None, gt_mesh=None,
                    rec_transform: np.ndarray | None = None) -> dict:
    """Accuracy / completeness / Chamfer / precision / recall / F-score from two sample sets.

    With ``rec_mesh`` / ``gt_mesh`` the distances go to the exact surfaces (see module doc);
    ``rec_transform`` is the transform already applied to ``rec_pts`` (it moves ``rec_mesh`` too).
    """
    d_rec = distance_to(rec_pts, gt_mesh, gt_pts)
    d_gt = distance_to(gt_pts, rec_mesh, rec_pts, transform=rec_transform)
    p = float((d_rec < threshold).mean())
    r = float((d_gt < threshold).mean())
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return {
        "threshold_m": float(threshold),
        "accuracy_m": float(d_rec.mean()), "accuracy_median_m": float(np.median(d_rec)),
        "accuracy_p90_m": float(np.percentile(d_rec, 90)),
        "completeness_m": float(d_gt.mean()), "completeness_median_m": float(np.median(d_gt)),
        "completeness_p90_m": float(np.percentile(d_gt, 90)),
        "chamfer_m": float((d_rec.mean() + d_gt.mean()) / 2),
        "precision": p, "recall": r, "fscore": float(f),
        "rec_samples": int(len(rec_pts)), "gt_samples": int(len(gt_pts)),
    }


def evaluate_mesh(rec_path: str | Path, gt_path: str | Path, threshold: float = 0.02, samples: int = 200000,
                  icp: bool = False, crop: str = "none", trajectory=None, intrinsics=None,
                  depth_max: float = 4.0, seed: int = 0, min_views: int = 1,
                  init_transform: np.ndarray | None = None) -> dict:
    """Evaluate a reconstructed mesh (or point cloud) against a GT mesh; returns a JSON-able dict.

    ``crop="observed"`` needs ``trajectory`` (a :class:`~lowlight_mapper.geometry.Trajectory` in
    the GT frame, after any alignment) and ``intrinsics``. ``init_transform`` (4x4, e.g. from
    :func:`trajectory_alignment`) maps the reconstruction into the GT frame before ICP; the
    trajectory for ``"observed"`` is then taken to be in the reconstruction's frame and moved too.
    """
    if threshold <= 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    if crop not in CROPS:
        raise ValueError(f"crop must be one of {CROPS}, got {crop!r}")
    rec_pts, rec_mesh = load_surface(rec_path, samples, seed)
    T0 = np.eye(4) if init_transform is None else np.asarray(init_transform, dtype=np.float64)
    if init_transform is not None:
        rec_pts = rec_pts @ T0[:3, :3].T + T0[:3, 3]
    gt_pts, gt_mesh = load_surface(gt_path, samples, seed + 1)
    if crop != "none" and gt_mesh is not None:
        # a partial scan of a big GT: sample GT more densely so ~``samples`` land near the scan
        lo, hi = rec_pts.min(axis=0) - 0.5, rec_pts.max(axis=0) + 0.5
        n_try = samples
        while True:
            inside = np.all((gt_pts >= lo) & (gt_pts <= hi), axis=1)
            k = int(inside.sum())
            if k >= 0.8 * samples or n_try >= 20_000_000 or k == len(gt_pts):
                break
            n_try = int(min(20_000_000, n_try * min(50.0, 1.2 * samples / max(k, 1))))
            gt_pts = sample_surface(np.asarray(gt_mesh.vertices), np.asarray(gt_mesh.triangles), n_try, seed + 1)
        if k < len(gt_pts):
            gt_pts = gt_pts[inside]
            log.info("GT sampled with %d points, %d near the reconstruction", n_try, k)
    out: dict = {"reconstruction": str(rec_path), "ground_truth": str(gt_path), "crop": crop, "icp": None,
                 "samples": samples, "seed": seed}
    T = T0
    if init_transform is not None:
        out["init_transform"] = T0.round(6).tolist()
    if icp:
        T_icp, info = icp_align(rec_pts, gt_pts, threshold)
        rec_pts = rec_pts @ T_icp[:3, :3].T + T_icp[:3, 3]
        T = T_icp @ T0
        out["icp"] = info
        log.info("ICP: fitness %.3f, rmse %.4f m", info["fitness"], info["inlier_rmse"])
    n_gt = len(gt_pts)
    out["gt_samples_near_reconstruction"] = n_gt
    if crop == "bbox":
        m = 2 * threshold
        lo, hi = rec_pts.min(axis=0) - m, rec_pts.max(axis=0) + m
        gt_pts = gt_pts[np.all((gt_pts >= lo) & (gt_pts <= hi), axis=1)]
    elif crop == "observed":
        if trajectory is None or intrinsics is None:
            raise ValueError("crop='observed' needs the trajectory and the camera intrinsics")
        if gt_mesh is None:
            raise ValueError("crop='observed' needs GT as a mesh (ray-cast visibility)")
        wfc = trajectory.world_from_cam
        if icp or init_transform is not None:  # cameras live in the reconstruction frame: move them with it
            wfc = np.einsum("ij,njk->nik", T, wfc)
        gt_pts = gt_pts[observed_mask(gt_mesh, gt_pts, wfc, intrinsics, depth_max=depth_max, tol=max(threshold, 0.02),
                                      min_views=min_views)]
        out["min_views"] = min_views
    if len(gt_pts) == 0:
        raise ValueError(f"no ground-truth samples left after crop={crop!r}: are the meshes in the same frame?")
    out["gt_kept_fraction"] = round(len(gt_pts) / n_gt, 4)
    moved = icp or init_transform is not None
    out.update(surface_metrics(rec_pts, gt_pts, threshold, rec_mesh, gt_mesh, T if moved else None))
    out["distance"] = "point-to-mesh" if gt_mesh is not None else "point-to-point"
    return out
