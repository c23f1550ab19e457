"""A small analytic RGB-D scene with a known surface, for tests, benchmarks and demos.

A room (a box seen from inside) with a few boxes in it, ray-cast with Open3D's
``RaycastingScene`` from known poses: exact depth, colour from a position-dependent pattern and
the true mesh. ``moved_wall_m`` shifts one wall (+x) outwards, to make the "second visit" of a
progress-monitoring pair. This is not the synthetic site generator (``lowlight_mapper.synth``);
it is the minimum needed to check fusion and mesh metrics against a known surface.
"""

from __future__ import annotations

import numpy as np

from ..geometry import Intrinsics
from ..io.base import Frame, Sequence


def room_mesh(size=(4.0, 3.0, 2.5), moved_wall_m: float = 0.0):
    """Legacy Open3D mesh of the room (floor z = 0, z up) with two boxes and a pillar."""
    import open3d as o3d

    sx, sy, sz = size
    parts = []
    t = 0.1  # wall thickness (walls are thin boxes so every face is a proper surface)
    walls = [  # (extent, min corner)
        ((sx + 2 * t, sy + 2 * t, t), (-t, -t, -t)),  # floor
        ((sx + 2 * t, sy + 2 * t, t), (-t, -t, sz)),  # ceiling
        ((t, sy + 2 * t, sz), (-t, -t, 0.0)),  # wall x = 0
        ((t, sy + 2 * t, sz), (sx + moved_wall_m, -t, 0.0)),  # wall x = sx (+ moved)
        ((sx + 2 * t + moved_wall_m, t, sz), (-t, -t, 0.0)),  # wall y = 0
        ((sx + 2 * t + moved_wall_m, t, sz), (-t, sy, 0.0)),  # wall y = sy
        ((0.6, 0.6, 0.6), (0.7, 0.6, 0.0)),  # crate
        ((0.8, 0.4, 1.0), (2.6, 2.2, 0.0)),  # cabinet
        ((0.3, 0.3, sz), (2.0, 1.0, 0.0)),  # pillar
    ]
    for (ex, ey, ez), (x0, y0, z0) in walls:
        b = o3d.geometry.TriangleMesh.create_box(ex, ey, ez)
        b.translate((x0, y0, z0))
        parts.append(b)
    m = parts[0]
    for p in parts[1:]:
        m += p
    m.compute_vertex_normals()
    return m


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_cam`` (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def orbit_poses(n: int, size=(4.0, 3.0, 2.5), height: float = 1.3, radius: float = 0.5) -> np.ndarray:
    """``n`` poses on a small circle in the room, looking outwards and a little down, turning twice."""
    sx, sy, _ = size
    c = np.array([sx / 2, sy / 2, height])
    poses = []
    for k in range(n):
        a = 4 * np.pi * k / max(n, 1)
        eye = c + radius * np.array([np.cos(a), np.sin(a), 0.0])
        look = eye + np.array([np.cos(a + 0.3), np.sin(a + 0.3), -0.35 - 0.25 * np.sin(3 * a)])
        poses.append(look_at(eye, look))
    return np.stack(poses)


def render_rgbd(mesh, world_from_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast exact depth (metres along the optical axis, 0 = no hit) and a colour pattern."""
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    cam_from_world = np.linalg.inv(world_from_cam)
    rays = scene.create_rays_pinhole(o3c.Tensor(intr.K), o3c.Tensor(cam_from_world), intr.width, intr.height)
    ans = scene.cast_rays(rays)
    r = rays.numpy()
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    pts = r[..., :3] + r[..., 3:] * np.where(hit, t, 0)[..., None]
    pc = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    depth = np.where(hit, pc[..., 2], 0).astype(np.float32)
    # colour: smooth pattern of the world position (so colour is checkable and varies)
    col = 0.5 + 0.5 * np.stack([np.sin(3.0 * pts[..., 0]), np.sin(3.0 * pts[..., 1] + 1.0),
                                np.sin(3.0 * pts[..., 2] + 2.0)], axis=-1)
    color = np.where(hit[..., None], col * 255, 0).astype(np.uint8)
    return depth, color


class ArraySequence(Sequence):
    """An in-memory RGB-D Sequence (frames rendered on demand from a mesh)."""

    format = "analytic"
    sensor = "rgbd"

    def __init__(self, mesh, poses: np.ndarray, intr: Intrinsics, rate_hz: float = 30.0, noise_m: float = 0.0,
                 seed: int = 0):
        super().__init__("<analytic>", intr, np.arange(len(poses)) / rate_hz, ("color", "depth"))
        self.mesh = mesh
        self.poses = np.asarray(poses)
        self.noise_m = noise_m
        self.seed = seed
        self.depth_scale = 1.0

    def _load(self, index: int) -> Frame:
        depth, color = render_rgbd(self.mesh, self.poses[index], self.intrinsics)
        if self.noise_m > 0:
            rng = np.random.default_rng(self.seed + index)
            depth = np.where(depth > 0, depth + rng.normal(0, self.noise_m, depth.shape) * depth ** 2, 0).astype(np.float32)
        return Frame(index, float(self.timestamps[index]), self.intrinsics, color_u8=color, depth_m=depth,
                     world_from_cam_gt=self.poses[index])


def default_intrinsics(scale: float = 1.0) -> Intrinsics:
    """D435-like 640x480 pinhole (fx = fy = 615), scaled."""
    return Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5).scaled(scale) if scale != 1.0 else \
        Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)
