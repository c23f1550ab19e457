"""Mesh files for viewers and CAD/BIM tools via trimesh: PLY, OBJ and GLB with vertex colours.

``write_glb`` stores vertex colours as the glTF ``COLOR_0`` attribute (``glb_attributes`` reads
the GLB's JSON chunk back to check it); OBJ carries them as the common ``v x y z r g b``
extension (MeshLab, CloudCompare, Blender read it). Every file is written to a temporary name and
renamed into place.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError

FORMATS = ("ply", "obj", "glb")


def ply_vertex_count(path: str | Path) -> int | None:
    """The ``element vertex N`` of a PLY file's header, without a mesh library (None when it does not say)."""
    try:
        with open(path, "rb") as f:
            for _ in range(50):
                line = f.readline()
                if line.startswith(b"element vertex"):
                    return int(line.split()[2])
                if line.startswith(b"end_header") or not line:
                    break
    except (OSError, ValueError, IndexError):
        pass
    return None


def _colors_u8(colors: np.ndarray | None, n: int) -> np.ndarray | None:
    if colors is None or len(colors) != n:
        return None
    c = np.asarray(colors)
    if c.dtype != np.uint8:
        c = np.clip(np.round(c * 255.0), 0, 255).astype(np.uint8)
    if c.shape[1] == 3:
        c = np.concatenate([c, np.full((n, 1), 255, np.uint8)], axis=1)
    return c


def to_trimesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
               normals: np.ndarray | None = None):
    """A ``trimesh.Trimesh`` (no processing: vertex order kept) with RGBA uint8 vertex colours."""
    import trimesh

    kw = {}
    if normals is not None and len(normals) == len(vertices):
        kw["vertex_normals"] = np.asarray(normals, dtype=np.float64)
    return trimesh.Trimesh(vertices=np.asarray(vertices, dtype=np.float64), faces=np.asarray(faces, dtype=np.int64),
                           vertex_colors=_colors_u8(colors, len(vertices)), process=False, **kw)


def _atomic_bytes(path: Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def write_glb(vertices, faces, colors, path: str | Path, normals=None) -> Path:
    """Binary glTF with POSITION, NORMAL and COLOR_0 (when colours are given)."""
    tm = to_trimesh(vertices, faces, colors, normals)
    data = tm.export(file_type="glb")
    return _atomic_bytes(Path(path), data)


def write_obj(vertices, faces, colors, path: str | Path, normals=None) -> Path:
    """Wavefront OBJ (vertex colours and normals when given): trimesh's text, formatted by
    :func:`lowlight_mapper.export.objtext.obj_bytes` (40x faster; trimesh's writer where that cannot)."""
    from .objtext import obj_bytes

    header = "lowlight_mapper mesh (metres)"
    n = None if normals is None or len(normals) != len(vertices) else normals
    data = obj_bytes(vertices, faces, _colors_u8(colors, len(vertices)), n, header)
    if data is None:
        from trimesh.exchange.obj import export_obj

        tm = to_trimesh(vertices, faces, colors, normals)
        data = export_obj(tm, include_color=colors is not None, include_normals=normals is not None,
                          include_texture=False, header=header).encode()
    return _atomic_bytes(Path(path), data)


def write_ply(vertices, faces, colors, path: str | Path, normals=None) -> Path:
    tm = to_trimesh(vertices, faces, colors, normals)
    return _atomic_bytes(Path(path), tm.export(file_type="ply", encoding="binary"))


def glb_attributes(path: str | Path) -> list[set[str]]:
    """Vertex attribute names of every primitive in a GLB file (reads the JSON chunk only)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise InputError(path, "not a binary glTF (GLB) file")
    length, ctype = struct.unpack_from("<II", data, 12)
    if ctype != 0x4E4F534A:  # 'JSON'
        raise InputError(path, "GLB without a JSON chunk first")
    doc = json.loads(data[20:20 + length].decode("utf-8"))
    return [set(p.get("attributes", {})) for m in doc.get("meshes", []) for p in m.get("primitives", [])]


def load_mesh_arrays(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(vertices, faces, colours in [0, 1] or None, normals or None) of a mesh file (Open3D reader)."""
    from ..fuse.clean import read_mesh

    m = read_mesh(path)
    cols = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
    nrm = np.asarray(m.vertex_normals) if m.has_vertex_normals() else None
    return np.asarray(m.vertices), np.asarray(m.triangles), cols, nrm


def gltf_from_up(up: np.ndarray) -> np.ndarray:
    """4x4 rotation taking a frame whose up axis is ``up`` to glTF's (+Y up, plan x -> +X)."""
    from .plan import basis_for_up

    B = basis_for_up(up)  # rows x', y', up
    T = np.eye(4)
    T[:3, :3] = np.stack([B[0], B[2], -B[1]])  # X = x', Y = up, Z = -y' (right-handed)
    return T


def export_mesh(src: str | Path, out_dir: str | Path, formats=FORMATS, stem: str = "mesh",
                transform: np.ndarray | None = None, glb_transform: np.ndarray | None = None) -> list[str]:
    """Write ``src`` (any mesh Open3D/trimesh reads) as ``stem.{ply,obj,glb}``; returns the file names.

    ``transform`` (4x4) is applied to every output, ``glb_transform`` in addition to the GLB only
    (e.g. :func:`gltf_from_up`).
    """
    v, f, c, n = load_mesh_arrays(src)
    if transform is not None:
        T = np.asarray(transform)
        v = v @ T[:3, :3].T + T[:3, 3]
        if n is not None:
            n = n @ T[:3, :3].T
    out_dir = Path(out_dir)
    written = []
    for fmt in formats:
        fmt = fmt.lower()
        if fmt not in FORMATS:
            raise ValueError(f"unknown mesh format {fmt!r} (known: {', '.join(FORMATS)})")
        p = out_dir / f"{stem}.{fmt}"
        if fmt == "glb" and glb_transform is not None:
            G = np.asarray(glb_transform)
            write_glb(v @ G[:3, :3].T + G[:3, 3], f, c, p, normals=None if n is None else n @ G[:3, :3].T)
        else:
            {"ply": write_ply, "obj": write_obj, "glb": write_glb}[fmt](v, f, c, p, normals=n)
        written.append(p.name)
    return written
