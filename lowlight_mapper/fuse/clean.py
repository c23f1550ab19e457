"""Mesh cleaning and decimation (Open3D legacy ``TriangleMesh``), plus small mesh I/O helpers."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger(__name__)


def clean_mesh(mesh, min_component_triangles: int = 200) -> tuple[object, dict]:
    """Remove degenerate/duplicated triangles, connected pieces under ``min_component_triangles``
    triangles, and vertices no triangle uses. Works in place and returns ``(mesh, info)``."""
    n0_t, n0_v = len(mesh.triangles), len(mesh.vertices)
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    removed_small = 0
    pieces = 0
    if len(mesh.triangles) and min_component_triangles > 0:
        clusters, n_tri = triangle_components(np.asarray(mesh.triangles), len(mesh.vertices))
        small = n_tri[clusters] < min_component_triangles
        removed_small = int(small.sum())
        pieces = int((n_tri < min_component_triangles).sum())
        if removed_small:
            mesh.remove_triangles_by_mask(small)
    mesh.remove_unreferenced_vertices()
    info = {
        "triangles_before_cleaning": n0_t,
        "vertices_before_cleaning": n0_v,
        "small_pieces_removed": pieces,
        "small_piece_triangles_removed": removed_small,
        "triangles": len(mesh.triangles),
        "vertices": len(mesh.vertices),
    }
    log.debug("mesh cleaning: %s", info)
    return mesh, info


def triangle_components(triangles: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Pieces of a mesh whose triangles connect through shared edges (as Open3D's
    ``cluster_connected_triangles``, ~6x faster): ``(piece of each triangle (T,), triangles per piece)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(triangles, dtype=np.int64)
    T = len(F)
    if T == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e.sort(axis=1)
    _, edge = np.unique(e[:, 0] * np.int64(n_vertices) + e[:, 1], return_inverse=True)
    n_e = int(edge.max()) + 1
    tri = np.tile(np.arange(T, dtype=np.int64), 3)
    g = coo_matrix((np.ones(3 * T, np.int8), (tri, T + edge.reshape(-1))), shape=(T + n_e, T + n_e))
    _, labels = connected_components(g, directed=False)
    lab = labels[:T]
    _, lab = np.unique(lab, return_inverse=True)
    return lab.reshape(-1), np.bincount(lab.reshape(-1))


def decimate_mesh(mesh, target_triangles: int):
    """Quadric-error decimation to about ``target_triangles`` (a light viewing copy)."""
    if target_triangles <= 0 or len(mesh.triangles) <= target_triangles:
        return mesh
    out = mesh.simplify_quadric_decimation(int(target_triangles))
    out.remove_unreferenced_vertices()
    out.compute_vertex_normals()
    return out


def mesh_area(mesh) -> float:
    """Total surface area in m^2 of a legacy mesh."""
    v = np.asarray(mesh.vertices)
    t = np.asarray(mesh.triangles)
    if len(t) == 0:
        return 0.0
    return float(0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum())


def read_mesh(path: str | Path):
    """Read a triangle mesh (PLY/OBJ/OFF/STL/GLB...) as a legacy Open3D mesh; InputError when unusable.

    GLB/GLTF and formats Open3D cannot read are loaded through trimesh (vertex colours kept).
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "mesh file not found")
    mesh = None
    if path.suffix.lower() in (".ply", ".obj", ".off", ".stl"):
        mesh = o3d.io.read_triangle_mesh(str(path))
    if mesh is None or len(mesh.triangles) == 0:
        try:
            import trimesh

            tm = trimesh.load(str(path), force="mesh", process=False)
        except Exception as e:  # trimesh raises many types for bad files
            raise InputError(path, f"not a readable mesh ({type(e).__name__}: {e})") from None
        if not hasattr(tm, "faces") or len(tm.faces) == 0:
            raise InputError(path, "no triangles in mesh")
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(tm.vertices, dtype=np.float64)),
                                         o3d.utility.Vector3iVector(np.asarray(tm.faces, dtype=np.int32)))
        vc = getattr(getattr(tm, "visual", None), "vertex_colors", None)
        if vc is not None and len(vc) == len(tm.vertices):
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(vc)[:, :3] / 255.0)
    if not np.all(np.isfinite(np.asarray(mesh.vertices))):
        raise InputError(path, "non-finite vertex coordinates")
    return mesh


def write_mesh_atomic(mesh, path: str | Path, binary: bool = True) -> Path:
    """Write a legacy Open3D mesh to ``path`` through a temporary file and a rename."""
    import open3d as o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=not binary, compressed=False):
        tmp.unlink(missing_ok=True)
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)
    return path


def write_point_cloud_atomic(pcd, path: str | Path) -> Path:
    import open3d as o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    if not o3d.io.write_point_cloud(str(tmp), pcd):
        tmp.unlink(missing_ok=True)
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)
    return path
