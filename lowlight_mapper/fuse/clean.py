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
    triangles, and vertices no triangle uses. Works in place and returns ``(mesh, info)``.

    Open3D's duplicate removals (hash maps over every vertex / triangle, ~0.4 s on a 400k-triangle
    mesh) only run when a cheap sorted check finds a duplicate (a TSDF mesh has none): same result.
    """
    n0_t, n0_v = len(mesh.triangles), len(mesh.vertices)
    if has_duplicated_vertices(np.asarray(mesh.vertices)):
        mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    if has_duplicated_triangles(np.asarray(mesh.triangles), len(mesh.vertices)):
        mesh.remove_duplicated_triangles()
    removed_small = 0
    pieces = 0
    if len(mesh.triangles) and min_component_triangles > 0:
        clusters, n_tri = mesh_pieces(np.asarray(mesh.triangles), len(mesh.vertices))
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


def has_duplicated_vertices(vertices: np.ndarray) -> bool:
    """Whether two vertices have exactly equal coordinates (as Open3D's ``remove_duplicated_vertices`` compares)."""
    V = np.asarray(vertices, dtype=np.float64)
    if len(V) < 2:
        return False
    V = V + 0.0  # -0.0 -> 0.0: equal coordinates get equal bits
    bits = np.ascontiguousarray(V).view(np.uint64).reshape(len(V), 3)
    h = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F) ^ bits[:, 2]
    h.sort()
    return bool(np.any(h[1:] == h[:-1]))  # a hash collision only costs the exact Open3D pass


def has_duplicated_triangles(triangles: np.ndarray, n_vertices: int) -> bool:
    """Whether two triangles are the same up to rotation (Open3D's ``remove_duplicated_triangles`` rule;
    the winding counts: (0, 1, 2) = (1, 2, 0) != (0, 2, 1))."""
    F = np.asarray(triangles, dtype=np.int64)
    if len(F) < 2:
        return False
    k = np.argmin(F, axis=1)
    r = np.arange(len(F))
    a, b, c = F[r, k], F[r, (k + 1) % 3], F[r, (k + 2) % 3]
    if n_vertices < (1 << 21):
        key = (a << 42) | (b << 21) | c
        key.sort()
        return bool(np.any(key[1:] == key[:-1]))
    rows = np.stack([a, b, c], axis=1)
    return len(np.unique(rows, axis=0)) < len(rows)


def mesh_pieces(triangles: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`triangle_components` (the same pieces) by the compiled union-find of
    :func:`.kernels.triangle_pieces` (~5-10x faster); scipy when numba is missing."""
    try:
        from .kernels import triangle_pieces
    except ImportError:
        return triangle_components(triangles, n_vertices)
    return triangle_pieces(np.ascontiguousarray(triangles, dtype=np.int64), int(n_vertices))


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
    p0 = v[t[:, 0]]
    a = v[t[:, 1]] - p0
    b = v[t[:, 2]] - p0
    # |a x b| by components (what np.cross + np.linalg.norm compute, without their temporaries)
    cx = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    cy = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    cz = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return float(0.5 * np.sqrt(cx * cx + cy * cy + cz * cz).sum())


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
