"""The fuse stage: every frame with a pose -> TSDF -> cleaned mesh, point cloud, stats.

``fuse_stage(cfg, seq, trajectory, frames, out_dir)`` writes into ``out_dir``:

- ``mesh.ply``: the cleaned marching-cubes mesh, binary PLY with vertex colours and normals;
- ``mesh_decimated.ply``: a light viewing copy (only with ``fuse.decimate_triangles > 0``);
- ``pointcloud.ply``: the TSDF zero-crossing points with colours and normals;
- ``site_from_world.txt``: 4x4 transform applied to both (only with ``fuse.site_frame``);
- ``stats.json``: frames integrated, blocks, voxels, triangles, ms/frame, peak memory.

Colours come from the enhanced frames (``frames``, a FrameStore with colour) so dark zones get
readable colour; without those from the recording's colour, then its grey image.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import StageError
from ..geometry import Trajectory, associate_timestamps
from ..progress import progress
from .config import FuseConfig

log = logging.getLogger(__name__)

VERSION = 2


def match_poses(seq_timestamps: np.ndarray, trajectory: Trajectory, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, poses (N,4,4)) of the frames that have a trajectory pose within ``max_dt``."""
    ia, ib = associate_timestamps(np.asarray(seq_timestamps), trajectory.timestamps, max_diff=max_dt)
    order = np.argsort(ia)
    return ia[order], trajectory.world_from_cam[ib[order]]


