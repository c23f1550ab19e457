"""Rendering of the site: colour through the low-light camera model, RealSense-like depth.

Primary visibility gives each pixel's triangle and its distance: with numba (the default
backend) a compiled z-buffer rasteriser whose depth is the exact intersection of the pixel's ray
with the triangle's plane (:mod:`.kernels`; shading, sensor and depth errors are compiled too,
~25 CPU-ms per 640x480 frame), else one primary ray per pixel with Open3D's ``RaycastingScene``
(Embree) and vectorised numpy (``backend="numpy"``, the reference path, ~140 CPU-ms). Both
give the same images up to the noise realisation (``tests/test_synth_kernels.py``). Colour:
albedo from the procedural texture atlas (mip-mapped, bilinear), Lambertian shading by the work
lamps (inverse-square, spot cones, smooth range cut-off, optional 100 Hz flicker) plus weak
ambient, a slight optical blur, then the sensor of :mod:`.darken` (shot and read noise in
electrons, sRGB response, 8 bits). Ray directions are ``R @ (x, y, 1)`` so the ray parameter at
the hit is the camera z (metric depth) directly.

The lamps are static, so their light is baked once per site into light maps (one rectangle of
``lightmap_texel_m`` texels per planar face, 4 cm by default, irradiance of every lamp on both
sides of the face, shadows from one occlusion ray per lamp at 2 x 2 points per texel: soft
edges of about a texel, like the penumbra of a 20 cm flood-light head). A frame then costs one
primary ray cast, a texture lookup and a light-map lookup per pixel; flicker is a per-frame gain
per lamp applied to the maps (see :meth:`Renderer._bake_lightmap`).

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
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import Intrinsics
from .darken import DarkenParams, _linear_to_u8_lut, encode, sensor
from .site import Site
from .textures import TextureAtlas, bilinear_rows

log = logging.getLogger(__name__)

_BAKE_VERSION = 1  # bump when the bake's arithmetic changes (invalidates cached light maps)
_CACHE_KEEP = 8  # cached light maps kept (newest)


def default_lightmap_cache() -> Path | None:
    """Light-map cache folder: ``$LOWLIGHT_MAPPER_CACHE/lightmaps`` or ``~/.cache/lowlight_mapper/lightmaps``
    (``$XDG_CACHE_HOME`` honoured); None when ``LOWLIGHT_MAPPER_CACHE`` is ``0``, ``off`` or ``none``."""
    import os

    env = os.environ.get("LOWLIGHT_MAPPER_CACHE")
    if env is not None and env.strip().lower() in ("0", "off", "none", "no", "false", ""):
        return None
    root = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lowlight_mapper"
    return root / "lightmaps"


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


def _prepared_atlas(atlas: TextureAtlas | None, seed: int, size: int) -> TextureAtlas:
    """The site's texture atlas (built unless given), unpacked and padded for the per-pixel lookups."""
    atlas = atlas or TextureAtlas.build(seed, size=size)
    atlas.atlas_f32
    atlas.padded
    atlas.padded_u8
    return atlas


def _stream_key(rng: np.random.Generator) -> int:
    """A 64-bit key for the compiled noise streams, drawn from the frame's generator."""
    return int(rng.integers(0, 2**63, dtype=np.int64))


