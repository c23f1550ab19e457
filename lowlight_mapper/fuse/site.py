"""Site frame: fit the floor plane, make z point up, line walls up with x/y.

The floor is the lowest large plane whose normal is within 35 degrees of the "down" direction of
the cameras (the mean of the cameras' +y axes: OpenCV y points down in the image; robots keep the
camera about level, hand-held cameras pitch down by 20-30 degrees, hence the wide cone). Planes are found by RANSAC (``segment_plane``) among points
whose normals are near vertical; the floor is the lowest (along down) of those holding at least a
quarter of the points of the biggest one, and it has to lie below the cameras. The heading is
fixed by the dominant wall direction (circular mean of 4x the horizontal normal angle, a
Manhattan-world assumption), choosing of the four wall axes the one nearest the first camera's
view direction as +x. The origin is the first camera position dropped onto the floor.

Two visits of the same site processed this way share z (up), the floor height and, when the first
camera looks the same way, the heading: their meshes line up for ``compare`` and plans up to a
shift along the floor, which ICP then removes.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def down_hint(world_from_cam: np.ndarray) -> np.ndarray:
    """Unit 'down' vector in world coordinates: mean of the cameras' +y axes."""
    T = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    d = T[:, :3, 1].mean(axis=0)
    n = np.linalg.norm(d)
    if n < 1e-6:
        raise ValueError("camera y axes cancel out; no down direction")
    return d / n


def _fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2]
    return n, float(-n @ c)


def fit_site_frame(points: np.ndarray, normals: np.ndarray | None, world_from_cam: np.ndarray,
                   voxel: float = 0.05, max_tilt_deg: float = 35.0, seed: int = 0) -> tuple[np.ndarray, dict]:
    """Return ``site_from_world`` (4x4) and what was found (floor normal, inliers, heading).

    ``points``/``normals`` (N, 3): a fused point cloud or mesh vertices in the world frame.
    Raises ValueError when no floor-like plane is found.
    """
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    T = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    down = down_hint(T)
    cams = T[:, :3, 3]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if normals is not None and len(normals) == len(pts):
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    pcd = pcd.voxel_down_sample(voxel)
    if not pcd.has_normals():
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    P = np.asarray(pcd.points)
    N = np.asarray(pcd.normals)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    horiz = np.abs(N @ down) > cos_tilt
    if horiz.sum() < 50:
        raise ValueError(f"only {int(horiz.sum())} points with a near-vertical normal: no floor to fit")
    cand = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[horiz]))
    o3d.utility.random.seed(seed)
    planes = []
    rest = cand
    thr = max(1.5 * voxel, 0.03)
    for _ in range(6):
        if len(rest.points) < 50:
            break
        model, inl = rest.segment_plane(distance_threshold=thr, ransac_n=3, num_iterations=500)
        if len(inl) < 50:
            break
        sel = np.asarray(rest.points)[inl]
        n, d = _fit_plane(sel)
        if abs(n @ down) > cos_tilt:
            if n @ down > 0:  # orient the normal up (against down)
                n, d = -n, -d
            height_along_down = float(sel.mean(axis=0) @ down)
            planes.append({"normal": n, "d": d, "inliers": len(inl), "depth": height_along_down,
                           "centroid": sel.mean(axis=0)})
        rest = rest.select_by_index(inl, invert=True)
    cam_depth = float(np.median(cams @ down))
    planes = [p for p in planes if p["depth"] > cam_depth + 0.05]  # below the cameras
    if not planes:
        raise ValueError("no horizontal plane below the cameras: no floor to fit")
    big = max(p["inliers"] for p in planes)
    floor = max((p for p in planes if p["inliers"] >= 0.25 * big), key=lambda p: p["depth"])
    up = floor["normal"]
    # heading: dominant wall direction among near-horizontal normals
    e1 = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 0.1:
        e1 = np.cross(up, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    wall = np.abs(N @ up) < 0.2
    fwd = T[0, :3, 2] - (T[0, :3, 2] @ up) * up
    fwd_angle = float(np.arctan2(fwd @ e2, fwd @ e1)) if np.linalg.norm(fwd) > 1e-3 else 0.0
    heading_source = "first camera"
    theta0 = fwd_angle
    if wall.sum() >= 100:
        ang = np.arctan2(N[wall] @ e2, N[wall] @ e1)
        c, s = np.cos(4 * ang).mean(), np.sin(4 * ang).mean()
        if np.hypot(c, s) > 0.2:  # walls agree on a direction
            base = np.arctan2(s, c) / 4.0
            ks = base + np.arange(4) * np.pi / 2
            diff = np.abs(np.angle(np.exp(1j * (ks - fwd_angle))))
            theta0 = float(ks[np.argmin(diff)])
            heading_source = "walls"
    x_axis = np.cos(theta0) * e1 + np.sin(theta0) * e2
    y_axis = np.cross(up, x_axis)
    R = np.stack([x_axis, y_axis, up])  # rows: site axes in world coordinates
    c0 = cams[0]
    origin = c0 - ((c0 @ up) + floor["d"]) * up  # first camera dropped onto the floor plane
    site_from_world = np.eye(4)
    site_from_world[:3, :3] = R
    site_from_world[:3, 3] = -R @ origin
    info = {
        "floor_normal_world": up.tolist(),
        "floor_inliers": int(floor["inliers"]),
        "planes_considered": len(planes),
        "camera_height_m": float(c0 @ up + floor["d"]),
        "heading_from": heading_source,
        "tilt_from_down_hint_deg": float(np.degrees(np.arccos(np.clip(-up @ down, -1, 1)))),
    }
    log.info("site frame: floor with %d inliers, camera %.2f m above it, heading from %s",
             info["floor_inliers"], info["camera_height_m"], heading_source)
    return site_from_world, info
