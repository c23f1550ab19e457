"""The OBJ kernel writes exactly the bytes of trimesh's writer, which it replaces for speed."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.export import mesh as M
from lowlight_mapper.export.objtext import obj_bytes


def _trimesh_obj(v, f, c, n, header="h") -> bytes:
    from trimesh.exchange.obj import export_obj

    return export_obj(M.to_trimesh(v, f, c, n), include_color=c is not None, include_normals=n is not None,
                      include_texture=False, header=header).encode()


@pytest.mark.parametrize("colours", [False, True])
@pytest.mark.parametrize("normals", [False, True])
def test_same_bytes_as_trimesh(colours, normals):
    rng = np.random.default_rng(3)
    v = rng.normal(size=(3000, 3)) * 10.0 ** rng.uniform(-4, 4, size=(3000, 1))
    # values whose "%.8f" is decided by the last bit: exact halves of 1e-8 in decimal are not halves in binary
    v[:8] = [[-0.0, 0.0, 1e-12], [-1e-12, 5e-9, -5e-9], [1.5e-8, 2.5e-8, 0.125], [0.000000005, 1.000000005, -2.000000015],
             [12345678.5, -9999999.99999999, 0.999999995], [3.0, -3.0, 1e-8], [7.25, 0.30000000000000004, 1e-300],
             [2 ** -30, -(2 ** -27), 0.5]]
    f = rng.integers(0, len(v), size=(5000, 3))
    c = rng.integers(0, 256, size=(len(v), 3)).astype(np.uint8) if colours else None
    n = rng.normal(size=(len(v), 3)) if normals else None
    got = obj_bytes(v, f, None if c is None else M._colors_u8(c, len(v)), n, "h")
    assert got == _trimesh_obj(v, f, c, n)


def test_write_obj_file_and_fallback(tmp_path):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = np.array([[0, 1, 2]])
    c = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    M.write_obj(v, f, c, tmp_path / "a.obj")
    assert (tmp_path / "a.obj").read_bytes() == _trimesh_obj(v, f, c, None, "lowlight_mapper mesh (metres)")
    assert obj_bytes(np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]), f) is None  # not for the kernel
    assert obj_bytes(v * 1e10, f) is None
    M.write_obj(v * 1e10, f, None, tmp_path / "b.obj")  # trimesh's writer takes over
    assert (tmp_path / "b.obj").read_bytes() == _trimesh_obj(v * 1e10, f, None, None, "lowlight_mapper mesh (metres)")


def test_kernel_comes_from_numbas_cache_in_a_new_process():
    """The kernel is compiled once per install, not per process (inner functions were recompiled every
    time: 2-3 s per export), and read-only inputs (trimesh caches them) use the same compiled signature."""
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from lowlight_mapper.export import objtext, objkernels\n"
            "objtext.warm()\n"
            "v = np.random.default_rng(0).random((50, 3)); n = v.copy(); f = np.arange(48).reshape(16, 3)\n"
            "for a in (v, n, f): a.setflags(write=False)\n"
            "assert objtext.obj_bytes(v, f, None, n) is not None\n"
            "s = objkernels.write.stats\n"
            "print(len(objkernels.write.signatures), sum(s.cache_hits.values()), sum(s.cache_misses.values()))\n")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=300)  # compiles if needed
    res = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, timeout=300)
    assert res.stdout.split() == ["1", "1", "0"]
