"""A small ray-cast textured room with known poses and depth, for tracker tests and benchmarks.

The room is a box with a few blocks inside; every surface carries a block texture (random grey
levels on a 3-D lattice of two scales, so each wall shows a checker of random squares with sharp
corners). Images are rendered at twice the resolution and averaged down (anti-aliasing), depth
is the z-depth of the ray hit (metres). Nothing here is used by the pipeline on real data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Intrinsics, make_pose


@dataclass
class RenderedFrame:
    grey_u8: np.ndarray
    depth_m: np.ndarray
    world_from_cam: np.ndarray


def _hash3(ijk: np.ndarray, salt: int) -> np.ndarray:
    a = ijk.astype(np.int64)
    h = (a[..., 0] * 73856093) ^ (a[..., 1] * 19349663) ^ (a[..., 2] * 83492791) ^ (salt * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFF).astype(np.float64) / 255.0


class TexturedRoom:
    """Ray-cast room ``size`` metres (x, y, z) centred at the origin, y pointing down like OpenCV."""

    def __init__(self, size=(6.0, 3.0, 6.0), blocks: int = 6, seed: int = 0):
        import open3d as o3d

        rng = np.random.default_rng(seed)
        self.scene = o3d.t.geometry.RaycastingScene()
        sx, sy, sz = size
        room = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
        room.translate((-sx / 2, -sy / 2, -sz / 2))
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(room))
        for _ in range(blocks):
            w, h, d = rng.uniform(0.3, 0.9, 3)
            b = o3d.geometry.TriangleMesh.create_box(w, h, d)
            c = np.array([rng.uniform(-sx / 2 + 0.6, sx / 2 - 1.2), sy / 2 - h, rng.uniform(-sz / 2 + 0.6, sz / 2 - 1.2)])
            if np.hypot(c[0], c[2]) < 1.5:  # keep the middle free for the camera
                c[0] += 1.6 * np.sign(c[0] or 1.0)
            b.translate(c)
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(b))
        self.seed = seed

    def texture(self, p: np.ndarray) -> np.ndarray:
        coarse = _hash3(np.floor(p / 0.25), self.seed)
        fine = _hash3(np.floor(p / 0.08), self.seed + 1)
        return 0.15 + 0.55 * coarse + 0.3 * fine

    def render(self, intr: Intrinsics, world_from_cam: np.ndarray, supersample: int = 2,
               brightness: float = 1.0) -> RenderedFrame:
        import cv2
        import open3d as o3d

        s = supersample
        W, H = intr.width * s, intr.height * s
        u, v = np.meshgrid((np.arange(W) + 0.5) / s - 0.5, (np.arange(H) + 0.5) / s - 0.5)
        dirs_c = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
        R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
        dirs_w = dirs_c.reshape(-1, 3) @ R.T
        rays = np.concatenate([np.broadcast_to(t, dirs_w.shape), dirs_w], axis=1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        th = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(th)
        th_safe = np.where(hit, th, 0.0)
        p = rays[:, :3] + dirs_w * th_safe[:, None]
        # nudge the hit point inside the surface so the lattice cell is stable on the face
        n = ans["primitive_normals"].numpy().astype(np.float64)
        val = np.where(hit, self.texture(p - 1e-4 * n), 0.0)
        # mild shading by incidence, so the geometry shows
        cosang = np.abs(np.sum(n * dirs_w, axis=1)) / np.linalg.norm(dirs_w, axis=1)
        val = val * (0.6 + 0.4 * cosang) * brightness
        img = val.reshape(H, W)
        depth = th_safe.reshape(H, W)  # t along a ray with z = 1 in the camera frame is z-depth
        grey = cv2.resize(img, (intr.width, intr.height), interpolation=cv2.INTER_AREA)
        grey_u8 = np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)
        depth_m = depth[s // 2::s, s // 2::s].astype(np.float32)
        return RenderedFrame(grey_u8, depth_m, world_from_cam)


def orbit_trajectory(n: int, step_m: float = 0.01, yaw_deg_per_frame: float = 0.4, seed: int = 0) -> np.ndarray:
    """A smooth hand-held-like path near the room centre: (n, 4, 4) world_from_cam."""
    from ..geometry import so3_exp

    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 3)
    out = []
    for i in range(n):
        s = i * step_m
        pos = np.array([0.8 * np.sin(s / 0.8 + ph[0]) - 0.8 * np.sin(ph[0]), 0.1 * np.sin(s / 0.3 + ph[1]),
                        0.5 * np.sin(s / 1.1 + ph[2]) - 0.5 * np.sin(ph[2])])
        yaw = np.radians(yaw_deg_per_frame * i)
        pitch = np.radians(5.0 * np.sin(i / 25.0))
        R = so3_exp([0, yaw, 0]) @ so3_exp([pitch, 0, 0])
        out.append(make_pose(R, pos))
    return np.stack(out)


def default_intrinsics(width: int = 320, height: int = 240) -> Intrinsics:
    f = 0.8 * width
    return Intrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)
