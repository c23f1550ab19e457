"""The fuse stage: the frames with a pose -> TSDF -> cleaned mesh, point cloud, stats.

``fuse_stage(cfg, seq, trajectory, frames, out_dir)`` writes into ``out_dir``:

- ``mesh.ply``: the cleaned marching-cubes mesh, binary PLY with vertex colours and normals;
- ``mesh_decimated.ply``: a light viewing copy (only with ``fuse.decimate_triangles > 0``);
- ``pointcloud.ply``: the TSDF zero-crossing points (the marching-cubes vertices, on voxel
  edges, before small pieces are removed) with colours and normals;
- ``site_from_world.txt``: 4x4 transform applied to both (only with ``fuse.site_frame``);
- ``stats.json``: frames integrated, blocks, voxels, triangles, ms/frame, peak memory.

Colours come from the enhanced frames (``frames``, a FrameStore: stored colour, or colour derived
from the recording's colour and the enhanced grey) so dark zones get readable colour; without
those from the recording's colour, then its grey image.

Which frames are integrated (``fuse.select``): ``all`` frames with a pose (default; then every
``fuse.stride``-th), or ``motion``: a frame is integrated when the camera has moved
``fuse.min_translation_m`` or turned ``fuse.min_rotation_deg`` since the last integrated frame
(the first and the last frame with a pose always are). Skipping frames is ~2x faster but costs
F-score on a noisy depth camera (fewer observations average the noise and pass
``weight_threshold``): F@2cm 0.939 -> 0.890 on the demo at 5 cm / 5 deg; see docs/notes/fuse.md.

Speed: only the selected frames are decoded (depth as the file's uint16, colour only when the
mesh is coloured), in a background thread that also filters the depth and derives the colour,
while the previous frame is integrated. On the CPU the integration, block allocation, depth filter
and mesh pieces are numba kernels (``fuse/kernels.py``, ``fuse.kernels``; the enhanced colour is
``io/kernels.py``'s) that give Open3D's / OpenCV's results bit for bit with about half the CPU; the
integration runs in
``fuse.threads`` threads (default one per core).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import StageError
from ..geometry import Trajectory, associate_timestamps
from ..progress import progress
from .config import FuseConfig

log = logging.getLogger(__name__)

VERSION = 3  # 3: motion-based frame selection, uint16 depth path, point cloud from the mesh vertices


def match_poses(seq_timestamps: np.ndarray, trajectory: Trajectory, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, poses (N,4,4)) of the frames that have a trajectory pose within ``max_dt``."""
    ia, ib = associate_timestamps(np.asarray(seq_timestamps), trajectory.timestamps, max_diff=max_dt)
    order = np.argsort(ia)
    return ia[order], trajectory.world_from_cam[ib[order]]


