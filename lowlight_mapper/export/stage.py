"""The export stage: the fused mesh and clouds, the COLMAP model, the trajectory and a plan view.

``export_stage(cfg, fuse_dir, refine_dir, out_dir)`` writes into ``out_dir``:

- ``mesh.{ply,obj,glb}`` (vertex colours in all three; GLB in glTF's +Y-up convention unless
  ``export.glb_y_up`` is off) and ``mesh_decimated.*`` when the fuse stage wrote a viewing copy;
- ``pointcloud.ply`` (fused) and ``sparse.ply`` (the refine stage's sparse cloud);
- ``sparse/`` (the COLMAP model, as refined: in the refine stage's world frame) and ``images/``, the
  keyframe images it names (enhanced grey PNG; ``frames``: the frame store, when given), so that
  ``colmap gui`` opens the model with ``images/`` as its image path;
- ``trajectory.tum`` (the refined trajectory, in the frame of the mesh: the site frame when the
  fuse stage applied one, else the world frame);
- ``plan.png``: a top-down orthographic plan with scale bar, axes and the camera path;
- ``export.json``: what was written and in which frame.

``refine_dir`` may be None (or lack files): the parts it would give are skipped with a warning.
``fuse_dir`` None (a recording without depth, or fusion off): no mesh, clouds or plan; the COLMAP
model, its images, ``sparse.ply`` and the trajectory are still written.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import Trajectory
from .config import ExportConfig
from .mesh import ply_vertex_count

log = logging.getLogger(__name__)

VERSION = 1


def export_stage(cfg: ExportConfig, fuse_dir: str | Path | None, refine_dir: str | Path | None, out_dir: str | Path,
                 frames=None) -> dict:
    import open3d as o3d

    from ..fuse.clean import write_point_cloud_atomic
    from ..fuse.site import down_hint
    from ..run import atomic_write_json
    from .mesh import export_mesh, glb_attributes, gltf_from_up
    from .plan import write_plan

    cfg.validate()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if fuse_dir is None:  # no depth (monocular) or fusion off: the model, its images and the trajectory only
        mesh_path = site_from_world = None
        log.info("export: no fused mesh (no fuse stage): exporting the COLMAP model and the trajectory only")
    else:
        fuse_dir = Path(fuse_dir)
        mesh_path = fuse_dir / "mesh.ply"
        if not mesh_path.is_file():
            raise InputError(mesh_path, "no fused mesh (run the fuse stage first)")
        site_file = fuse_dir / "site_from_world.txt"
        site_from_world = np.loadtxt(site_file).reshape(4, 4) if site_file.is_file() else None
    frame = "site" if site_from_world is not None else "world"
    refine_dir = Path(refine_dir) if refine_dir is not None else None

    traj = None
    if refine_dir is not None and (refine_dir / "trajectory.tum").is_file():
        traj = Trajectory.read_tum(refine_dir / "trajectory.tum", allow_empty=True)
        if len(traj) == 0:
            traj = None
            log.warning("export: %s holds no pose; no trajectory exported", refine_dir / "trajectory.tum")
        elif site_from_world is not None:
            traj = Trajectory(traj.timestamps, np.einsum("ij,njk->nik", site_from_world, traj.world_from_cam))
    if site_from_world is not None:
        up = np.array([0.0, 0.0, 1.0])
    elif traj is not None:
        up = -down_hint(traj.world_from_cam)
    else:
        up = np.array([0.0, 0.0, 1.0])
        if mesh_path is not None:
            log.warning("export: no trajectory and no site frame; taking +z as up for the plan and GLB")

    files: list[str] = []
    formats = tuple(f.lower() for f in cfg.mesh_formats) if mesh_path is not None else ()
    glb_T = gltf_from_up(up) if cfg.glb_y_up else None
    if mesh_path is not None:
        files += export_mesh(mesh_path, out_dir, formats, "mesh", glb_transform=glb_T)
        if (fuse_dir / "mesh_decimated.ply").is_file():
            files += export_mesh(fuse_dir / "mesh_decimated.ply", out_dir, formats, "mesh_decimated",
                                 glb_transform=glb_T)
    out: dict = {"frame": frame, "up": up.round(6).tolist(), "mesh": mesh_path is not None}
    if "glb" in formats:
        attrs = glb_attributes(out_dir / "mesh.glb")
        out["glb_has_color"] = bool(attrs) and all("COLOR_0" in a for a in attrs)
        if not out["glb_has_color"]:
            log.warning("mesh.glb carries no COLOR_0 (the fused mesh has no vertex colours?)")
    if cfg.point_cloud and mesh_path is not None and (fuse_dir / "pointcloud.ply").is_file():
        shutil.copyfile(fuse_dir / "pointcloud.ply", out_dir / ".pointcloud.ply.tmp")
        (out_dir / ".pointcloud.ply.tmp").replace(out_dir / "pointcloud.ply")
        files.append("pointcloud.ply")
    if cfg.sparse:
        if refine_dir is not None and (refine_dir / "sparse").is_dir():
            tmp = out_dir / ".sparse.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(refine_dir / "sparse", tmp)
            shutil.rmtree(out_dir / "sparse", ignore_errors=True)
            tmp.replace(out_dir / "sparse")
            files.append("sparse/")
            if cfg.sparse_images and frames is not None:
                n = write_model_images(out_dir / "sparse", frames, out_dir / "images")
                if n:
                    files.append("images/")
        else:
            log.warning("export: no COLMAP model in %s; sparse/ not exported", refine_dir)
        if refine_dir is not None and (refine_dir / "sparse.ply").is_file():
            empty = ply_vertex_count(refine_dir / "sparse.ply") == 0  # Open3D would print an error reading it
            pcd = None if empty else o3d.io.read_point_cloud(str(refine_dir / "sparse.ply"))
            if pcd is None or not pcd.has_points():
                log.warning("export: %s holds no point; sparse.ply not exported", refine_dir / "sparse.ply")
            else:
                if site_from_world is not None:
                    pcd.transform(site_from_world)
                write_point_cloud_atomic(pcd, out_dir / "sparse.ply")
                files.append("sparse.ply")
    if traj is not None:
        traj.write_tum(out_dir / "trajectory.tum", header=f"refined trajectory, {frame} frame (the mesh's)")
        files.append("trajectory.tum")
    if cfg.plan_view and mesh_path is not None:
        info = write_plan(mesh_path, out_dir / "plan.png", cfg.plan_px_per_m, cfg.plan_shading, up=up,
                          max_px=cfg.plan_max_px, trajectory_xyz=traj.positions_xyz if (traj is not None and cfg.plan_trajectory) else None,
                          cut_height_m=cfg.plan_cut_height_m or None, title=f"{frame} frame")
        out.update(info)
        files.append("plan.png")
    out["files"] = files
    atomic_write_json(out_dir / "export.json", out)
    log.info("exported %s", ", ".join(files))
    return out


def write_model_images(sparse_dir: Path, frames, images_dir: Path) -> int:
    """Write the images a COLMAP model names (``NNNNNN.grey.png``) from a frame store into ``images_dir``.

    COLMAP's GUI (File > Import model, with ``images/`` as the image path) then shows the keyframes.
    Only names of the form ``<frame index>.<anything>.png`` are written, from ``frames.grey(index)``
    (the enhanced grey frames the tracker saw); names the store lacks are skipped with a warning.
    The folder is written under a temporary name and renamed, so it is never half-written.
    Returns the number of images written.
    """
    import cv2
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse_dir))
    tmp = images_dir.parent / (images_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    missing = 0
    jobs = []
    for img in rec.images.values():
        name = img.name
        stem = name.split(".", 1)[0]
        if not name.endswith(".png") or not stem.isdigit():
            continue
        idx = int(stem)
        if idx not in frames:
            missing += 1
            continue
        jobs.append((idx, tmp / name))

    def write(job) -> None:
        idx, path = job
        if not cv2.imwrite(str(path), frames.grey(idx), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"could not write {path}")

    # PNG encoding releases the GIL: two threads use both cores (~2x faster for 200 keyframes)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        list(pool.map(write, jobs))
    n = len(jobs)
    if missing:
        log.warning("export: %d image(s) named by the COLMAP model are not in %s", missing, getattr(frames, "root", frames))
    shutil.rmtree(images_dir, ignore_errors=True)
    tmp.replace(images_dir)
    return n
