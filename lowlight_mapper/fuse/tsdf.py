"""TSDF fusion with Open3D's tensor ``VoxelBlockGrid`` (CPU, CUDA when present).

The legacy ``ScalableTSDFVolume`` returns empty meshes with Open3D 0.20 on these machines, so
only the tensor API is used. Memory grows with the scanned volume (allocated 16^3-voxel blocks),
not with the number of frames: frames are integrated one at a time and dropped.

Block allocation is checked on every frame: the blocks a frame touches
(``compute_unique_block_coordinates``) are compared against the hash map's free capacity and the
map is grown (``reserve``) before integration; after integration every touched block is looked up
again and any block that did not make it into the map is counted (``lost_blocks`` in the stats)
and warned about, so a full map can never drop geometry silently.

On the CPU (``kernels="auto"``/``"numba"``) the block allocation and the voxel update are the numba
kernels of :mod:`.kernels`, which compute Open3D's volume bit for bit with ~2x less CPU; the hash
map, the voxel buffers and the extraction stay Open3D's. ``kernels="open3d"`` (and CUDA) use
``VoxelBlockGrid.compute_unique_block_coordinates`` / ``integrate``.

Example::

    vol = TSDFVolume(voxel_size=0.02, depth_max=4.0)
    for depth_m, color_u8, world_from_cam in frames:
        vol.integrate(depth_m, intrinsics.K, world_from_cam, color_u8)
    mesh = vol.extract_mesh(weight_threshold=3.0)   # open3d.geometry.TriangleMesh (legacy)
"""

from __future__ import annotations

import functools
import itertools
import logging
import os
import threading
import time

import numpy as np

log = logging.getLogger(__name__)


def filter_depth(depth_m: np.ndarray, depth_min: float, depth_max: float, edge_filter_m: float) -> np.ndarray:
    """Drop invalid, out-of-range and flying pixels; returns a float32 copy (0 = invalid).

    A pixel is a flying pixel when the depth range (max - min over valid pixels) of its 3x3
    neighbourhood exceeds ``edge_filter_m * max(1, z)``: at a depth edge the sensor interpolates
    between foreground and background and those points float in the air. The threshold grows with
    depth beyond 1 m so that slanted planes far away (whose depth changes by a few centimetres per
    pixel) survive. ``edge_filter_m = 0`` turns the edge filter off.
    """
    import cv2

    d = np.asarray(depth_m, dtype=np.float32)
    valid = np.isfinite(d) & (d >= depth_min) & (d <= depth_max) & (d > 0)
    out = np.where(valid, d, 0.0).astype(np.float32)
    if edge_filter_m > 0:
        kernel = np.ones((3, 3), np.uint8)
        dmax = cv2.dilate(out, kernel)
        dmin = cv2.erode(np.where(valid, out, np.float32(1e6)), kernel)
        flying = valid & ((dmax - dmin) > edge_filter_m * np.maximum(out, 1.0))
        out[flying] = 0.0
    return out


def filter_depth_u16(depth_u16: np.ndarray, depth_scale: float, depth_min: float, depth_max: float,
                     edge_filter_m: float, compiled: bool = True) -> np.ndarray:
    """:func:`filter_depth` on raw depth units (``metres = value x depth_scale``); returns uint16.

    The same rule in the sensor's units, without a float copy of the frame (~4x cheaper):
    out of range and flying pixels become 0. The flying-pixel test ``range > edge * max(z, 1 m)``
    (float32, as :func:`filter_depth`) is an integer comparison against a table of its threshold for
    every depth value (:func:`_flying_limits`: exact, ~40 % less CPU than computing it per pixel).
    ``compiled``: one pass of the numba kernel (:func:`.kernels.filter_depth_u16_into`, ~3x less CPU
    than the OpenCV passes, same pixels); False: the OpenCV passes.
    """
    d = np.ascontiguousarray(depth_u16, dtype=np.uint16)
    lo = max(1, int(np.ceil(depth_min / depth_scale - 1e-6)))
    hi = min(65535, int(np.floor(depth_max / depth_scale + 1e-6)))
    if compiled:
        from .kernels import filter_depth_u16_into

        out = np.empty_like(d)
        lim = _flying_limits(float(depth_scale), float(edge_filter_m)) if edge_filter_m > 0 else _NO_LIMITS
        filter_depth_u16_into(d, lo, hi, lim, edge_filter_m > 0, out)
        return out
    import cv2

    mask = cv2.inRange(d, lo, hi)  # 255 = valid
    out = cv2.bitwise_and(d, d, mask=mask)
    if edge_filter_m > 0:
        kernel = np.ones((3, 3), np.uint8)
        dmax = cv2.dilate(out, kernel)
        high = np.full_like(out, 65535)  # invalid pixels never set the minimum
        cv2.copyTo(out, mask, high)
        dmin = cv2.erode(high, kernel)
        rng = cv2.subtract(dmax, dmin)  # saturating: 0 where only invalid neighbours
        limit = np.take(_flying_limits(float(depth_scale), float(edge_filter_m)), out)
        flying = cv2.compare(rng, limit, cv2.CMP_GT)
        cv2.bitwise_and(flying, mask, dst=flying)
        out[flying > 0] = 0
    return out


