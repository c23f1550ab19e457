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
    """The compiled writer (numba, cached on disk), or None without numba."""
    if "k" in _CACHE:
        return _CACHE["k"]
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return None

    @numba.njit(cache=True, nogil=True)
    def put_int(buf, pos, n):
        start = pos
        if n == 0:
            buf[pos] = 48
            return pos + 1
        while n > 0:
            buf[pos] = 48 + n % 10
            n //= 10
            pos += 1
        i, j = start, pos - 1
        while i < j:
            t = buf[i]
            buf[i] = buf[j]
            buf[j] = t
            i += 1
            j -= 1
        return pos

    @numba.njit(cache=True, nogil=True)
    def put_number(buf, pos, x):
        neg = x < 0.0 or (x == 0.0 and np.signbit(x))
        # |x| * 1e8 = p + e exactly (Dekker's product; 1e8 is exact in binary), then round half to even on
        # the exact value: only where d is exactly one half does the residual e decide
        a = abs(x)
        p = a * 1e8
        c = 134217729.0 * a
        ah = c - (c - a)
        al = a - ah
        e = ((ah * 1e8 - p) + al * 1e8)  # 1e8 splits exactly into itself (its low half is zero)
        q = np.floor(p)
        d = p - q
        r = np.int64(q)
        if d > 0.5 or (d == 0.5 and (e > 0.0 or (e == 0.0 and (r & 1) == 1))):
            r += 1
        if neg:
            buf[pos] = 45  # '-'
            pos += 1
        ip = r // 100000000
        fp = r - ip * 100000000
        pos = put_int(buf, pos, ip)
        buf[pos] = 46  # '.'
        pos += 1
        for k in range(7, -1, -1):
            buf[pos + k] = 48 + fp % 10
            fp //= 10
        return pos + 8

    @numba.njit(cache=True, nogil=True)
    def write(buf, pos, vrows, nrows, faces, with_normals):
        for i in range(vrows.shape[0]):
            buf[pos] = 118  # 'v'
            pos += 1
            for k in range(vrows.shape[1]):
                buf[pos] = 32
                pos = put_number(buf, pos + 1, vrows[i, k])
            buf[pos] = 10
            pos += 1
        for i in range(nrows.shape[0]):
            buf[pos] = 118
            buf[pos + 1] = 110  # 'vn'
            pos += 2
            for k in range(3):
                buf[pos] = 32
                pos = put_number(buf, pos + 1, nrows[i, k])
            buf[pos] = 10
            pos += 1
        for i in range(faces.shape[0]):
            buf[pos] = 102  # 'f'
            pos += 1
            for k in range(3):
                buf[pos] = 32
                pos = put_int(buf, pos + 1, faces[i, k] + 1)
                if with_normals:
                    buf[pos] = 47
                    buf[pos + 1] = 47  # '//'
                    pos = put_int(buf, pos + 2, faces[i, k] + 1)
            buf[pos] = 10
            pos += 1
        buf[pos] = 10  # the empty last line
        return pos + 1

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
    rows = np.ascontiguousarray(rows)
    nrm = np.ascontiguousarray(nrm)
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