def _prefetch(gen: Iterator, depth: int = 3) -> Iterator:
    """Run ``gen`` in a background thread, ``depth`` items ahead (decoding overlaps integration)."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def worker():
        try:
            for item in gen:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as e:  # handed to the consumer
            q.put(e)

    t = threading.Thread(target=worker, name="fuse-prefetch", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        t.join(timeout=5)


def _frames_with_poses(seq, indices: np.ndarray) -> Iterator:
    wanted = set(int(i) for i in indices)
    if getattr(seq, "random_access", True):
        for i in indices:
            yield seq[int(i)]
    else:
        last = int(indices[-1]) if len(indices) else -1
        for f in seq:
            if f.index > last:
                break
            if f.index in wanted:
                yield f


def _pick_color(cfg: FuseConfig, frame, frames) -> tuple[np.ndarray | None, str]:
    if cfg.color_source in ("auto", "enhanced") and frames is not None:
        c = frames.color(frame.index) if frame.index in frames else None
        if c is not None:
            return c, "enhanced"
        if cfg.color_source == "enhanced" and frame.index in frames:
            return frames.grey(frame.index), "enhanced grey"
    if cfg.color_source in ("auto", "recording", "enhanced"):
        if frame.color_u8 is not None:
            return frame.color_u8, "recording"
        return frame.grey_u8, "recording grey"
    return None, "none"


def fuse_frames(cfg: FuseConfig, seq, indices: np.ndarray, poses: np.ndarray, frames=None):
    """Integrate the frames ``indices`` of ``seq`` at ``poses``; returns (TSDFVolume, info dict)."""
    from .tsdf import TSDFVolume

    vol = TSDFVolume(cfg.voxel_size, cfg.trunc_voxels, cfg.depth_min, cfg.depth_max, cfg.block_resolution,
                     cfg.block_count, cfg.edge_filter_m, with_color=cfg.color_source != "none", device=cfg.device)
    pose_of = {int(i): p for i, p in zip(indices, poses)}
    sources: dict[str, int] = {}
    no_depth = 0
    warned_dist = False
    t0 = time.perf_counter()
    for frame in progress(_prefetch(_frames_with_poses(seq, indices)), total=len(indices), desc="fuse"):
        if frame.depth_m is None:
            no_depth += 1
            continue
        k = frame.intrinsics
        if k.has_distortion and not warned_dist:
            log.warning("frame %d has lens distortion %s; fusing as pinhole", frame.index, k.dist)
            warned_dist = True
        if frame.depth_m.shape != (k.height, k.width):
            raise StageError(f"frame {frame.index}: depth is {frame.depth_m.shape[::-1]} but intrinsics say "
                             f"{k.width}x{k.height}; depth must be registered to the image")
        color, src = _pick_color(cfg, frame, frames) if vol.with_color else (None, "none")
        sources[src] = sources.get(src, 0) + 1
        depth = frame.depth_m if cfg.depth_scale == 1.0 else frame.depth_m.astype(np.float32) * np.float32(cfg.depth_scale)
        vol.integrate(depth, k.K, pose_of[frame.index], color)
    wall = time.perf_counter() - t0
    if no_depth:
        log.warning("%d frames with a pose had no depth and were skipped", no_depth)
    info = {"color_sources": sources, "frames_without_depth": no_depth, "wall_s": round(wall, 3),
            "total_ms_per_frame": round(1000.0 * wall / max(vol.frames, 1), 3),
            "fps": round(vol.frames / wall, 2) if wall > 0 else None}
    return vol, info


def fuse_stage(cfg: FuseConfig, seq, trajectory: Trajectory, frames=None, out_dir: str | Path = ".") -> dict:
    """Fuse every frame of ``seq`` that has a pose in ``trajectory`` into ``out_dir`` (see module doc)."""
    import open3d as o3d

    from ..bench.common import peak_rss_mib
    from ..run import atomic_write_json
    from .clean import clean_mesh, decimate_mesh, mesh_area, write_mesh_atomic, write_point_cloud_atomic
    from .site import fit_site_frame

    cfg.validate()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not getattr(seq, "has_depth", False):
        raise StageError(f"{seq.path}: the recording has no depth stream; TSDF fusion needs RGB-D "
                         "(set fuse.enabled: false for monocular recordings)")
    indices, poses = match_poses(seq.timestamps, trajectory, cfg.max_dt)
    if len(indices) == 0:
        raise StageError(f"none of the {len(trajectory)} trajectory poses matches a frame timestamp within "
                         f"{cfg.max_dt} s (fuse.max_dt)")
    if cfg.stride > 1:
        indices, poses = indices[::cfg.stride], poses[::cfg.stride]
    log.info("fusing %d of %d frames (voxel %.3f m, trunc %.3f m, depth %.2f-%.2f m)", len(indices), len(seq),
             cfg.voxel_size, cfg.voxel_size * cfg.trunc_voxels, cfg.depth_min, cfg.depth_max)
    vol, run_info = fuse_frames(cfg, seq, indices, poses, frames)
    t0 = time.perf_counter()
    mesh = vol.extract_mesh(cfg.weight_threshold)
    pcd = vol.extract_point_cloud(cfg.weight_threshold)
    extract_s = time.perf_counter() - t0
    stats = vol.stats()
    del vol  # free the voxel blocks before cleaning
    mesh, clean_info = clean_mesh(mesh, cfg.min_component_triangles)
    if len(mesh.triangles) == 0:
        raise StageError("the fused mesh is empty: check depth scale, depth range and poses "
                         f"({stats['frames_integrated']} frames integrated, {stats['blocks']} blocks)")
    mesh.compute_vertex_normals()
    site_info = None
    if cfg.site_frame:
        try:
            site_from_world, site_info = fit_site_frame(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals),
                                                        poses, voxel=max(2.5 * cfg.voxel_size, 0.05))
        except ValueError as e:
            log.warning("site frame not applied: %s", e)
            site_info = {"applied": False, "reason": str(e)}
        else:
            mesh.transform(site_from_world)
            pcd.transform(site_from_world)
            np.savetxt(out_dir / "site_from_world.txt", site_from_world, fmt="%.9f",
                       header="site_from_world: p_site = T @ p_world (floor z = 0, z up)")
            site_info["applied"] = True
    if cfg.point_cloud_voxel > 0:
        pcd = pcd.voxel_down_sample(cfg.point_cloud_voxel)
    write_mesh_atomic(mesh, out_dir / "mesh.ply")
    write_point_cloud_atomic(pcd, out_dir / "pointcloud.ply")
    files = ["mesh.ply", "pointcloud.ply"]
    if cfg.decimate_triangles > 0:
        dec = decimate_mesh(mesh, cfg.decimate_triangles)
        write_mesh_atomic(dec, out_dir / "mesh_decimated.ply")
        files.append("mesh_decimated.ply")
        stats["decimated_triangles"] = len(dec.triangles)
    if site_info and site_info.get("applied"):
        files.append("site_from_world.txt")
    bb = mesh.get_axis_aligned_bounding_box()
    stats.update(run_info)
    stats.update(clean_info)
    stats.update({
        "frames_with_pose": int(len(indices)),
        "frames_in_recording": len(seq),
        "area_m2": round(mesh_area(mesh), 3),
        "points": len(pcd.points),
        "extract_s": round(extract_s, 3),
        "bbox_min": np.asarray(bb.min_bound).round(4).tolist(),
        "bbox_max": np.asarray(bb.max_bound).round(4).tolist(),
        "peak_rss_mib": round(peak_rss_mib(), 1),
        "site_frame": site_info,
        "open3d": o3d.__version__,
        "files": files,
    })
    atomic_write_json(out_dir / "stats.json", stats)
    log.info("fused %d frames: %d triangles, %.1f m^2, %.1f ms/frame integrate, %.1f fps overall",
             stats["frames_integrated"], stats["triangles"], stats["area_m2"], stats["integrate_ms_per_frame"],
             stats["fps"] or 0.0)
    return {k: stats[k] for k in ("frames_integrated", "blocks", "voxels", "triangles", "vertices", "area_m2",
                                  "integrate_ms_per_frame", "fps", "peak_rss_mib", "lost_blocks")} | {"files": files}