_NO_LIMITS = np.zeros(1, np.uint16)
_NO_LIMITS.setflags(write=False)  # read-only as the tables: one compiled signature


@functools.lru_cache(maxsize=16)
def _flying_limits(depth_scale: float, edge_filter_m: float) -> np.ndarray:
    """``L[v]`` (65536,) uint16: a pixel of depth value ``v`` is flying when its 3x3 range exceeds ``L[v]``.

    ``range > float32(max(v, 1 m in units) * edge)`` for an integer range is ``range > floor(that)``;
    the float32 arithmetic is the one the per-pixel test used, so the table gives the same pixels.
    """
    one_m = np.float32(1.0 / depth_scale)
    thr = np.maximum(np.arange(65536, dtype=np.float32), one_m) * np.float32(edge_filter_m)
    lim = np.clip(np.floor(thr), 0, 65535).astype(np.uint16)
    lim.setflags(write=False)
    return lim


def resolve_device(device: str = "auto"):
    """``auto`` -> CUDA:0 when Open3D was built with CUDA and a GPU is present, else CPU:0."""
    import open3d.core as o3c

    if device == "cuda" or (device == "auto" and o3c.cuda.is_available()):
        if not o3c.cuda.is_available():
            log.warning("fuse.device = cuda but Open3D has no CUDA device here; using the CPU")
            return o3c.Device("CPU:0")
        return o3c.Device("CUDA:0")
    return o3c.Device("CPU:0")


def resolve_kernels(kernels: str = "auto", device=None) -> str:
    """``auto`` -> ``numba`` (the compiled kernels of :mod:`.kernels`) on the CPU, ``open3d`` on CUDA."""
    if kernels not in ("auto", "numba", "open3d"):
        raise ValueError(f"kernels must be auto, numba or open3d, got {kernels!r}")
    on_cpu = device is None or str(device).upper().startswith("CPU")
    if kernels == "open3d" or not on_cpu:
        if kernels == "numba":
            log.warning("fuse.kernels = numba runs on the CPU only; using Open3D's kernels on %s", device)
        return "open3d"
    try:
        import numba  # noqa: F401
    except ImportError:  # a hard dependency, but fusion still works without it
        log.warning("numba is not installed: TSDF integration uses Open3D's kernels (~2x more CPU)")
        return "open3d"
    return "numba"


def resolve_threads(threads: int = 0) -> int:
    """``0`` -> one thread per core this process may run on."""
    if threads > 0:
        return int(threads)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


_POOL = None
_POOL_PID = None
_POOL_LOCK = threading.Lock()


def _split(fn, args: tuple, n: int, parts_per_thread: int = 4) -> int:
    """``fn(*args, start, step)`` for start = 0..P-1, step P = ``n x parts_per_thread``, run by this thread
    and n-1 pool threads that each take the next part until none is left (the kernels release the GIL;
    a thread the reader thread or another process pre-empts takes fewer parts). Returns the sum."""
    global _POOL, _POOL_PID
    if n <= 1:
        return fn(*args, 0, 1)
    with _POOL_LOCK:
        # a new pool after a fork too: the child has none of the parent's threads
        if _POOL is None or _POOL._max_workers < n - 1 or _POOL_PID != os.getpid():
            from concurrent.futures import ThreadPoolExecutor

            _POOL = ThreadPoolExecutor(max_workers=n - 1, thread_name_prefix="fuse-kernel")
            _POOL_PID = os.getpid()
        pool = _POOL
    n_parts = n * max(1, int(parts_per_thread))
    counter = itertools.count()  # next() is atomic under the GIL

    def worker() -> int:
        total = 0
        while True:
            k = next(counter)
            if k >= n_parts:
                return total
            total += fn(*args, k, n_parts)

    futures = [pool.submit(worker) for _ in range(n - 1)]
    total = worker()
    return total + sum(f.result() for f in futures)


