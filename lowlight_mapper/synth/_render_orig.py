"""Ray-cast rendering of the site: colour through the low-light camera model, RealSense-like depth.

One primary ray per pixel (Open3D ``RaycastingScene``, Embree) gives the hit triangle and the
distance. Colour: albedo from the procedural texture atlas (mip-mapped, bilinear), Lambertian
shading by the work lamps (inverse-square, spot cones, smooth range cut-off, optional 100 Hz
flicker) plus weak ambient, a slight optical blur, then the sensor of :mod:`.darken` (shot and
read noise in electrons, sRGB response, 8 bits). Ray directions are ``R @ (x, y, 1)`` so the ray
parameter at the hit is the camera z (metric depth) directly.

Depth follows the Intel RealSense D400 error model (Grunnet-Jepsen et al., "Projectors for Intel
RealSense depth cameras D4xx", and Intel's "Tuning depth cameras for best performance", 2018):
RMS error ``z^2 * subpixel / (focal_px * baseline_m)``, with the D435 baseline 50 mm, a depth
focal length of ~383 px at 640x480 and 0.08 px sub-pixel RMS: 4.2 mm/m^2, i.e. ~1.7 cm at 2 m.
The error is mostly correlated over the stereo matching window, so it is drawn at 1/8
resolution and smoothly upsampled, plus a small white part. Depth is missing beyond
``max_depth_m`` (6 m: the D435's quality range), nearer than ``min_depth_m`` (0.28 m, D435
min-Z at 640x480), at grazing angles (> 78 deg between ray and normal), at depth edges
(occlusion bands of the left-imager-referenced stereo) and at random (0.5 % dropout).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..geometry import Intrinsics
from .darken import DarkenParams, encode, sensor
from .site import Site
from .textures import TextureAtlas

log = logging.getLogger(__name__)


def d435_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """RealSense D435 colour camera defaults (640x480: fx = fy = 615, principal point near the centre)."""
    s = width / 640.0
    return Intrinsics(width, height, 615.0 * s, 615.0 * s, (width - 1) / 2.0 + 1.3 * s, (height - 1) / 2.0 - 0.8 * s)


@dataclass(frozen=True)
class DepthNoise:
    """RealSense D435-like depth errors (see the module docstring for the sources)."""

    enabled: bool = True
    subpixel_px: float = 0.08  # disparity sub-pixel RMS
    baseline_m: float = 0.050  # D435 stereo baseline
    focal_px: float = 383.0  # depth imager focal length at 640x480
    correlated_fraction: float = 0.8  # share of the variance correlated over ~8 px windows
    min_depth_m: float = 0.28
    max_depth_m: float = 6.0
    grazing_deg: float = 78.0  # missing when the ray meets the surface flatter than this
    edge_rel: float = 0.04  # missing where depth jumps by more than this fraction between neighbours
    dropout: float = 0.005  # random missing pixels

    @property
    def k_per_m(self) -> float:
        """RMS error per metre squared of depth."""
        return self.subpixel_px / (self.focal_px * self.baseline_m)


@dataclass(frozen=True)
class CameraModel:
    """How scene radiance becomes an 8-bit colour image."""

    exposure: float = 1.0  # scale from scene radiance to sensor signal (1 = full well)
    sensor: DarkenParams = field(default_factory=lambda: DarkenParams(poisson=False, vignetting=0.6))
    blur_sigma_px: float = 0.6  # optical blur (lens + demosaicing)
    sky: float = 0.0015  # radiance of what is seen through the openings (night outside)


class Renderer:
    """Renders colour and depth of a :class:`~.site.Site` from ``world_from_cam`` poses."""

    def __init__(self, site: Site, intrinsics: Intrinsics | None = None, camera: CameraModel | None = None,
                 depth_noise: DepthNoise | None = None, atlas: TextureAtlas | None = None, shadows: bool = True,
                 shadow_size: int = 512):
        import open3d as o3d

        self.site = site
        self.K = intrinsics or d435_intrinsics()
        self.camera = camera or CameraModel()
        self.depth_noise = depth_noise or DepthNoise()
        self.atlas = atlas or TextureAtlas.build(site.config.seed, size=site.config.texture_size)
        self.atlas.atlas_f32  # unpack once
        keep = site.valid_triangles()
        self._tri_index = np.flatnonzero(keep)  # scene primitive id -> site triangle id
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(site.vertices.astype(np.float32)),
                            o3d.core.Tensor(site.triangles[keep].astype(np.uint32)))
        self.scene = scene
        tri = self._tri_index
        nrm = site.triangle_normals()[tri]
        # one (12, T) per-triangle table, gathered once per frame: normal, u basis + offset, v basis + offset, material
        self._table = np.concatenate([nrm.T, site.tri_u[tri].T, site.tri_uv0[tri, :1].T, site.tri_v[tri].T,
                                      site.tri_uv0[tri, 1:].T, site.tri_material[tri][None].astype(np.float64)],
                                     axis=0).astype(np.float32)
        k = self.K
        u, v = np.meshgrid(np.arange(k.width, dtype=np.float32), np.arange(k.height, dtype=np.float32))
        self._dirs_cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], 0).reshape(3, -1)
        self._dir_norm = np.sqrt((self._dirs_cam**2).sum(0)).astype(np.float32)
        from .darken import falloff_map

        self._falloff = falloff_map(k.height, k.width, self.camera.sensor, k.fx).reshape(-1)
        self._lamps = site.lamps
        self.shadow_size = int(shadow_size)
        self._shadow = [self._shadow_cube(lp.position) for lp in site.lamps] if shadows else None

    def _shadow_cube(self, position) -> np.ndarray:
        """(6 * S * S,) float32 distance from the lamp to the first surface, per cube-map texel.

        Faces in order +x -x +y -y +z -z; on the face of major axis a the texel coordinates are the
        other two components (b, c) = (y, z) for x, (x, z) for y, (x, y) for z, divided by |major|.
        """
        import open3d as o3d

        S = self.shadow_size
        g = (np.arange(S, dtype=np.float32) + 0.5) / S * 2 - 1
        vv, uu = np.meshgrid(g, g, indexing="ij")
        one = np.ones_like(uu)
        dirs = []
        for a in range(3):
            for sgn in (1.0, -1.0):
                d = np.zeros((S, S, 3), np.float32)
                b, c = {0: (1, 2), 1: (0, 2), 2: (0, 1)}[a]
                d[..., a], d[..., b], d[..., c] = sgn * one, uu, vv
                dirs.append(d.reshape(-1, 3))
        d = np.concatenate(dirs)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.concatenate([np.broadcast_to(np.asarray(position, np.float32), d.shape), d], axis=1)
        t = self.scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)))["t_hit"].numpy()
        return np.where(np.isfinite(t), t, np.float32(1e4)).astype(np.float32)

    def _unshadowed(self, k: int, Lx, Ly, Lz, dist) -> np.ndarray:
        """(P,) bool: the point at offset (Lx, Ly, Lz) = lamp - p sees lamp ``k``."""
        S = self.shadow_size
        ax, ay, az = np.abs(Lx), np.abs(Ly), np.abs(Lz)
        isx = (ax >= ay) & (ax >= az)
        isy = ~isx & (ay >= az)
        isz = ~isx & ~isy
        major = np.where(isx, ax, np.where(isy, ay, az))
        # direction from the lamp to the point is -L
        b = -np.where(isx, Ly, Lx)
        c = -np.where(isz, Ly, Lz)
        neg = np.where(isx, Lx > 0, np.where(isy, Ly > 0, Lz > 0))
        face = np.where(isx, 0, np.where(isy, 2, 4)) + neg
        inv = np.float32(0.5 * S) / np.maximum(major, np.float32(1e-6))
        iu = np.clip(((b * inv) + np.float32(0.5 * S)).astype(np.int64), 0, S - 1)
        iv = np.clip(((c * inv) + np.float32(0.5 * S)).astype(np.int64), 0, S - 1)
        occ = np.take(self._shadow[k], (face * S + iv) * S + iu)
        return dist <= occ * np.float32(1.02) + np.float32(0.04)

    # ------------------------------------------------------------------------------------------
    def cast(self, world_from_cam: np.ndarray):
        """Primary rays: (t_hit (P,) float32 = camera z or inf, primitive id (P,) int64, dirs_world (3, P))."""
        import open3d as o3d

        R = world_from_cam[:3, :3].astype(np.float32)
        o = world_from_cam[:3, 3].astype(np.float32)
        d = R @ self._dirs_cam  # (3, P)
        rays = np.empty((d.shape[1], 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d.T
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        pid = ans["primitive_ids"].numpy()
        return t, pid, d

    def depth_clean(self, world_from_cam: np.ndarray) -> np.ndarray:
        """(H, W) float32 exact metric depth (camera z), 0 where nothing is hit."""
        t, _, _ = self.cast(world_from_cam)
        z = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
        return z.reshape(self.K.height, self.K.width)

    def hit_parts(self, world_from_cam: np.ndarray) -> np.ndarray:
        """(H, W) int index into ``site.part_names`` of the surface each pixel sees (-1 = nothing)."""
        t, pid, _ = self.cast(world_from_cam)
        hit = np.isfinite(t)
        part = np.full(t.shape, -1, np.int64)
        part[hit] = self.site.tri_part[self._tri_index[pid[hit].astype(np.int64)]]
        return part.reshape(self.K.height, self.K.width)

    def radiance(self, world_from_cam: np.ndarray, time_s: float = 0.0):
        """Linear scene radiance (P, 3), exact depth (P,) (0 = no hit), hit mask (P,), cos of incidence (P,)."""
        t, pid, d = self.cast(world_from_cam)
        hit = np.isfinite(t)
        z = np.where(hit, t, np.float32(0.0))
        pid = np.where(hit, pid, 0).astype(np.int64)
        G = np.take(self._table, pid, axis=1)  # (12, P)
        nx, ny, nz = G[0], G[1], G[2]
        dx, dy, dz = d[0], d[1], d[2]
        o = world_from_cam[:3, 3].astype(np.float32)
        px, py, pz = o[0] + dx * z, o[1] + dy * z, o[2] + dz * z
        dn = dx * nx + dy * ny + dz * nz
        sgn = np.where(dn > 0, np.float32(-1.0), np.float32(1.0))  # two-sided: normal towards the camera
        nx, ny, nz = nx * sgn, ny * sgn, nz * sgn
        cos_view = np.abs(dn) / self._dir_norm
        cos_view[~hit] = 0.0
        um = px * G[3] + py * G[4] + pz * G[5] + G[6]
        vm = px * G[7] + py * G[8] + pz * G[9] + G[10]
        foot = z * self._dir_norm * np.float32(1.0 / self.K.fx) / np.maximum(cos_view, np.float32(0.25))
        albedo = self.atlas.sample(G[11].astype(np.int64), um, vm, foot)  # (P, 3)
        E = np.full((3, z.size), self.site.config.ambient, np.float32)
        fl = self.site.config.flicker
        for k, lamp in enumerate(self._lamps):
            lx, ly, lz = (np.float32(c) for c in lamp.position)
            Lx, Ly, Lz = lx - px, ly - py, lz - pz
            d2 = Lx * Lx + Ly * Ly + Lz * Lz
            facing = nx * Lx + ny * Ly + nz * Lz
            # only points facing the lamp, inside its range (and cone) get light: work on those
            m = (facing > 0) & (d2 < np.float32(lamp.range_m**2)) & hit
            if lamp.cos_outer > -1:
                ax, ay, az = (np.float32(c) for c in lamp.direction)
                cone = -(Lx * ax + Ly * ay + Lz * az)
                m &= cone * cone > np.float32(lamp.cos_outer**2) * d2
                m &= cone > 0 if lamp.cos_outer >= 0 else True
            idx = np.flatnonzero(m)
            if idx.size == 0:
                continue
            lxs, lys, lzs, d2s = Lx[idx], Ly[idx], Lz[idx], d2[idx]
            inv = 1.0 / np.sqrt(d2s)
            w = facing[idx] * inv
            if lamp.cos_outer > -1:
                cs = cone[idx] * inv
                sp = np.clip((cs - np.float32(lamp.cos_outer)) * np.float32(1.0 / (lamp.cos_inner - lamp.cos_outer)),
                             0.0, 1.0)
                w *= sp * sp
            win = np.clip(1.0 - (d2s * np.float32(1.0 / lamp.range_m**2)) ** 2, 0.0, 1.0)
            w *= win * win / d2s
            if self._shadow is not None:
                w *= self._unshadowed(k, lxs, lys, lzs, d2s * inv)
            g = 1.0 + fl * np.sin(2 * np.pi * 100.0 * time_s + lamp.flicker_phase) if fl else 1.0
            for c in range(3):
                E[c, idx] += w * np.float32(lamp.intensity[c] * g)
        rad = albedo * (E.T * np.float32(1 / np.pi))
        rad[~hit] = self.camera.sky
        return rad, z, hit, cos_view

    def render(self, world_from_cam: np.ndarray, time_s: float = 0.0, rng: np.random.Generator | None = None,
               index: int = 0) -> dict:
        """Render one frame.

        Returns a dict: ``color_u8`` (H, W, 3) RGB, ``depth_m`` (H, W) float32 with sensor errors
        (0 = missing), ``depth_true_m`` exact depth (0 = no hit), ``linear`` (H, W, 3) float32
        noise-free sensor signal (exposure applied), all registered to ``self.K``.
        """
        import cv2

        rng = rng or np.random.default_rng([self.site.config.seed, 11, index])
        k = self.K
        rad, z, hit, cosi = self.radiance(world_from_cam, time_s)
        cam = self.camera
        sig = rad * (np.float32(cam.exposure) * self._falloff[:, None])
        sig = sig.reshape(k.height, k.width, 3)
        if cam.blur_sigma_px > 0:
            sig = cv2.GaussianBlur(sig, (0, 0), cam.blur_sigma_px)
        noisy = sensor(sig, rng, cam.sensor)
        color = encode(noisy, cam.sensor)
        z = z.reshape(k.height, k.width)
        depth = self.noisy_depth(z, cosi.reshape(k.height, k.width), rng)
        return {"color_u8": color, "depth_m": depth, "depth_true_m": z, "linear": sig}

    def noisy_depth(self, z: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply the D435-like error model to exact depth ``z`` (H, W); 0 stays 0."""
        import cv2

        dn = self.depth_noise
        if not dn.enabled:
            return z.astype(np.float32)
        h, w = z.shape
        sigma = np.float32(dn.k_per_m) * z * z
        lo = rng.standard_normal((max(h // 8, 1), max(w // 8, 1))).astype(np.float32)
        corr = cv2.resize(lo, (w, h), interpolation=cv2.INTER_CUBIC)
        corr *= np.float32(1.0) / max(float(corr.std()), 1e-6)  # unit variance after interpolation
        white = rng.standard_normal((h, w), dtype=np.float32)
        a, b = np.sqrt(dn.correlated_fraction), np.sqrt(1 - dn.correlated_fraction)
        out = z + sigma * (np.float32(a) * corr + np.float32(b) * white)
        bad = (z < dn.min_depth_m) | (z > dn.max_depth_m) | (cos_incidence < np.cos(np.radians(dn.grazing_deg)))
        # depth edges: compare with left and upper neighbours
        jump = np.zeros_like(bad)
        rel = np.float32(dn.edge_rel)
        dz_x = np.abs(np.diff(z, axis=1)) > rel * np.minimum(z[:, 1:], z[:, :-1]) + 1e-6
        dz_y = np.abs(np.diff(z, axis=0)) > rel * np.minimum(z[1:], z[:-1]) + 1e-6
        jump[:, 1:] |= dz_x
        jump[:, :-1] |= dz_x
        jump[1:] |= dz_y
        bad |= jump
        if dn.dropout > 0:
            bad |= rng.random((h, w), dtype=np.float32) < dn.dropout
        out[bad] = 0.0
        return out.astype(np.float32)