def select_frames(cfg: FuseConfig, indices: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Positions (into ``indices``/``poses``) of the frames to integrate (``fuse.select``, ``fuse.stride``)."""
    n = len(indices)
    if n == 0:
        return np.zeros(0, np.int64)
    if cfg.select == "all":
        return np.arange(0, n, cfg.stride, dtype=np.int64)
    keep = [0]
    cos_min = np.cos(np.radians(cfg.min_rotation_deg))
    last = poses[0]
    for k in range(1, n):
        p = poses[k]
        moved = np.linalg.norm(p[:3, 3] - last[:3, 3]) >= cfg.min_translation_m
        # angle between the rotations: trace(R_a^T R_b) = 1 + 2 cos(theta)
        c = (np.trace(last[:3, :3].T @ p[:3, :3]) - 1.0) / 2.0
        if moved or c <= cos_min:
            keep.append(k)
            last = p
    if keep[-1] != n - 1:
        keep.append(n - 1)
    return np.asarray(keep, np.int64)


def _pick_color(cfg: FuseConfig, frame, frames) -> tuple[np.ndarray | None, str]:
    if cfg.color_source in ("auto", "enhanced") and frames is not None:
        c = frames.color(frame.index, frame.color_u8, frame.grey_u8) if frame.index in frames else None
        if c is not None:
            return c, "enhanced"
        if cfg.color_source == "enhanced" and frame.index in frames:
            return frames.grey(frame.index), "enhanced grey"
    if cfg.color_source in ("auto", "recording", "enhanced"):
        if frame.color_u8 is not None:
            return frame.color_u8, "recording"
        return frame.grey_u8, "recording grey"
    return None, "none"


def _prepared(cfg: FuseConfig, seq, indices: np.ndarray, frames, with_color: bool) -> Iterator[dict]:
    """Decode, filter and colour the frames ``indices`` (runs in the prefetch thread)."""
    from ..io.stream import depth_of, read_frames
    from .tsdf import filter_depth, filter_depth_u16

    for frame in read_frames(seq, indices, color=True, depth=True, depth_as_u16=True):
        depth, units = depth_of(frame)
        item = {"frame": frame, "depth": None}
        if depth is None:
            yield item
            continue
        k = frame.intrinsics
        if depth.shape != (k.height, k.width):
            raise StageError(f"frame {frame.index}: depth is {depth.shape[::-1]} but intrinsics say "
                             f"{k.width}x{k.height}; depth must be registered to the image")
        if depth.dtype == np.uint16:
            scale = units * cfg.depth_scale
            d = filter_depth_u16(depth, scale, cfg.depth_min, cfg.depth_max, cfg.edge_filter_m)
            raw_valid = int(np.count_nonzero(depth))
        else:
            scale = None
            dm = depth if cfg.depth_scale == 1.0 else depth.astype(np.float32) * np.float32(cfg.depth_scale)
            d = filter_depth(dm, cfg.depth_min, cfg.depth_max, cfg.edge_filter_m)
            raw_valid = int(np.count_nonzero(dm > 0))
        color, src = _pick_color(cfg, frame, frames) if with_color else (None, "none")
        item.update(depth=d, scale=scale, raw_valid=raw_valid, color=color, source=src)
        frame.color_u8 = frame.grey_u8 = None  # the prepared arrays are all the consumer needs
        yield item


def fuse_frames(cfg: FuseConfig, seq, indices: np.ndarray, poses: np.ndarray, frames=None):
    """Integrate the frames ``indices`` of ``seq`` at ``poses``; returns (TSDFVolume, info dict)."""
    from ..io.stream import prefetch
    from .tsdf import TSDFVolume

    vol = TSDFVolume(cfg.voxel_size, cfg.trunc_voxels, cfg.depth_min, cfg.depth_max, cfg.block_resolution,
                     cfg.block_count, cfg.edge_filter_m, with_color=cfg.color_source != "none", device=cfg.device,
                     kernels=cfg.kernels, threads=cfg.threads)
    pose_of = {int(i): p for i, p in zip(indices, poses)}
    sources: dict[str, int] = {}
    no_depth = 0
    warned_dist = False
    t0 = time.perf_counter()
    items = prefetch(_prepared(cfg, seq, indices, frames, vol.with_color), depth=4, name="fuse-read")
    for it in progress(items, total=len(indices), desc="fuse"):
        frame = it["frame"]
        if it["depth"] is None:
            no_depth += 1
            continue
        k = frame.intrinsics
        if k.has_distortion and not warned_dist:
            log.warning("frame %d has lens distortion %s; fusing as pinhole", frame.index, k.dist)
            warned_dist = True
        sources[it["source"]] = sources.get(it["source"], 0) + 1
        vol.integrate(it["depth"], k.K, pose_of[frame.index], it["color"], depth_scale=it["scale"],
                      prefiltered=True, raw_valid=it["raw_valid"])
    wall = time.perf_counter() - t0
    if no_depth:
        log.warning("%d frames with a pose had no depth and were skipped", no_depth)
    info = {"color_sources": sources, "frames_without_depth": no_depth, "wall_s": round(wall, 3),
            "total_ms_per_frame": round(1000.0 * wall / max(vol.frames, 1), 3),
            "fps": round(vol.frames / wall, 2) if wall > 0 else None}
    return vol, info


def _warm_kernels_in_background() -> None:
    """Load the compiled kernels (numba's cache; compiled the first time) in a thread while the
    recording is opened and the first frame decoded, instead of on the first frame."""
    import threading

    def warm():
        try:
            from .kernels import warm as warm_kernels

            warm_kernels()
        except Exception as e:  # noqa: BLE001 - numba missing or a cache problem: the first frame compiles
            log.debug("fuse kernels not warmed: %s", e)

    threading.Thread(target=warm, name="fuse-warm", daemon=True).start()


def fuse_stage(cfg: FuseConfig, seq, trajectory: Trajectory, frames=None, out_dir: str | Path = ".") -> dict:
    """Fuse every frame of ``seq`` that has a pose in ``trajectory`` into ``out_dir`` (see module doc)."""
    import open3d as o3d

    from ..run import atomic_write_json, peak_rss_mib
    from .clean import clean_mesh, decimate_mesh, mesh_area, write_mesh_atomic, write_point_cloud_atomic
    from .site import fit_site_frame

    cfg.validate()
    if cfg.kernels != "open3d":
        _warm_kernels_in_background()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not getattr(seq, "has_depth", False):
        raise StageError(f"{seq.path}: the recording has no depth stream; TSDF fusion needs RGB-D "
                         "(set fuse.enabled: false for monocular recordings)")
    indices, poses = match_poses(seq.timestamps, trajectory, cfg.max_dt)
    if len(indices) == 0:
        raise StageError(f"{seq.path}: none of the {len(trajectory)} trajectory poses matches a frame timestamp "
                         f"within {cfg.max_dt} s (fuse.max_dt); are the trajectory's timestamps the recording's?")
    n_with_pose = len(indices)
    sel = select_frames(cfg, indices, poses)
    indices, poses = indices[sel], poses[sel]
    log.info("fusing %d of %d frames with a pose (%s; voxel %.3f m, trunc %.3f m, depth %.2f-%.2f m)", len(indices),
             n_with_pose, cfg.select, cfg.voxel_size, cfg.voxel_size * cfg.trunc_voxels, cfg.depth_min, cfg.depth_max)
    vol, run_info = fuse_frames(cfg, seq, indices, poses, frames)
    t0 = time.perf_counter()
    mesh = vol.extract_mesh(cfg.weight_threshold)
    extract_s = time.perf_counter() - t0
    stats = vol.stats()
    del vol  # free the voxel blocks before cleaning
    t0 = time.perf_counter()
    mesh.compute_vertex_normals()
    pcd = o3d.geometry.PointCloud(mesh.vertices)  # the zero crossings, before the small pieces go
    pcd.normals = mesh.vertex_normals
    if mesh.has_vertex_colors():
        pcd.colors = mesh.vertex_colors
    mesh, clean_info = clean_mesh(mesh, cfg.min_component_triangles)
    if len(mesh.triangles) == 0:
        raise StageError("the fused mesh is empty: check depth scale, depth range and poses "
                         f"({stats['frames_integrated']} frames integrated, {stats['blocks']} blocks)")
    mesh.compute_vertex_normals()
    clean_s = time.perf_counter() - t0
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
    t0 = time.perf_counter()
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
    write_s = time.perf_counter() - t0
    bb = mesh.get_axis_aligned_bounding_box()
    stats.update(run_info)
    stats.update(clean_info)
    stats.update({
        "frames_with_pose": int(n_with_pose),
        "frames_selected": int(len(indices)),
        "select": cfg.select,
        "clean_s": round(clean_s, 3),
        "write_s": round(write_s, 3),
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
    return {k: stats[k] for k in ("frames_integrated", "frames_with_pose", "blocks", "voxels", "triangles", "vertices",
                                  "area_m2", "integrate_ms_per_frame", "fps", "peak_rss_mib", "lost_blocks",
                                  "extract_s", "clean_s", "write_s")} | {"files": files}
