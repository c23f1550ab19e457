"""Compiled fusion kernels (numba): TSDF integration, block allocation and the depth filter.

Import lazily (numba, ~0.15 s; compiled code is cached beside the module, the first process
compiles for a few seconds). Every kernel releases the GIL (``nogil``), so the integration runs
in two threads on two cores while the reader thread decodes the next frame.

The two TSDF kernels compute what Open3D 0.20's CPU kernels of ``VoxelBlockGrid`` compute, in
the same float32 operations in the same order (no fused multiply-add, no fast-math), so the
volume is **bit-identical** to ``VoxelBlockGrid.integrate`` (tested on real frames:
``tests/test_fuse_kernels.py``):

* :func:`integrate_blocks` = ``IntegrateCPU<uint16|float depth, uint8|float colour, float, float,
  float>``: for every voxel of the given blocks, world -> camera (float32 extrinsic, coordinates
  in voxels scaled by the voxel size), project, nearest pixel (truncation), SDF = depth - z,
  skipped behind ``-trunc``, clamped to ``trunc``, running weighted mean of TSDF and colour (the
  colour pixel found as Open3D finds it: unprojected and projected again, rounded), weight + 1. Open3D runs it as one flat parallel loop with two integer divisions per voxel;
  here the voxels of a block are three nested loops and the blocks are split between threads:
  ~2x less CPU per frame.
* :func:`depth_touch` = ``DepthTouchCPU`` (``GetUniqueBlockCoordinates``: every 4th pixel in x
  and y, 4 samples on the ray over ``depth +- trunc``, the blocks they fall in), with the unique
  set taken by a dense bitmap over the touched range instead of a TBB concurrent hash set.
  The order of the blocks differs from Open3D's (which changes from run to run anyway); the set
  is the same.
* :func:`filter_depth_u16_into` = :func:`~.tsdf.filter_depth_u16` (range, 3x3 flying-pixel test
  against the threshold table) in one pass over the frame, exactly (integer arithmetic).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_OPTS = dict(nogil=True, cache=True, fastmath=False, boundscheck=False, error_model="numpy")


@njit(**_OPTS)
def _round_trip(i, f, c, last):
    """Pixel ``i`` unprojected at depth 1 and projected again (float32, as Open3D), rounded half away
    from zero; -1 when it falls outside ``0..last``."""
    one = np.float32(1.0)
    x = (np.float32(i) - c) * one / f
    p = f * x * (one / one) + c
    if not (p >= np.float32(0.0) and p <= last):
        return -1
    r = np.int64(np.floor(p))
    if p - np.float32(r) >= np.float32(0.5):
        r += 1
    return r


@njit(**_OPTS)
def integrate_blocks(tsdf, weight, color, bufs, keys, depth, rgb, E, fx, fy, cx, cy, voxel, res, trunc,
                     dscale, dmax, cin, cmul, start, step):
    """Integrate one frame into the blocks ``bufs[start::step]`` (hash map buffer indices).

    ``tsdf``, ``weight`` (capacity, res^3) float32; ``color`` (capacity, res^3, 3) float32 or an
    empty array (no colour); ``keys`` (capacity, 3) int32 block coordinates; ``depth`` (H, W)
    uint16 units (``dscale`` units per metre) or float32 metres (``dscale`` 1); ``rgb`` (H, W, 3)
    uint8 or float32; a colour value is ``(rgb x cin) x cmul`` in float32: Open3D's uint8 input is
    ``cin = cmul = 1``, its float input (uint8 / 255 in float32, times 255 in the kernel) ``cin =
    float32(1 / 255)``, ``cmul = 255`` (then uint8 colour gives the float path's values without the
    float copy of the image); ``E`` (3, 4) float32 camera-from-world;
    all scalars float32 as Open3D's kernel takes them. Returns the number of voxels updated.
    """
    H = depth.shape[0]
    W = depth.shape[1]
    hm1 = np.float32(H - 1.0)
    wm1 = np.float32(W - 1.0)
    e00, e01, e02, e03 = E[0, 0], E[0, 1], E[0, 2], E[0, 3]
    e10, e11, e12, e13 = E[1, 0], E[1, 1], E[1, 2], E[1, 3]
    e20, e21, e22, e23 = E[2, 0], E[2, 1], E[2, 2], E[2, 3]
    one = np.float32(1.0)
    zero = np.float32(0.0)
    ntrunc = -trunc
    use_color = color.shape[0] > 0
    # Open3D finds a voxel's colour pixel by unprojecting its depth pixel and projecting it into the
    # colour image (same intrinsics), rounded: a function of the column alone and of the row alone. The
    # round trip can leave the image at its borders by 1e-5 px; then (-1) the voxel keeps its colour
    ucol = np.empty(W, np.int64)
    vcol = np.empty(H, np.int64)
    for ui in range(W):
        ucol[ui] = _round_trip(ui, fx, cx, wm1)
    for vi in range(H):
        vcol[vi] = _round_trip(vi, fy, cy, hm1)
    updated = 0
    for k in range(start, bufs.shape[0], step):
        b = bufs[k]
        xb = np.int64(keys[b, 0]) * res
        yb = np.int64(keys[b, 1]) * res
        zb = np.int64(keys[b, 2]) * res
        idx = -1
        for zv in range(res):
            zf = np.float32(zb + zv) * voxel
            for yv in range(res):
                yf = np.float32(yb + yv) * voxel
                for xv in range(res):
                    idx += 1
                    xf = np.float32(xb + xv) * voxel
                    xc = xf * e00 + yf * e01 + zf * e02 + e03
                    yc = xf * e10 + yf * e11 + zf * e12 + e13
                    zc = xf * e20 + yf * e21 + zf * e22 + e23
                    inv_z = one / zc
                    u = fx * xc * inv_z + cx
                    v = fy * yc * inv_z + cy
                    if not (v >= zero and u >= zero and v <= hm1 and u <= wm1):
                        continue
                    ui = np.int64(u)
                    vi = np.int64(v)
                    d = np.float32(depth[vi, ui]) / dscale
                    sdf = d - zc
                    if d <= zero or d > dmax or zc <= zero or sdf < ntrunc:
                        continue
                    if not sdf < trunc:
                        sdf = trunc
                    sdf = sdf / trunc
                    w = weight[b, idx]
                    inv_wsum = one / (w + one)
                    tsdf[b, idx] = (w * tsdf[b, idx] + sdf) * inv_wsum
                    if use_color:
                        uc = ucol[ui]
                        vc = vcol[vi]
                        if uc >= 0 and vc >= 0:
                            for c in range(3):
                                color[b, idx, c] = (w * color[b, idx, c] + (np.float32(rgb[vc, uc, c]) * cin) * cmul) * inv_wsum
                    weight[b, idx] = w + one
                    updated += 1
    return updated


@njit(**_OPTS)
def depth_touch(depth, P, fx, fy, cx, cy, dscale, dmax, trunc, block_size, stride):
    """Blocks touched by a depth frame (``(M, 3)`` int32), as Open3D's ``GetUniqueBlockCoordinates``.

    ``P`` (3, 4) float32 world-from-camera; scalars float32. Blocks in order of first touch.
    """
    H = depth.shape[0]
    W = depth.shape[1]
    rows = H // stride
    cols = W // stride
    n = rows * cols
    kb = np.empty((4 * n, 3), np.int32)
    p00, p01, p02, xo = P[0, 0], P[0, 1], P[0, 2], P[0, 3]
    p10, p11, p12, yo = P[1, 0], P[1, 1], P[1, 2], P[1, 3]
    p20, p21, p22, zo = P[2, 0], P[2, 1], P[2, 2], P[2, 3]
    zero = np.float32(0.0)
    one = np.float32(1.0)
    three = np.float32(3.0)
    m = 0
    for w in range(n):
        y = (w // cols) * stride
        x = (w % cols) * stride
        d = np.float32(depth[y, x]) / dscale
        if not (d > zero and d < dmax):
            continue
        xc = (np.float32(x) - cx) * one / fx
        yc = (np.float32(y) - cy) * one / fy
        zc = one
        xg = xc * p00 + yc * p01 + zc * p02 + xo
        yg = xc * p10 + yc * p11 + zc * p12 + yo
        zg = xc * p20 + yc * p21 + zc * p22 + zo
        xd = xg - xo
        yd = yg - yo
        zd = zg - zo
        t_min = max(d - trunc, zero)
        t_max = min(d + trunc, dmax)
        t_step = (t_max - t_min) / three
        t = t_min
        for s in range(4):
            kb[m, 0] = np.int32(np.floor((xo + t * xd) / block_size))
            kb[m, 1] = np.int32(np.floor((yo + t * yd) / block_size))
            kb[m, 2] = np.int32(np.floor((zo + t * zd) / block_size))
            m += 1
            t += t_step
    if m == 0:
        return np.empty((0, 3), np.int32)
    lo0, lo1, lo2 = kb[0, 0], kb[0, 1], kb[0, 2]
    hi0, hi1, hi2 = lo0, lo1, lo2
    for i in range(m):
        lo0 = min(lo0, kb[i, 0])
        lo1 = min(lo1, kb[i, 1])
        lo2 = min(lo2, kb[i, 2])
        hi0 = max(hi0, kb[i, 0])
        hi1 = max(hi1, kb[i, 1])
        hi2 = max(hi2, kb[i, 2])
    n0 = np.int64(hi0 - lo0 + 1)
    n1 = np.int64(hi1 - lo1 + 1)
    n2 = np.int64(hi2 - lo2 + 1)
    out = np.empty((m, 3), np.int32)
    k = 0
    if n0 * n1 * n2 <= 64 * 1024 * 1024:
        seen = np.zeros(n0 * n1 * n2, np.bool_)
        for i in range(m):
            c = ((kb[i, 0] - lo0) * n1 + (kb[i, 1] - lo1)) * n2 + (kb[i, 2] - lo2)
            if not seen[c]:
                seen[c] = True
                out[k, 0] = kb[i, 0]
                out[k, 1] = kb[i, 1]
                out[k, 2] = kb[i, 2]
                k += 1
    else:  # a huge range (far depth, tiny blocks): sort the packed keys instead
        packed = np.empty(m, np.int64)
        for i in range(m):
            packed[i] = ((kb[i, 0] - lo0) * n1 + (kb[i, 1] - lo1)) * n2 + (kb[i, 2] - lo2)
        order = np.argsort(packed, kind="mergesort")
        for j in range(m):
            i = order[j]
            if j == 0 or packed[i] != packed[order[j - 1]]:
                out[k, 0] = kb[i, 0]
                out[k, 1] = kb[i, 1]
                out[k, 2] = kb[i, 2]
                k += 1
    return out[:k].copy()


@njit(**_OPTS)
def filter_depth_u16_into(d, lo, hi, lim, edge, out):
    """``out`` = ``d`` with out-of-range (``lo..hi`` units) and flying pixels zeroed; returns valid pixels.

    Flying: the 3x3 range (max - min over the valid neighbours, the pixel included, saturating at
    0) exceeds ``lim[value]`` (the table of :func:`~.tsdf._flying_limits`); ``edge`` False: range only.
    """
    H = d.shape[0]
    W = d.shape[1]
    r = np.empty((H, W), np.uint16)  # the range-filtered depth (0 = invalid)
    for i in range(H):
        for j in range(W):
            v = d[i, j]
            r[i, j] = v if (v >= lo and v <= hi) else 0
    if not edge:
        n = 0
        for i in range(H):
            for j in range(W):
                out[i, j] = r[i, j]
                if r[i, j] != 0:
                    n += 1
        return n
    # row pass: max over valid (0 for invalid) and min over valid (65535 for invalid) of 3 neighbours
    rmax = np.empty((H, W), np.uint16)
    rmin = np.empty((H, W), np.uint16)
    big = np.uint16(65535)
    for i in range(H):
        for j in range(W):
            a = r[i, j]
            mx = a
            mn = a if a != 0 else big
            if j > 0:
                b = r[i, j - 1]
                if b > mx:
                    mx = b
                if b != 0 and b < mn:
                    mn = b
            if j + 1 < W:
                b = r[i, j + 1]
                if b > mx:
                    mx = b
                if b != 0 and b < mn:
                    mn = b
            rmax[i, j] = mx
            rmin[i, j] = mn
    n = 0
    for i in range(H):
        i0 = i - 1 if i > 0 else i
        i1 = i + 1 if i + 1 < H else i
        for j in range(W):
            a = r[i, j]
            if a == 0:
                out[i, j] = 0
                continue
            mx = max(rmax[i0, j], max(rmax[i, j], rmax[i1, j]))
            mn = min(rmin[i0, j], min(rmin[i, j], rmin[i1, j]))
            rng = np.int64(mx) - np.int64(mn)
            if rng > np.int64(lim[a]):
                out[i, j] = 0
            else:
                out[i, j] = a
                n += 1
    return n


@njit(**_OPTS)
def _root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(**_OPTS)
def triangle_pieces(F, n_vertices):
    """Pieces of a mesh whose triangles connect through shared edges: ``(piece of each triangle, sizes)``.

    The partition of :func:`~.clean.triangle_components` (Open3D's ``cluster_connected_triangles``)
    by union-find over each vertex's triangles instead of a sorted edge list; pieces are numbered
    in the order of their first triangle. An edge ``(a, a)`` of a degenerate triangle connects the
    triangles that hold ``a`` twice.
    """
    T = F.shape[0]
    start = np.zeros(n_vertices + 1, np.int64)
    for t in range(T):
        for k in range(3):
            start[F[t, k] + 1] += 1
    for v in range(n_vertices):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    inc = np.empty(3 * T, np.int64)
    for t in range(T):
        for k in range(3):
            v = F[t, k]
            inc[fill[v]] = t
            fill[v] += 1
    parent = np.arange(T)
    for t in range(T):
        for k in range(3):
            a = F[t, k]
            b = F[t, (k + 1) % 3]
            for q in range(start[a], start[a + 1]):
                j = inc[q]
                if j == t:
                    continue
                if a != b:
                    ok = F[j, 0] == b or F[j, 1] == b or F[j, 2] == b
                else:
                    ok = (np.int64(F[j, 0] == a) + np.int64(F[j, 1] == a) + np.int64(F[j, 2] == a)) >= 2
                if ok:
                    ra = _root(parent, t)
                    rb = _root(parent, j)
                    if ra != rb:
                        if ra < rb:
                            parent[rb] = ra
                        else:
                            parent[ra] = rb
    label = np.full(T, -1, np.int64)
    lab = np.empty(T, np.int64)
    n = 0
    for t in range(T):
        r = _root(parent, t)
        if label[r] < 0:
            label[r] = n
            n += 1
        lab[t] = label[r]
    sizes = np.zeros(n, np.int64)
    for t in range(T):
        sizes[lab[t]] += 1
    return lab, sizes


def warm() -> None:
    """Load (or compile, the first time) every kernel for the argument types fusion uses, so that the
    first frame does not pay for it (~0.3 s from numba's cache: the pipeline can call this in a
    background thread while earlier stages run)."""
    f32 = np.float32
    d16 = np.zeros((8, 8), np.uint16)
    rgb = np.zeros((8, 8, 3), np.uint8)
    grey = np.zeros((8, 8), np.uint8)
    E = np.zeros((3, 4), np.float32)
    lim = np.zeros(1, np.uint16)
    lim.setflags(write=False)  # as the cached threshold tables
    filter_depth_u16_into(d16, 1, 2, lim, True, np.empty_like(d16))
    triangle_pieces(np.zeros((1, 3), np.int64), 1)
    keys = np.zeros((1, 3), np.int32)
    bufs = np.zeros(0, np.int32)
    for d, c in ((d16, rgb), (d16.astype(np.float32), rgb)):
        depth_touch(d, E, f32(1), f32(1), f32(0), f32(0), f32(1), f32(1), f32(1), f32(1), 4)
        integrate_blocks(np.zeros((1, 8), np.float32), np.zeros((1, 8), np.float32), np.zeros((1, 8, 3), np.float32),
                         bufs, keys, d, c, E, f32(1), f32(1), f32(0), f32(0), f32(1), 2, f32(1), f32(1), f32(1),
                         f32(1), f32(1), 0, 1)
