"""Wavefront OBJ text at array speed: the lines trimesh's ``export_obj`` writes, formatted by a numba kernel.

trimesh formats every number with Python's ``"%.8f"`` (~4 s for the demo's 400 000-triangle mesh on
two slow cores); the kernel writes the same text into a byte buffer in ~0.1 s. Layout, as trimesh's:

    # header
    v x y z [r g b]        colours as uint8 / 255
    vn x y z               (with normals)
    f a b c | f a//a b//b c//c   (1-based; a//a with normals)
    (an empty line at the end)

Numbers: fixed 8 decimals of the exact binary value, rounded half to even, a sign for negative values
and negative zero: what ``"%.8f"`` gives (the product ``|x| * 1e8`` is carried exactly as a float64 pair,
so values a rounding error away from a half round the same way). Non-finite or huge (>= 4.5e7) values,
or no numba: trimesh's own writer.
"""

from __future__ import annotations

import numpy as np

_LIMIT = 4.5e7  # |x| below this: |x| * 1e8 < 2^52, so its integer and fractional parts are exact in float64
_WIDTH = 20  # at most: sign, 9 integer digits, point, 8 decimals, separator


_CACHE: dict = {}


def _kernel():
    """The compiled writer (numba, cached on disk: :mod:`.objkernels`), or None without numba."""
    if "k" in _CACHE:
        return _CACHE["k"]
    try:
        from .objkernels import write
    except ImportError:  # pragma: no cover - numba is a dependency
        return None
    _CACHE["k"] = write
    return write


def obj_bytes(vertices: np.ndarray, faces: np.ndarray, colors_u8: np.ndarray | None = None,
              normals: np.ndarray | None = None, header: str = "") -> bytes | None:
    """The OBJ file's bytes (see the module docstring); None when the kernel cannot write these arrays.

    ``colors_u8``: (N, 3 or 4) uint8 (alpha ignored), ``normals``: (N, 3); ``faces``: (M, 3) 0-based.
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.ascontiguousarray(np.asarray(faces, np.int64).reshape(-1, 3))
    rows = v
    if colors_u8 is not None:
        c = np.asarray(colors_u8)
        if c.dtype != np.uint8 or len(c) != len(v):
            return None
        rows = np.concatenate([v, c[:, :3].astype(np.float64) / 255.0], axis=1)
    nrm = np.zeros((0, 3), np.float64) if normals is None else np.asarray(normals, np.float64).reshape(-1, 3)
    # C-contiguous and writeable (trimesh caches read-only arrays): one signature, the one warm() compiles,
    # so the kernel comes from numba's cache instead of being compiled again for a read-only variant
    rows = np.require(rows, np.float64, ["C", "W"])
    nrm = np.require(nrm, np.float64, ["C", "W"])
    f = np.require(f, np.int64, ["C", "W"])
    if not (np.isfinite(rows).all() and np.isfinite(nrm).all()) or (len(rows) and np.abs(rows).max() >= _LIMIT) \
            or (len(nrm) and np.abs(nrm).max() >= _LIMIT) or (len(f) and (f.min() < 0 or f.max() >= 10 ** 15)):
        return None
    kernel = _kernel()
    if kernel is None:  # pragma: no cover
        return None
    head = (f"# {header}\n" if header else "").encode()
    size = len(head) + rows.size * _WIDTH + len(rows) * 2 + nrm.size * _WIDTH + len(nrm) * 3 + f.shape[0] * (2 + 3 * 36) + 1
    buf = np.empty(size, np.uint8)
    buf[:len(head)] = np.frombuffer(head, np.uint8)
    end = kernel(buf, len(head), rows, nrm, f, len(nrm) > 0)
    return buf[:end].tobytes()


def warm() -> None:
    """Compile (first time after an install) or load the kernel from numba's cache."""
    obj_bytes(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((3, 4), np.uint8), np.ones((3, 3)))
