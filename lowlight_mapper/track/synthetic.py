"""A small ray-cast textured room with known poses and depth, for tracker tests and benchmarks.

The room is a box with a few blocks inside; every surface carries smooth value noise (random grey
levels on a 3-D lattice of two scales, interpolated with smoothstep weights: blobs and saddles
that Shi-Tomasi finds, free of aliasing). Images are rendered at twice the resolution and averaged down (anti-aliasing), depth
is the z-depth of the ray hit (metres). Nothing here is used by the pipeline on real data.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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


def _value_noise(x: np.ndarray, salt: int) -> np.ndarray:
    """Trilinear value noise with smoothstep weights: random lattice values, continuous in between."""
    i0 = np.floor(x)
    f = x - i0
    f = f * f * (3.0 - 2.0 * f)
    out = np.zeros(len(x))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += w * _hash3(i0 + np.array([dx, dy, dz]), salt)
    return out


class TexturedRoom:
    """Ray-cast room ``size`` metres (x, y, z) centred at the origin, y pointing down like OpenCV."""

    def __init__(self, size=(4.0, 2.6, 4.0), blocks: int = 6, seed: int = 0):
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
            if np.hypot(c[0], c[2]) < 1.0:  # keep the middle free for the camera
                c[0] = np.clip(c[0] + 1.1 * np.sign(c[0] or 1.0), -sx / 2 + 0.1, sx / 2 - 1.0)
            b.translate(c)
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(b))
        self.seed = seed

    def texture(self, p: np.ndarray) -> np.ndarray:
        """Grey in [0, 1] at world points (N, 3): smooth value noise at two scales (no aliasing)."""
        return 0.1 + 0.6 * _value_noise(p / 0.15, self.seed) + 0.3 * _value_noise(p / 0.05, self.seed + 1)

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


def render_sequence(n: int = 40, width: int = 320, height: int = 240, step_m: float = 0.01,
                    yaw_deg_per_frame: float = 0.4, seed: int = 0, room: TexturedRoom | None = None,
                    supersample: int = 2):
    """(intrinsics, list of RenderedFrame) along :func:`orbit_trajectory`."""
    intr = default_intrinsics(width, height)
    room = room or TexturedRoom(seed=seed)
    poses = orbit_trajectory(n, step_m, yaw_deg_per_frame, seed)
    return intr, [room.render(intr, p, supersample) for p in poses]


def as_sequence(intr: Intrinsics, frames: list[RenderedFrame], rate_hz: float = 30.0, with_depth: bool = True):
    """Rendered frames as an in-memory :class:`~lowlight_mapper.io.base.Sequence` (with ground truth)."""
    from ..geometry import Trajectory
    from ..io.base import Frame, Sequence

    class _Rendered(Sequence):
        format = "rendered"
        sensor = "rgbd" if with_depth else "mono"

        def _load(self, index: int) -> Frame:
            f = frames[index]
            return Frame(index, float(self.timestamps[index]), intr, grey_u8=f.grey_u8,
                         depth_m=f.depth_m if with_depth else None, world_from_cam_gt=f.world_from_cam)

    ts = np.arange(len(frames)) / rate_hz
    seq = _Rendered(Path("rendered"), intr, ts, ("grey", "depth") if with_depth else ("grey",))
    seq.groundtruth = Trajectory(ts, np.stack([f.world_from_cam for f in frames]))
    return seq