class TSDFVolume:
    """A growing TSDF volume (tsdf, weight and optional colour per voxel) on one device."""

    def __init__(
        self,
        voxel_size: float = 0.02,
        trunc_voxels: float = 4.0,
        depth_min: float = 0.15,
        depth_max: float = 4.0,
        block_resolution: int = 16,
        block_count: int = 2000,
        edge_filter_m: float = 0.1,
        with_color: bool = True,
        device: str = "auto",
        kernels: str = "auto",
        threads: int = 0,
    ):
        import open3d as o3d
        import open3d.core as o3c

        self.voxel_size = float(voxel_size)
        self.trunc_voxels = float(trunc_voxels)
        self.depth_min = float(depth_min)
        self.depth_max = float(depth_max)
        self.block_resolution = int(block_resolution)
        self.edge_filter_m = float(edge_filter_m)
        self.with_color = bool(with_color)
        self.device = resolve_device(device)
        self.kernels = resolve_kernels(kernels, self.device)
        self.threads = resolve_threads(threads)
        names, dtypes, channels = ["tsdf", "weight"], [o3c.float32, o3c.float32], [1, 1]
        if with_color:
            names.append("color")
            dtypes.append(o3c.float32)
            channels.append(3)
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=tuple(names), attr_dtypes=tuple(dtypes), attr_channels=tuple(channels),
            voxel_size=self.voxel_size, block_resolution=self.block_resolution,
            block_count=int(block_count), device=self.device,
        )
        self.frames = 0
        self.lost_blocks = 0
        self.grown = 0
        self.valid_pixels = 0
        self.filtered_pixels = 0
        self.seconds = 0.0
        self._warned_lost = False

    # ---- integration ---------------------------------------------------------------------------
    def integrate(self, depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                  color_u8: np.ndarray | None = None, depth_scale: float | None = None,
                  prefiltered: bool = False, raw_valid: int | None = None) -> int:
        """Integrate one depth frame seen from ``world_from_cam``.

        ``depth_m``: float metres (0 = invalid), or raw uint16 depth units when ``depth_scale``
        (metres per unit) is given: then depth and an 8-bit colour go to Open3D as they are (its
        ``(uint16, uint8)`` kernel), without float copies. ``prefiltered``: the depth already went
        through :func:`filter_depth` / :func:`filter_depth_u16` with this volume's settings
        (``raw_valid``: its count of valid pixels before filtering, for the stats).
        ``color_u8`` (H, W, 3) RGB (or (H, W) grey) is resized to the depth image when its size
        differs. Returns the number of blocks the frame touched.
        """
        import cv2

        t0 = time.perf_counter()
        raw = np.asarray(depth_m)
        units = depth_scale is not None
        if prefiltered:
            d = raw
        elif units:
            d = filter_depth_u16(raw, depth_scale, self.depth_min, self.depth_max, self.edge_filter_m)
        else:
            d = filter_depth(raw, self.depth_min, self.depth_max, self.edge_filter_m)
        n_valid = int(cv2.countNonZero(d))
        self.valid_pixels += n_valid
        if not prefiltered:
            raw_valid = int(cv2.countNonZero(raw)) if raw.dtype == np.uint16 else int(np.count_nonzero(raw > 0))
        if raw_valid is not None:
            self.filtered_pixels += raw_valid - n_valid
        if n_valid == 0:
            self.frames += 1
            self.seconds += time.perf_counter() - t0
            return 0
        h, w = d.shape
        o3d_scale = 1.0 / depth_scale if units else 1.0
        d = np.ascontiguousarray(d) if d.flags.writeable else d.copy()
        c = None
        if self.with_color:
            if color_u8 is None:
                c = np.full((h, w, 3), 128 if units else 0.5, np.uint8 if units else np.float32)
            else:
                c = np.asarray(color_u8)
                if c.ndim == 2:
                    c = cv2.cvtColor(c, cv2.COLOR_GRAY2RGB)
                if c.shape[:2] != (h, w):
                    c = cv2.resize(c, (w, h), interpolation=cv2.INTER_AREA)
                # Open3D takes (float depth, float colour) or (uint16 depth, uint8 colour); the numba
                # kernel takes uint8 colour with float depth too (and scales it as the float colour)
                if not units and not (self.kernels == "numba" and c.dtype == np.uint8):
                    c = c.astype(np.float32) * np.float32(1.0 / 255.0)
            c = np.ascontiguousarray(c) if c.flags.writeable else c.copy()
        cam_from_world = np.linalg.inv(np.asarray(world_from_cam, dtype=np.float64))
        K = np.asarray(K, dtype=np.float64)
        if self.kernels == "numba":
            n_blocks, missing = self._integrate_compiled(d, c, K, cam_from_world, o3d_scale)
        else:
            n_blocks, missing = self._integrate_open3d(d, c, K, cam_from_world, o3d_scale)
        if missing:
            self.lost_blocks += missing
            if not self._warned_lost:
                log.warning("TSDF hash map full: %d blocks of frame %d could not be allocated "
                            "(raise fuse.block_count)", missing, self.frames)
                self._warned_lost = True
        self.frames += 1
        self.seconds += time.perf_counter() - t0
        return n_blocks

    def _reserve(self, n_blocks: int) -> None:
        """Grow the hash map before a frame needs more blocks than it has free (no block is ever dropped)."""
        hm = self.vbg.hashmap()
        if hm.size() + n_blocks > hm.capacity():
            new_cap = max(2 * hm.capacity(), hm.size() + 2 * n_blocks)
            log.debug("TSDF hash map: %d of %d blocks used, %d needed; growing to %d",
                      hm.size(), hm.capacity(), n_blocks, new_cap)
            hm.reserve(new_cap)
            self.grown += 1

    def _integrate_open3d(self, d, c, K, cam_from_world, o3d_scale) -> tuple[int, int]:
        """Open3D's kernels (any device): (blocks touched, blocks that could not be allocated)."""
        import open3d as o3d
        import open3d.core as o3c

        # from_numpy shares the array's memory (o3c.Tensor(array) copies it: ~1 ms per 640x480 frame);
        # d and c stay referenced until the integration returns
        depth_img = o3d.t.geometry.Image(o3c.Tensor.from_numpy(d)).to(self.device)
        intr = o3c.Tensor(K)
        extr = o3c.Tensor(cam_from_world)
        coords = self.vbg.compute_unique_block_coordinates(depth_img, intr, extr, o3d_scale, self.depth_max,
                                                           self.trunc_voxels)
        n_blocks = int(coords.shape[0])
        self._reserve(n_blocks)
        if c is not None:
            color_img = o3d.t.geometry.Image(o3c.Tensor.from_numpy(c)).to(self.device)
            self.vbg.integrate(coords, depth_img, color_img, intr, intr, extr, o3d_scale, self.depth_max,
                               self.trunc_voxels)
        else:
            self.vbg.integrate(coords, depth_img, intr, extr, o3d_scale, self.depth_max, self.trunc_voxels)
        # every touched block must now be in the map; count any that is not
        _, found = self.vbg.hashmap().find(coords)
        return n_blocks, n_blocks - int(found.to(o3c.int64).sum().item())

    def _integrate_compiled(self, d, c, K, cam_from_world, o3d_scale) -> tuple[int, int]:
        """The numba kernels (:mod:`.kernels`, CPU): the same volume as Open3D's, bit for bit, ~2x less CPU.

        Open3D's hash map still allocates the blocks and holds the voxels (its arrays are written
        in place through numpy views), so extraction and everything after is Open3D's.
        """
        import open3d.core as o3c

        from . import kernels as kn

        f32 = np.float32
        fx, fy, cx, cy = f32(K[0, 0]), f32(K[1, 1]), f32(K[0, 2]), f32(K[1, 2])
        # Open3D's InverseTransformation of the extrinsic (R^T, -R^T t in float64), as its DepthTouch uses
        r_inv = cam_from_world[:3, :3].T
        world_from_cam = np.empty((3, 4), np.float32)
        world_from_cam[:, :3] = r_inv
        world_from_cam[:, 3] = -(r_inv @ cam_from_world[:3, 3])
        vox = f32(self.voxel_size)
        trunc = vox * f32(self.trunc_voxels)
        dscale, dmax = f32(o3d_scale), f32(self.depth_max)
        coords = kn.depth_touch(d, world_from_cam, fx, fy, cx, cy, dscale, dmax, trunc,
                                vox * f32(self.block_resolution), 4)
        n_blocks = int(coords.shape[0])
        if n_blocks == 0:
            return 0, 0
        self._reserve(n_blocks)
        hm = self.vbg.hashmap()
        keys_t = o3c.Tensor.from_numpy(coords)
        hm.activate(keys_t)
        buf_t, found_t = hm.find(keys_t)
        found = found_t.numpy()
        bufs = buf_t.numpy()
        missing = n_blocks - int(np.count_nonzero(found))
        if missing:
            bufs = bufs[found]
        cap = int(hm.capacity())
        # views of the hash map's buffers (re-taken every frame: growing the map moves them)
        tsdf_t, weight_t, keys_tt = self.vbg.attribute("tsdf"), self.vbg.attribute("weight"), hm.key_tensor()
        tsdf = tsdf_t.numpy().reshape(cap, -1)
        weight = weight_t.numpy().reshape(cap, -1)
        if c is not None:
            color_t = self.vbg.attribute("color")
            color = color_t.numpy().reshape(cap, -1, 3)
            rgb = c
            if c.dtype == np.uint8 and o3d_scale == 1.0 and d.dtype != np.uint16:  # float depth: Open3D's float colour
                cin, cmul = f32(1.0 / 255.0), f32(255.0)
            else:
                cin, cmul = f32(1.0), f32(1.0 if c.dtype == np.uint8 else 255.0)
        else:
            color, rgb, cin, cmul = np.zeros((0, 1, 3), np.float32), np.zeros((1, 1, 3), np.uint8), f32(1.0), f32(1.0)
        extr = cam_from_world[:3].astype(np.float32)
        args = (tsdf, weight, color, bufs, keys_tt.numpy(), d, rgb, extr, fx, fy, cx, cy, vox,
                self.block_resolution, trunc, dscale, dmax, cin, cmul)
        _split(kn.integrate_blocks, args, min(self.threads, len(bufs)))
        return n_blocks, missing

    # ---- queries -------------------------------------------------------------------------------
    @property
    def blocks(self) -> int:
        return int(self.vbg.hashmap().size())

    @property
    def capacity(self) -> int:
        return int(self.vbg.hashmap().capacity())

    @property
    def voxels(self) -> int:
        return self.blocks * self.block_resolution ** 3

    def extract_mesh(self, weight_threshold: float = 3.0):
        """Marching-cubes mesh (legacy ``open3d.geometry.TriangleMesh``, vertex colours in [0, 1])."""
        import open3d as o3d

        if self.blocks == 0:
            return o3d.geometry.TriangleMesh()
        m = self.vbg.extract_triangle_mesh(float(weight_threshold)).to_legacy()
        if not self.with_color:
            m.vertex_colors = o3d.utility.Vector3dVector()
        else:
            cols = np.asarray(m.vertex_colors)
            if len(cols):
                m.vertex_colors = o3d.utility.Vector3dVector(np.clip(cols, 0.0, 1.0))
        return canonical_mesh_order(m)

    def extract_point_cloud(self, weight_threshold: float = 3.0):
        """Zero-crossing points with normals and colours (legacy ``open3d.geometry.PointCloud``)."""
        import open3d as o3d

        if self.blocks == 0:
            return o3d.geometry.PointCloud()
        p = self.vbg.extract_point_cloud(float(weight_threshold)).to_legacy()
        if len(p.colors):
            p.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(p.colors), 0.0, 1.0))
        if len(p.points):
            order = np.lexsort(np.round(np.asarray(p.points), 6).T[::-1])
            p = p.select_by_index(order.tolist())
        return p

    def stats(self) -> dict:
        ms = 1000.0 * self.seconds / self.frames if self.frames else float("nan")
        return {
            "frames_integrated": self.frames,
            "blocks": self.blocks,
            "block_capacity": self.capacity,
            "voxels": self.voxels,
            "lost_blocks": self.lost_blocks,
            "hashmap_grown": self.grown,
            "integrate_ms_per_frame": round(ms, 3),
            "depth_pixels_used": self.valid_pixels,
            "depth_pixels_filtered": self.filtered_pixels,
            "device": str(self.device),
            "kernels": self.kernels,
            "kernel_threads": self.threads if self.kernels == "numba" else None,
            "voxel_size": self.voxel_size,
            "trunc_m": self.voxel_size * self.trunc_voxels,
        }


def canonical_mesh_order(mesh):
    """Sort vertices (by position) and triangles, so identical fusions write identical files.

    The hash map of the VoxelBlockGrid visits blocks in an order that changes from run to run;
    without this the same surface is written with its vertices permuted.
    """
    import open3d as o3d

    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    if len(V) == 0:
        return mesh
    order = np.lexsort(np.round(V, 6).T[::-1])
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    F2 = inv[F]
    # rotate each triangle so its smallest index comes first (keeps the winding), then sort rows
    k = np.argmin(F2, axis=1)
    F2 = np.stack([F2[np.arange(len(F2)), (k + j) % 3] for j in range(3)], axis=1) if len(F2) else F2
    if len(F2) and len(V) < (1 << 21):  # rows as one int64 key: the lexicographic order, 4x faster
        g = F2.astype(np.int64)
        F2 = F2[np.argsort((g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2])]
    elif len(F2):
        F2 = F2[np.lexsort(F2.T[::-1])]
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V[order]), o3d.utility.Vector3iVector(F2.astype(np.int32)))
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[order])
    if mesh.has_vertex_normals():
        out.vertex_normals = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_normals)[order])
    return out