class Renderer:
    """Renders colour and depth of a :class:`~.site.Site` from ``world_from_cam`` poses."""

    def __init__(self, site: Site, intrinsics: Intrinsics | None = None, camera: CameraModel | None = None,
                 depth_noise: DepthNoise | None = None, atlas: TextureAtlas | None = None, shadows: bool = True,
                 shadow_size: int = 512, backend: str = "auto", lightmap_cache: str | Path | None = None):
        """``backend``: ``numba`` (compiled kernels, :mod:`.kernels`), ``numpy`` (the reference path:
        Embree primary rays and vectorised numpy) or ``auto`` (numba when it imports, unless the
        environment variable ``LOWLIGHT_MAPPER_RENDERER`` names one).
        ``lightmap_cache``: a folder where baked light maps are kept, keyed by a hash of everything
        the bake depends on (geometry, lamps, texel size, shadows, bake version); None = always bake
        (see :func:`default_lightmap_cache`)."""
        if backend not in ("auto", "numba", "numpy"):
            raise ValueError(f"backend must be auto, numba or numpy, got {backend!r}")
        from concurrent.futures import ThreadPoolExecutor

        # the texture atlas (FFT noise, mip-maps) is built in a second thread while open3d loads
        # and the light maps bake (Embree and the compiled kernels release the GIL)
        pool = ThreadPoolExecutor(max_workers=1)
        atlas_job = pool.submit(_prepared_atlas, atlas, site.config.seed, site.config.texture_size)
        try:
            self._init(site, intrinsics, camera, depth_noise, shadows, shadow_size, backend, lightmap_cache)
            self.atlas = atlas_job.result()
        finally:
            pool.shutdown(wait=True)
        if self.backend == "numba":
            self._prepare_kernels()

    def _init(self, site, intrinsics, camera, depth_noise, shadows, shadow_size, backend, lightmap_cache) -> None:
        self.site = site
        self.K = intrinsics or d435_intrinsics()
        self.camera = camera or CameraModel()
        self.depth_noise = depth_noise or DepthNoise()
        keep = site.valid_triangles()
        self._tri_index = np.flatnonzero(keep)  # scene primitive id -> site triangle id
        self._scene = None
        self._scene_lock = threading.Lock()
        self.lightmap_cache = Path(lightmap_cache) if lightmap_cache else None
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
        self._foot_scale = self._dir_norm * np.float32(1.0 / k.fx)  # pixel footprint per metre of depth
        from .darken import falloff_map

        self._falloff = falloff_map(k.height, k.width, self.camera.sensor, k.fx).reshape(-1)
        self._lamps = site.lamps
        #: Embree threads per primary ray cast (0 = all); frames are parallel across workers already
        self.nthreads = 0
        self.shadows = bool(shadows)
        self.shadow_size = int(shadow_size)
        #: light-map texel size in metres: 20.48 m / shadow_size (512 -> 4 cm)
        self.lightmap_texel_m = float(np.clip(20.48 / max(self.shadow_size, 1), 0.005, 2.0))
        self.backend = self._pick_backend(backend)
        self._use_kernels = self.backend == "numba"
        self._bake_lightmap()
        self._lm_cache = None

    @property
    def scene(self):
        """Open3D ``RaycastingScene`` of the site (built on first use: the compiled path needs it only to bake)."""
        if self._scene is None:
            with self._scene_lock:
                if self._scene is None:
                    import open3d as o3d

                    scene = o3d.t.geometry.RaycastingScene()
                    scene.add_triangles(o3d.core.Tensor(self.site.vertices.astype(np.float32)),
                                        o3d.core.Tensor(self.site.triangles[self._tri_index].astype(np.uint32)))
                    self._scene = scene
        return self._scene

    @staticmethod
    def _pick_backend(backend: str) -> str:
        if backend == "auto":
            import os

            backend = os.environ.get("LOWLIGHT_MAPPER_RENDERER", "auto").strip().lower() or "auto"
            if backend not in ("auto", "numba", "numpy"):
                raise ValueError(f"LOWLIGHT_MAPPER_RENDERER must be auto, numba or numpy, got {backend!r}")
        if backend == "numpy":
            return "numpy"
        try:
            from . import kernels  # noqa: F401
        except ImportError as e:
            if backend == "numba":
                raise
            log.warning("numba not available (%s): rendering with the slower numpy path", e)
            return "numpy"
        return "numba"

    def _prepare_kernels(self) -> None:
        """Arrays in the layout of :mod:`.kernels` (row-major per triangle / per pixel)."""
        k = self.K
        site = self.site
        self._V = np.ascontiguousarray(site.vertices[site.triangles[self._tri_index]], np.float64)  # (T, 3, 3)
        self._table_rows = np.ascontiguousarray(self._table.T)  # (T, 19) float32
        self._xn = (np.arange(k.width, dtype=np.float64) - k.cx) / k.fx
        self._yn = (np.arange(k.height, dtype=np.float64) - k.cy) / k.fy
        self._dir_norm_hw = self._dir_norm.reshape(k.height, k.width)
        self._foot_scale_hw = self._foot_scale.reshape(k.height, k.width)
        self._falloff_hw = self._falloff.reshape(k.height, k.width)
        self._ones_hw = np.ones((k.height, k.width), np.float32)
        self._zeros_hw = np.zeros((k.height, k.width), np.float32)
        #: near clipping distance of the rasteriser (m); nothing on the robot's path is nearer
        self.z_near = 0.01

    # ------------------------------------------------------------------------------------------
    # light maps: the lamps are static, so their irradiance (with shadows) is baked once per site
    # ------------------------------------------------------------------------------------------
    def _bake_lightmap(self) -> None:
        """Bake each lamp's irradiance (inverse square, spot cone, range window, shadow) into light maps.

        Triangles sharing a plane and texture basis (the two halves of a quad, a wall face) share
        one rectangular light map over their (u, v) bounding box with texels of
        ``lightmap_texel_m``; texel centres span the box edge to edge, so bilinear lookups never
        read outside it. Every texel stores, per lamp, the irradiance on the front side (towards
        the triangle normal) and on the back side; the shadow term is the mean of four occlusion
        rays towards the lamp from 2 x 2 points inside each lit texel. Per frame the maps are
        combined into RGB with the lamps' flicker gains (one small matrix product) and each pixel
        does a bilinear lookup on the side it sees.
        """
        site, tri = self.site, self._tri_index
        V = site.vertices[site.triangles[tri]]  # (T, 3, 3)
        tu, tv, uv0 = site.tri_u[tri], site.tri_v[tri], site.tri_uv0[tri]
        nrm = site.triangle_normals()[tri]
        uv = np.stack([np.einsum("tkj,tj->tk", V, tu) + uv0[:, :1], np.einsum("tkj,tj->tk", V, tv) + uv0[:, 1:]], -1)
        # group triangles by plane and texture basis
        off = np.einsum("tj,tj->t", nrm, V[:, 0])
        key = np.round(np.concatenate([nrm, off[:, None], tu, tv, uv0], 1) * 1e4).astype(np.int64)
        grp = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)
        G = int(grp.max()) + 1 if grp.size else 0
        umin = np.full(G, np.inf)
        vmin = np.full(G, np.inf)
        umax = np.full(G, -np.inf)
        vmax = np.full(G, -np.inf)
        np.minimum.at(umin, grp, uv[..., 0].min(1))
        np.minimum.at(vmin, grp, uv[..., 1].min(1))
        np.maximum.at(umax, grp, uv[..., 0].max(1))
        np.maximum.at(vmax, grp, uv[..., 1].max(1))
        h = self.lightmap_texel_m
        nu = np.clip(np.ceil((umax - umin) / h).astype(np.int64) + 1, 2, 4096)
        nv = np.clip(np.ceil((vmax - vmin) / h).astype(np.int64) + 1, 2, 4096)
        hu = np.maximum(umax - umin, 1e-9) / (nu - 1)
        hv = np.maximum(vmax - vmin, 1e-9) / (nv - 1)
        size = nu * nv
        base = np.concatenate([[0], np.cumsum(size)[:-1]]).astype(np.int64)
        N = int(size.sum())
        # affine map (u, v) -> world point of each group, from its first triangle
        first = np.zeros(G, np.int64)
        first[grp[::-1]] = np.arange(len(grp))[::-1]
        P0 = V[first, 0]
        E = np.stack([V[first, 1] - P0, V[first, 2] - P0], -1)  # (G, 3, 2)
        D = np.stack([uv[first, 1] - uv[first, 0], uv[first, 2] - uv[first, 0]], -1)  # (G, 2, 2): columns du, dv
        A = E @ np.linalg.pinv(D)  # (G, 3, 2): d p / d (u, v)
        # texel centres
        g_of = np.repeat(np.arange(G), size)
        k = np.arange(N) - base[g_of]
        iu, iv = k % nu[g_of], k // nu[g_of]
        du = umin[g_of] + iu * hu[g_of] - uv[first, 0, 0][g_of]
        dv = vmin[g_of] + iv * hv[g_of] - uv[first, 0, 1][g_of]
        P = P0[g_of] + A[g_of, :, 0] * du[:, None] + A[g_of, :, 1] * dv[:, None]  # (N, 3)
        n = nrm[first][g_of]
        L = len(self._lamps)
        key = self._bake_key(P, n, N)
        maps = self._cached_maps(key, (2, N, max(L, 1)))
        if maps is None:
            maps = self._bake_maps(P, n, A, g_of, hu, hv, N)
            self._store_maps(key, maps)
        self._lm_maps = maps.reshape(2 * N, -1)
        self._lm_n = N
        self._lm_intensity = np.asarray([lp.intensity for lp in self._lamps], np.float32).reshape(-1, 3)
        # per-triangle lookup: base offset, row length, (u, v) origin and inverse texel size, max index
        gt = grp
        self._lm_base = base[gt].astype(np.int64)
        self._lm_tab = np.stack([umin[gt], vmin[gt], 1.0 / hu[gt], 1.0 / hv[gt], nu[gt] - 1.0001, nv[gt] - 1.0001,
                                 nu[gt].astype(np.float64)], 0).astype(np.float32)
        self._table = np.concatenate([self._table, self._lm_tab], 0)
        log.debug("light maps: %d groups, %d texels of %.3f m, %d lamps", G, N, h, L)

    def _bake_key(self, P: np.ndarray, n: np.ndarray, N: int) -> str:
        """Hash of everything the baked maps depend on: texel points and normals, geometry, lamps, settings."""
        import hashlib

        hsh = hashlib.sha256(f"lightmap-v{_BAKE_VERSION} shadows={self.shadows} N={N}".encode())
        for a in (P, n, self.site.vertices, self.site.triangles[self._tri_index]):
            hsh.update(np.ascontiguousarray(a).tobytes())
        for lp in self._lamps:
            hsh.update(repr((tuple(np.asarray(lp.position, float)), tuple(np.asarray(lp.direction, float)),
                             float(lp.cos_inner), float(lp.cos_outer), float(lp.range_m))).encode())
        return hsh.hexdigest()[:32]

    def _cached_maps(self, key: str, shape: tuple) -> np.ndarray | None:
        if self.lightmap_cache is None:
            return None
        f = self.lightmap_cache / f"{key}.npy"
        try:
            maps = np.load(f, allow_pickle=False)
        except (OSError, ValueError):
            return None
        if maps.shape != shape or maps.dtype != np.float32:
            return None
        log.debug("light maps from the cache %s", f)
        return maps

    def _store_maps(self, key: str, maps: np.ndarray) -> None:
        if self.lightmap_cache is None:
            return
        import os

        try:
            self.lightmap_cache.mkdir(parents=True, exist_ok=True)
            f = self.lightmap_cache / f"{key}.npy"
            tmp = f.with_name(f".{key}.{os.getpid()}.{threading.get_ident()}.npy")
            np.save(tmp, maps, allow_pickle=False)
            os.replace(tmp, f)
            # keep the newest few (each is ~25 MB at the default 4 cm texels)
            old = sorted(self.lightmap_cache.glob("*.npy"), key=lambda p: p.stat().st_mtime)[:-_CACHE_KEEP]
            for p in old:
                p.unlink(missing_ok=True)
        except OSError as e:
            log.warning("light-map cache %s not written: %s", self.lightmap_cache, e)

    def _bake_maps(self, P, n, A, g_of, hu, hv, N) -> np.ndarray:
        """(2, N, L) float32 irradiance weight of each lamp per texel, front and back side, with shadows."""
        import open3d as o3d

        L = len(self._lamps)
        maps = np.zeros((2, N, max(L, 1)), np.float32)  # [front/back, texel, lamp]
        kern = None
        if self._use_kernels:
            from . import kernels as kern

            P = np.ascontiguousarray(P)
            n = np.ascontiguousarray(n)
            A = np.ascontiguousarray(A)
        for li, lamp in enumerate(self._lamps):
            if kern is not None:
                w = np.empty(N)
                facing = np.empty(N)
                kern.lamp_weights(P, n, np.asarray(lamp.position, np.float64), np.asarray(lamp.direction, np.float64),
                                  lamp.cos_outer > -1, float(lamp.cos_outer), float(lamp.cos_inner),
                                  float(lamp.range_m), w, facing)
                lit = np.flatnonzero(w > 0)
                if self.shadows and lit.size:
                    rays = np.empty((4 * lit.size, 6), np.float32)
                    dist = np.empty(4 * lit.size)
                    kern.shadow_rays(P, n, A, g_of, hu, hv, lit, facing, np.asarray(lamp.position, np.float64),
                                     rays, dist)
                    th = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
                    vis = (th >= dist * 0.98 - 0.04).reshape(4, -1).sum(0)
                    w[lit] *= vis * 0.25
                front = facing > 0
                maps[0, :, li] = np.where(front, w, 0.0)
                maps[1, :, li] = np.where(front, 0.0, w)
                continue
            Lv = np.asarray(lamp.position, np.float64) - P
            d2 = np.einsum("nj,nj->n", Lv, Lv)
            d = np.sqrt(d2)
            facing = np.einsum("nj,nj->n", n, Lv) / np.maximum(d, 1e-9)
            w = np.abs(facing) / np.maximum(d2, 1e-12)
            if lamp.cos_outer > -1:
                cs = -(Lv @ np.asarray(lamp.direction, np.float64)) / np.maximum(d, 1e-9)
                sp = np.clip((cs - lamp.cos_outer) / (lamp.cos_inner - lamp.cos_outer), 0.0, 1.0)
                w *= sp * sp
            win = np.clip(1.0 - (d2 / lamp.range_m**2) ** 2, 0.0, 1.0)
            w *= win * win
            lit = np.flatnonzero(w > 0)
            if self.shadows and lit.size:
                # visibility averaged over 2 x 2 points inside each texel: soft, anti-aliased shadow edges
                # (a tripod flood light's head is ~20 cm: penumbrae of a few cm are what it casts)
                side = (np.sign(facing[lit]) * 2e-3)[:, None]
                gl = g_of[lit]
                vis = np.zeros(lit.size)
                for su, sv in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
                    o = P[lit] + A[gl, :, 0] * (su * hu[gl])[:, None] + A[gl, :, 1] * (sv * hv[gl])[:, None]
                    o += n[lit] * side
                    dirs = np.asarray(lamp.position, np.float64) - o
                    dist = np.linalg.norm(dirs, axis=1)
                    dirs /= np.maximum(dist, 1e-9)[:, None]
                    o += dirs * 1e-3
                    rays = np.concatenate([o, dirs], 1).astype(np.float32)
                    th = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
                    # blocked when something lies between (the lamp's own housing within 4 cm excepted)
                    vis += th >= dist * 0.98 - 0.04
                w[lit] *= vis * 0.25
            front = facing > 0
            maps[0, :, li] = np.where(front, w, 0.0)
            maps[1, :, li] = np.where(front, 0.0, w)
        return maps

    def lamp_gains(self, time_s: float) -> np.ndarray:
        """(L,) flicker gain of each lamp at ``time_s`` (1 without flicker)."""
        fl = self.site.config.flicker
        if not fl:
            return np.ones(len(self._lamps))
        ph = np.asarray([lp.flicker_phase for lp in self._lamps], np.float64)
        return 1.0 + fl * np.sin(2 * np.pi * 100.0 * time_s + ph)

    def _lightmap_rgb(self, time_s: float) -> np.ndarray:
        """(2 N, 3) float32 RGB irradiance of all lamps at ``time_s`` (cached while the gains stay)."""
        g = self.lamp_gains(time_s)
        key = tuple(np.round(g, 12))
        cache = self._lm_cache  # (key, rgb), replaced as a whole: safe with worker threads
        if cache is not None and cache[0] == key:
            return cache[1]
        if len(self._lamps):
            rgb = np.ascontiguousarray(self._lm_maps @ (self._lm_intensity * g[:, None].astype(np.float32)))
        else:
            rgb = np.zeros((self._lm_maps.shape[0], 3), np.float32)
        self._lm_cache = (key, rgb)
        return rgb

    # ------------------------------------------------------------------------------------------
    def cast(self, world_from_cam: np.ndarray):
        """Primary rays: (t_hit (P,) float32 = camera z or inf, primitive id (P,) int64, dirs_world (3, P))."""
        import open3d as o3d

        R = world_from_cam[:3, :3].astype(np.float32)
        o = world_from_cam[:3, 3].astype(np.float32)
        # d = R @ (x, y, 1) written out (no BLAS call: its thread pool only costs here)
        x, y = self._dirs_cam[0], self._dirs_cam[1]
        d = np.empty_like(self._dirs_cam)
        for i in range(3):
            np.multiply(x, R[i, 0], out=d[i])
            d[i] += y * R[i, 1]
            d[i] += R[i, 2]
        rays = np.empty((d.shape[1], 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d.T
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        t = ans["t_hit"].numpy()
        pid = ans["primitive_ids"].numpy()
        return t, pid, d

    def _raster(self, world_from_cam: np.ndarray):
        """Primary visibility by the compiled rasteriser: (zbuf (H, W) float64, inf = none; pid (H, W) int32, -1)."""
        from . import kernels

        k = self.K
        zbuf = np.empty((k.height, k.width), np.float64)
        pid = np.empty((k.height, k.width), np.int32)
        T = np.asarray(world_from_cam, np.float64)
        kernels.raster(self._V, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), float(k.fx),
                       float(k.fy), float(k.cx), float(k.cy), self._xn, self._yn, float(self.z_near), zbuf, pid)
        return zbuf, pid

    def visible(self, world_from_cam: np.ndarray):
        """Primary visibility with the renderer's backend: (t (P,) float32 camera z or inf, triangle id (P,) int64)."""
        if self.backend == "numba":
            zbuf, pid = self._raster(world_from_cam)
            return zbuf.reshape(-1).astype(np.float32), pid.reshape(-1).astype(np.int64)
        t, pid, _ = self.cast(world_from_cam)
        return t, pid

    def depth_clean(self, world_from_cam: np.ndarray) -> np.ndarray:
        """(H, W) float32 exact metric depth (camera z), 0 where nothing is hit."""
        t, _ = self.visible(world_from_cam)
        z = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
        return z.reshape(self.K.height, self.K.width)

    def hit_parts(self, world_from_cam: np.ndarray) -> np.ndarray:
        """(H, W) int index into ``site.part_names`` of the surface each pixel sees (-1 = nothing)."""
        t, pid = self.visible(world_from_cam)
        hit = np.isfinite(t)
        part = np.full(t.shape, -1, np.int64)
        part[hit] = self.site.tri_part[self._tri_index[pid[hit].astype(np.int64)]]
        return part.reshape(self.K.height, self.K.width)

    def _irradiance(self, G: np.ndarray, pid: np.ndarray, um: np.ndarray, vm: np.ndarray, back: np.ndarray,
                    time_s: float) -> np.ndarray:
        """(P, 3) lamp irradiance from the light maps: bilinear, on the side of the surface the camera sees."""
        lm = self._lightmap_rgb(time_s)
        x = um - G[12]
        x *= G[14]
        np.clip(x, 0.0, G[16], out=x)
        y = vm - G[13]
        y *= G[15]
        np.clip(y, 0.0, G[17], out=y)
        x0 = x.astype(np.int32)
        y0 = y.astype(np.int32)
        x -= x0
        y -= y0
        nu = G[18].astype(np.int64)
        idx = np.take(self._lm_base, pid)
        idx += y0 * nu
        idx += x0
        idx += back * np.int64(self._lm_n)
        return bilinear_rows(lm, idx, nu, x, y)

    def irradiance(self, world_from_cam: np.ndarray, time_s: float = 0.0) -> np.ndarray:
        """(P, 3) irradiance (ambient + baked lamps with shadows) at the surface each pixel sees, on its side."""
        t, pid, d = self.cast(world_from_cam)
        hit = np.isfinite(t)
        z = np.where(hit, t, np.float32(0.0))
        pid = np.where(hit, pid, 0).astype(np.int64)
        G = np.take(self._table, pid, axis=1)
        p = d * z + world_from_cam[:3, 3, None].astype(np.float32)
        um = (G[3:6] * p).sum(0) + G[6]
        vm = (G[7:10] * p).sum(0) + G[10]
        back = (d * G[0:3]).sum(0) > 0
        E = self._irradiance(G, pid, um, vm, back, time_s) + np.float32(self.site.config.ambient)
        E[~hit] = 0.0
        return E

    def radiance(self, world_from_cam: np.ndarray, time_s: float = 0.0):
        """Linear scene radiance (P, 3), exact depth (P,) (0 = no hit), hit mask (P,), cos of incidence (P,)."""
        if self.backend == "numba":
            sig, z, cosv = self._shade(world_from_cam, time_s, self._ones_hw, 1.0)
            z = z.reshape(-1)
            return sig.reshape(-1, 3), z, z > 0, cosv.reshape(-1)
        t, pid, d = self.cast(world_from_cam)
        hit = np.isfinite(t)
        z = np.where(hit, t, np.float32(0.0))
        pid = np.where(hit, pid, 0).astype(np.int64)
        G = np.take(self._table, pid, axis=1)  # (19, P)
        dx, dy, dz = d[0], d[1], d[2]
        o = world_from_cam[:3, 3].astype(np.float32)
        px = dx * z
        px += o[0]
        py = dy * z
        py += o[1]
        pz = dz * z
        pz += o[2]
        dn = dx * G[0]
        dn += dy * G[1]
        dn += dz * G[2]
        back = dn > 0  # the camera sees the side opposite the normal (surfaces are two-sided)
        cos_view = np.abs(dn)
        cos_view /= self._dir_norm
        cos_view[~hit] = 0.0
        um = px * G[3]
        um += py * G[4]
        um += pz * G[5]
        um += G[6]
        vm = px * G[7]
        vm += py * G[8]
        vm += pz * G[9]
        vm += G[10]
        foot = z * self._foot_scale
        foot /= np.maximum(cos_view, np.float32(0.25))
        albedo = self.atlas.sample(G[11].astype(np.int32), um, vm, foot)  # (P, 3)
        E = self._irradiance(G, pid, um, vm, back, time_s)  # (P, 3)
        E += np.float32(self.site.config.ambient)
        E *= np.float32(1 / np.pi)
        albedo *= E
        albedo[~hit] = self.camera.sky
        return albedo, z, hit, cos_view

    def _shade(self, world_from_cam: np.ndarray, time_s: float, falloff: np.ndarray, gain: float):
        """Compiled path: rasterise, then (H, W, 3) signal ``radiance * gain * falloff``, depth, cos incidence."""
        from . import kernels

        zbuf, pid = self._raster(world_from_cam)
        k = self.K
        _, tex_base, tex_stride, inv_tile = self.atlas.padded
        atlas = self.atlas.padded_u8
        sig = np.empty((k.height, k.width, 3), np.float32)
        z = np.empty((k.height, k.width), np.float32)
        cosv = np.empty((k.height, k.width), np.float32)
        T = np.asarray(world_from_cam, np.float64)
        kernels.shade(zbuf, pid, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), self._xn, self._yn,
                      self._table_rows, self._lm_base, self._lightmap_rgb(time_s), int(self._lm_n), atlas, tex_base,
                      tex_stride, self.atlas._nf, inv_tile, int(self.atlas.size), int(self.atlas.levels),
                      self._foot_scale_hw, self._dir_norm_hw, falloff, np.float32(gain),
                      np.float32(self.site.config.ambient), np.float32(self.camera.sky), sig, z, cosv)
        return sig, z, cosv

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
        cam = self.camera
        if self.backend == "numba":
            sig, z, cosi = self._shade(world_from_cam, time_s, self._falloff_hw, float(np.float32(cam.exposure)))
        else:
            rad, z, hit, cosi = self.radiance(world_from_cam, time_s)
            sig = rad * (np.float32(cam.exposure) * self._falloff[:, None])
            sig = sig.reshape(k.height, k.width, 3)
        if cam.blur_sigma_px > 0:
            sig = cv2.GaussianBlur(sig, (0, 0), cam.blur_sigma_px)
        color = self._expose(sig, rng)
        z = z.reshape(k.height, k.width)
        depth = self.noisy_depth(z, cosi.reshape(k.height, k.width), rng)
        return {"color_u8": color, "depth_m": depth, "depth_true_m": z, "linear": sig}

    def _expose(self, sig: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sensor noise and response of :mod:`.darken` on the linear image ``sig`` (not modified) -> u8.

        With the Gaussian approximation (the renderer's default) this is :func:`.darken.sensor` and
        :func:`.darken.encode` fused in place: ``y = gain x + sqrt(a x + b) N(0, 1)`` with
        ``a = gain^2 / FW`` and ``b = (gain read / FW)^2`` (one normal draw per value, as there).
        """
        p = self.camera.sensor
        if p.poisson:
            return encode(sensor(sig, rng, p), p)
        fw, g = float(p.full_well_e), float(p.gain)
        if self.backend == "numba":
            from . import kernels

            flat = np.ascontiguousarray(sig, np.float32).reshape(-1)
            out = np.empty(flat.shape, np.uint8)
            kernels.expose(flat, _stream_key(rng), kernels.normal_table(), np.float32(g * g / fw),
                           np.float32((g * p.read_noise_e / fw) ** 2), np.float32(g), np.float32(p.black_level),
                           _linear_to_u8_lut(p), out)
            return out.reshape(sig.shape)
        y = rng.standard_normal(sig.shape, dtype=np.float32)
        v = sig * np.float32(g * g / fw)
        v += np.float32((g * p.read_noise_e / fw) ** 2)
        np.sqrt(v, out=v)
        y *= v
        if g != 1.0:
            np.multiply(sig, np.float32(g), out=v)
            y += v
        else:
            y += sig
        if p.black_level:
            y += np.float32(p.black_level)
        np.clip(y, 0.0, 1.0, out=y)
        # encode(): LUT over sqrt(linear) in 4096 steps
        lut = _linear_to_u8_lut(p)
        np.sqrt(y, out=y)
        y *= np.float32(len(lut) - 1)
        y += np.float32(0.5)
        return np.take(lut, y.astype(np.int32))

    def noisy_depth(self, z: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply the D435-like error model to exact depth ``z`` (H, W); 0 stays 0."""
        import cv2

        dn = self.depth_noise
        if not dn.enabled:
            return z.astype(np.float32)
        h, w = z.shape
        z = np.asarray(z, np.float32)
        lo = rng.standard_normal((max(h // 8, 1), max(w // 8, 1))).astype(np.float32)
        corr = cv2.resize(lo, (w, h), interpolation=cv2.INTER_CUBIC)
        # unit variance after interpolation, then the correlated share of the variance
        corr *= np.float32(np.sqrt(dn.correlated_fraction) / max(float(corr.std()), 1e-6))
        if self.backend == "numba":
            from . import kernels

            out = np.empty((h, w), np.float32)
            kernels.depth_errors(np.ascontiguousarray(z), np.ascontiguousarray(cos_incidence, np.float32), corr,
                                 np.float32(1.0), _stream_key(rng), kernels.normal_table(),
                                 np.float32(np.sqrt(1 - dn.correlated_fraction)), np.float32(dn.k_per_m),
                                 np.float32(dn.min_depth_m), np.float32(dn.max_depth_m),
                                 np.float32(np.cos(np.radians(dn.grazing_deg))), np.float32(dn.edge_rel),
                                 np.float32(dn.dropout), out)
            return out
        white = rng.standard_normal((h, w), dtype=np.float32)
        white *= np.float32(np.sqrt(1 - dn.correlated_fraction))
        corr += white
        corr *= z
        corr *= z
        corr *= np.float32(dn.k_per_m)  # sigma = k z^2
        out = corr
        out += z
        bad = z < np.float32(dn.min_depth_m)
        bad |= z > np.float32(dn.max_depth_m)
        bad |= cos_incidence < np.float32(np.cos(np.radians(dn.grazing_deg)))
        # depth edges: a jump of more than edge_rel between horizontal or vertical neighbours marks both
        rel = np.float32(dn.edge_rel)
        for ax in (1, 0):
            z0, z1 = (z[:, :-1], z[:, 1:]) if ax == 1 else (z[:-1], z[1:])
            jump = np.subtract(z1, z0)
            np.abs(jump, out=jump)
            m = np.minimum(z0, z1)
            m *= rel
            m += np.float32(1e-6)
            j = jump > m
            if ax == 1:
                bad[:, 1:] |= j
                bad[:, :-1] |= j
            else:
                bad[1:] |= j
                bad[:-1] |= j
        if dn.dropout > 0:
            bad |= rng.random((h, w), dtype=np.float32) < dn.dropout
        np.putmask(out, bad, np.float32(0.0))
        return out
