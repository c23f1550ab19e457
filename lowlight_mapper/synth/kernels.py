"""Compiled per-pixel kernels of the renderer (numba): rasterised visibility, shading, sensor, depth errors.

Import this module lazily (it imports numba, ~0.5 s, and compiles on first use; compiled code
is cached beside the module, so later processes load it in well under a second).

Every kernel releases the GIL (``nogil``), so :func:`~.generate.render_frames` renders frames
in parallel threads. They compute the same quantities as the numpy reference path of
:class:`~.render.Renderer` (``backend="numpy"``), in the same float32 arithmetic where it
matters for the image:

* :func:`raster` replaces the primary ray cast: a z-buffer rasteriser over the site's
  triangles (near-plane clipping, inclusive edge test with edges evaluated in a canonical vertex
  order so neighbouring triangles leave no cracks) whose depth at each pixel is the exact
  intersection of the pixel's ray ``(x, y, 1)`` with the triangle's plane, in float64: the camera
  z that the ray cast returns. Pixels exactly on a shared edge go to the nearer (or first) of the
  two triangles; the ray cast may pick the other, which changes nothing but the triangle id.
* :func:`shade` gathers the per-triangle table, samples the mip-mapped texture atlas and the
  baked light map (both bilinear) and returns the exposed linear signal, depth and cos of
  incidence.
* :func:`expose` is the Gaussian sensor approximation plus the sRGB LUT of
  :meth:`~.render.Renderer._expose`; :func:`depth_errors` the D435 model of
  :meth:`~.render.Renderer.noisy_depth`. Random numbers stay numpy ``Generator`` draws (same
  order as the reference path), so frames stay reproducible from ``(seed, frame index)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_OPTS = dict(nogil=True, cache=True, fastmath=False, boundscheck=False)


@njit(**_OPTS)
def raster(V, R, o, fx, fy, cx, cy, xn, yn, z_near, zbuf, pid):
    """Z-buffer visibility of triangles ``V`` (T, 3, 3) world, from the camera ``world_from_cam = [R | o]``.

    ``xn`` (W,), ``yn`` (H,): normalised image coordinates of the pixel centres. Writes ``zbuf``
    (H, W) float64 camera z of the nearest surface (inf where none) and ``pid`` (H, W) int32 its
    triangle index (-1 where none); both are reset here.
    """
    H, W = zbuf.shape
    for i in range(H):
        for j in range(W):
            zbuf[i, j] = np.inf
            pid[i, j] = -1
    pc = np.empty((3, 3))
    poly = np.empty((4, 3))
    q = np.empty((4, 2))
    ed = np.empty((4, 5))  # per edge: ax, ay, bx - ax, by - ay, sign
    rowt = np.empty(4)
    T = V.shape[0]
    for t in range(T):
        # to camera coordinates: R^T (v - o)
        zmin = np.inf
        zmax = -np.inf
        for k in range(3):
            dx = V[t, k, 0] - o[0]
            dy = V[t, k, 1] - o[1]
            dz = V[t, k, 2] - o[2]
            for r in range(3):
                pc[k, r] = R[0, r] * dx + R[1, r] * dy + R[2, r] * dz
            zmin = min(zmin, pc[k, 2])
            zmax = max(zmax, pc[k, 2])
        if zmax <= z_near:
            continue
        # plane in camera coordinates: n . X = h; depth along (x, y, 1) is h / (n . (x, y, 1))
        e1x = pc[1, 0] - pc[0, 0]
        e1y = pc[1, 1] - pc[0, 1]
        e1z = pc[1, 2] - pc[0, 2]
        e2x = pc[2, 0] - pc[0, 0]
        e2y = pc[2, 1] - pc[0, 1]
        e2z = pc[2, 2] - pc[0, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        h = nx * pc[0, 0] + ny * pc[0, 1] + nz * pc[0, 2]
        if nx == 0.0 and ny == 0.0 and nz == 0.0:
            continue
        # clip against z = z_near (Sutherland-Hodgman, one plane: at most 4 vertices)
        m = 0
        if zmin >= z_near:
            for k in range(3):
                poly[k, 0] = pc[k, 0]
                poly[k, 1] = pc[k, 1]
                poly[k, 2] = pc[k, 2]
            m = 3
        else:
            for k in range(3):
                a = k
                b = (k + 1) % 3
                ina = pc[a, 2] >= z_near
                inb = pc[b, 2] >= z_near
                if ina:
                    poly[m, 0] = pc[a, 0]
                    poly[m, 1] = pc[a, 1]
                    poly[m, 2] = pc[a, 2]
                    m += 1
                if ina != inb:
                    # intersection computed from the lower-index end so both neighbours agree
                    lo, hi = (a, b) if a < b else (b, a)
                    s = (z_near - pc[lo, 2]) / (pc[hi, 2] - pc[lo, 2])
                    poly[m, 0] = pc[lo, 0] + s * (pc[hi, 0] - pc[lo, 0])
                    poly[m, 1] = pc[lo, 1] + s * (pc[hi, 1] - pc[lo, 1])
                    poly[m, 2] = z_near
                    m += 1
        # project to pixels
        xmin = np.inf
        xmax = -np.inf
        ymin = np.inf
        ymax = -np.inf
        for k in range(m):
            q[k, 0] = fx * poly[k, 0] / poly[k, 2] + cx
            q[k, 1] = fy * poly[k, 1] / poly[k, 2] + cy
            xmin = min(xmin, q[k, 0])
            xmax = max(xmax, q[k, 0])
            ymin = min(ymin, q[k, 1])
            ymax = max(ymax, q[k, 1])
        i0 = max(int(math.ceil(ymin)), 0)
        i1 = min(int(math.floor(ymax)), H - 1)
        j0 = max(int(math.ceil(xmin)), 0)
        j1 = min(int(math.floor(xmax)), W - 1)
        if i0 > i1 or j0 > j1:
            continue
        # orientation (signed area) so that inside means every edge function >= 0
        area = 0.0
        for k in range(m):
            k2 = (k + 1) % m
            area += q[k, 0] * q[k2, 1] - q[k2, 0] * q[k, 1]
        if area == 0.0:
            continue
        sgn = 1.0 if area > 0 else -1.0
        # edges in canonical vertex order (lexicographically smaller end first): a shared edge is
        # evaluated bit-identically by both triangles, so no pixel falls between them
        for k in range(m):
            k2 = (k + 1) % m
            ax = q[k, 0]
            ay = q[k, 1]
            bx = q[k2, 0]
            by = q[k2, 1]
            f = sgn
            if ax > bx or (ax == bx and ay > by):
                ax, ay, bx, by = bx, by, ax, ay
                f = -sgn
            ed[k, 0] = ax
            ed[k, 1] = ay
            ed[k, 2] = bx - ax
            ed[k, 3] = by - ay
            ed[k, 4] = f
        for i in range(i0, i1 + 1):
            py = float(i)
            # inside: f ((bx - ax)(py - ay) - (by - ay)(px - ax)) >= 0 for every edge; the row's
            # inside pixels are one interval (convex polygon): bound it, then trim it exactly
            lo_x = float(j0)
            hi_x = float(j1)
            empty = False
            for k in range(m):
                rk = ed[k, 2] * (py - ed[k, 1])
                rowt[k] = rk
                eb = ed[k, 3]
                if eb == 0.0:
                    if ed[k, 4] * rk < 0.0:
                        empty = True
                else:
                    xb = ed[k, 0] + rk / eb
                    if ed[k, 4] * eb > 0.0:
                        hi_x = min(hi_x, xb + 1.0)
                    else:
                        lo_x = max(lo_x, xb - 1.0)
            if empty or lo_x > hi_x:
                continue
            ja = max(int(math.ceil(lo_x)), j0)
            jb = min(int(math.floor(hi_x)), j1)
            while ja <= jb and not _inside(ed, rowt, m, float(ja)):
                ja += 1
            while jb >= ja and not _inside(ed, rowt, m, float(jb)):
                jb -= 1
            yv = ny * yn[i] + nz
            for j in range(ja, jb + 1):
                den = nx * xn[j] + yv
                if den == 0.0:
                    continue
                z = h / den
                if z > 0.0 and z < zbuf[i, j]:
                    zbuf[i, j] = z
                    pid[i, j] = t


@njit(**_OPTS)
def _inside(ed, rowt, m, px):
    for k in range(m):
        if ed[k, 4] * (rowt[k] - ed[k, 3] * (px - ed[k, 0])) < 0.0:
            return False
    return True


@njit(**_OPTS)
def shade(zbuf, pid, R, o, xn, yn, table, lm_base, lm, lm_n, atlas, tex_base, tex_stride, tex_nf, inv_tile,
          tex_size, levels, foot_scale, dir_norm, falloff, gain, ambient, sky, sig, zout, cosv):
    """Exposed linear signal ``sig`` (H, W, 3) = albedo * (lamps + ambient) / pi * gain * falloff.

    ``table`` (T, 19) float32: normal, u basis + offset, v basis + offset, material, light-map
    (u0, v0, 1/hu, 1/hv, max x, max y, row length). Writes ``zout`` (H, W) float32 depth (0 = no
    hit) and ``cosv`` (H, W) float32 |cos| of the incidence angle (0 = no hit).
    """
    H, W = zbuf.shape
    f32 = np.float32
    r00, r01, r02 = f32(R[0, 0]), f32(R[0, 1]), f32(R[0, 2])
    r10, r11, r12 = f32(R[1, 0]), f32(R[1, 1]), f32(R[1, 2])
    r20, r21, r22 = f32(R[2, 0]), f32(R[2, 1]), f32(R[2, 2])
    o0, o1, o2 = f32(o[0]), f32(o[1]), f32(o[2])
    inv_pi = f32(1.0 / np.pi)
    lvl_scale = f32(tex_size * 1.23)
    quarter = f32(0.25)
    half = f32(0.5)
    two = f32(2.0)
    inv255 = f32(1 / 255.0)
    for i in range(H):
        y = f32(yn[i])
        for j in range(W):
            g = falloff[i, j] * gain
            t = pid[i, j]
            if t < 0:
                zout[i, j] = 0.0
                cosv[i, j] = 0.0
                for c in range(3):
                    sig[i, j, c] = sky * g
                continue
            x = f32(xn[j])
            z = f32(zbuf[i, j])
            zout[i, j] = z
            dx = x * r00 + y * r01 + r02
            dy = x * r10 + y * r11 + r12
            dz = x * r20 + y * r21 + r22
            px = dx * z + o0
            py = dy * z + o1
            pz = dz * z + o2
            dn = dx * table[t, 0] + dy * table[t, 1] + dz * table[t, 2]
            back = 1 if dn > 0 else 0
            cv = abs(dn) / dir_norm[i, j]
            cosv[i, j] = cv
            um = px * table[t, 3] + py * table[t, 4] + pz * table[t, 5] + table[t, 6]
            vm = px * table[t, 7] + py * table[t, 8] + pz * table[t, 9] + table[t, 10]
            foot = z * foot_scale[i, j] / max(cv, quarter)
            # --- albedo: mip level from the footprint, bilinear in the padded tile
            mat = int(table[t, 11])
            iu = inv_tile[mat, 0]
            iv = inv_tile[mat, 1]
            ratio = foot * iu * lvl_scale
            lvl = 0  # floor(log2(ratio)) clamped to [0, levels - 1] (halving is exact)
            while ratio >= two and lvl < levels - 1:
                ratio *= half
                lvl += 1
            ml = mat * levels + lvl
            nf = tex_nf[ml]
            st = tex_stride[ml]
            xx = um * iu
            xx = (xx - f32(math.floor(xx))) * nf + half
            yy = vm * iv
            yy = (yy - f32(math.floor(yy))) * nf + half
            x0 = int(xx)
            y0 = int(yy)
            fxx = xx - f32(x0)
            fyy = yy - f32(y0)
            idx = tex_base[ml] + y0 * st + x0
            # --- lamps: bilinear in the face's light map, on the side the camera sees
            lx = (um - table[t, 12]) * table[t, 14]
            lx = min(max(lx, f32(0.0)), table[t, 16])
            ly = (vm - table[t, 13]) * table[t, 15]
            ly = min(max(ly, f32(0.0)), table[t, 17])
            lx0 = int(lx)
            ly0 = int(ly)
            flx = lx - f32(lx0)
            fly = ly - f32(ly0)
            nu = int(table[t, 18])
            li = lm_base[t] + ly0 * nu + lx0 + back * lm_n
            for c in range(3):
                a00 = f32(atlas[idx, c]) * inv255
                a01 = f32(atlas[idx + 1, c]) * inv255
                a10 = f32(atlas[idx + st, c]) * inv255
                a11 = f32(atlas[idx + st + 1, c]) * inv255
                top = a00 + (a01 - a00) * fxx
                bot = a10 + (a11 - a10) * fxx
                alb = top + (bot - top) * fyy
                l00 = lm[li, c]
                l01 = lm[li + 1, c]
                l10 = lm[li + nu, c]
                l11 = lm[li + nu + 1, c]
                ltop = l00 + (l01 - l00) * flx
                lbot = l10 + (l11 - l10) * flx
                e = ltop + (lbot - ltop) * fly + ambient
                sig[i, j, c] = alb * (e * inv_pi) * g


# ----------------------------------------------------------------------------------------------
# noise: a counter-based generator (SplitMix64 finaliser of key + n * golden ratio, i.e. the
# SplitMix64 stream started at ``key``), 16-bit quantile table for N(0, 1)
# ----------------------------------------------------------------------------------------------
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S32 = np.uint64(32)
_MASK16 = np.uint64(0xFFFF)
_QTABLE = None


def normal_table() -> np.ndarray:
    """(65536,) float32 N(0, 1) quantiles at (k + 0.5) / 65536, rescaled to unit variance.

    A sample is ``table[16 random bits]``: the normal distribution to within 1/65536 in
    probability, tails cut at +-4.33 sigma (probability 1.5e-5 per draw), exactly mean 0 and
    variance 1 over the table.
    """
    global _QTABLE
    if _QTABLE is None:
        from scipy.special import ndtri

        q = ndtri((np.arange(65536, dtype=np.float64) + 0.5) / 65536.0)
        q -= q.mean()
        q /= np.sqrt((q * q).mean())
        _QTABLE = q.astype(np.float32)
    return _QTABLE


@njit(**_OPTS)
def _mix(z):
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(**_OPTS)
def fill_normal(key, table, out):
    """Fill the 1-D float32 ``out`` with N(0, 1) draws of stream ``key`` (element n from word n // 4)."""
    n = out.shape[0]
    k = np.uint64(key)
    for w in range((n + 3) // 4):
        h = _mix(k + np.uint64(w) * _GOLDEN)
        for q in range(4):
            e = 4 * w + q
            if e < n:
                out[e] = table[np.int64((h >> np.uint64(16 * q)) & _MASK16)]


@njit(**_OPTS)
def expose(sig, key, table, a, b, gain, black, lut, out):
    """Sensor + response on the flat (N,) signal: ``y = gain s + sqrt(a s + b) n + black``, n ~ N(0, 1) of ``key``;
    ``out`` (u8) = LUT[sqrt(clip(y, 0, 1)) * (len - 1) + 0.5]."""
    N = sig.shape[0]
    n1 = np.float32(lut.shape[0] - 1)
    k = np.uint64(key)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    half = np.float32(0.5)
    for w in range((N + 3) // 4):
        h = _mix(k + np.uint64(w) * _GOLDEN)
        for q in range(4):
            e = 4 * w + q
            if e < N:
                s = sig[e]
                nz = table[np.int64((h >> np.uint64(16 * q)) & _MASK16)]
                y = np.float32(math.sqrt(s * a + b)) * nz + s * gain + black
                y = min(max(y, zero), one)
                out[e] = lut[int(np.float32(math.sqrt(y)) * n1 + half)]


@njit(**_OPTS)
def depth_errors(z, cosv, corr, ca, key, table, cw, k, zmin, zmax, cos_min, rel, dropout, out):
    """D435 errors: ``out = z + (ca corr + cw white) z^2 k``, 0 where invalid.

    ``corr``: the correlated unit-variance field; the white N(0, 1) part and the dropout uniform
    of each pixel come from stream ``key`` (16 and 32 bits of one word per pixel). Invalid:
    outside [zmin, zmax], incidence flatter than ``cos_min``, a relative jump > ``rel`` to a
    horizontal or vertical neighbour (both pixels), or the uniform < ``dropout``.
    """
    H, W = z.shape
    eps = np.float32(1e-6)
    kk = np.uint64(key)
    inv32 = 1.0 / 4294967296.0
    for i in range(H):
        for j in range(W):
            h = _mix(kk + np.uint64(i * W + j) * _GOLDEN)
            zz = z[i, j]
            u = np.float64(h >> _S32) * inv32
            bad = zz < zmin or zz > zmax or cosv[i, j] < cos_min or u < dropout
            if not bad and j + 1 < W:
                z1 = z[i, j + 1]
                bad = abs(z1 - zz) > min(zz, z1) * rel + eps
            if not bad and j > 0:
                z1 = z[i, j - 1]
                bad = abs(zz - z1) > min(zz, z1) * rel + eps
            if not bad and i + 1 < H:
                z1 = z[i + 1, j]
                bad = abs(z1 - zz) > min(zz, z1) * rel + eps
            if not bad and i > 0:
                z1 = z[i - 1, j]
                bad = abs(zz - z1) > min(zz, z1) * rel + eps
            if bad:
                out[i, j] = 0.0
            else:
                white = table[np.int64(h & _MASK16)]
                out[i, j] = zz + (corr[i, j] * ca + white * cw) * zz * zz * k


# ----------------------------------------------------------------------------------------------
# light-map bake (once per site): lamp weights per texel and the shadow rays towards the lamp
# ----------------------------------------------------------------------------------------------
@njit(**_OPTS)
def lamp_weights(P, n, pos, direction, spot, cos_outer, cos_inner, range_m, w, facing):
    """Per texel: ``w`` = |cos| / d^2 * spot cone^2 * range window^2 (unshadowed), ``facing`` = cos to the lamp."""
    N = P.shape[0]
    r2 = range_m * range_m
    for e in range(N):
        lx = pos[0] - P[e, 0]
        ly = pos[1] - P[e, 1]
        lz = pos[2] - P[e, 2]
        d2 = lx * lx + ly * ly + lz * lz
        d = math.sqrt(d2)
        f = (n[e, 0] * lx + n[e, 1] * ly + n[e, 2] * lz) / max(d, 1e-9)
        facing[e] = f
        ww = abs(f) / max(d2, 1e-12)
        if spot:
            cs = -(lx * direction[0] + ly * direction[1] + lz * direction[2]) / max(d, 1e-9)
            sp = min(max((cs - cos_outer) / (cos_inner - cos_outer), 0.0), 1.0)
            ww *= sp * sp
        win = min(max(1.0 - (d2 / r2) ** 2, 0.0), 1.0)
        w[e] = ww * win * win


@njit(**_OPTS)
def shadow_rays(P, n, A, g_of, hu, hv, lit, facing, pos, rays, dist):
    """Rays (4 L, 6) float32 from 2 x 2 points inside each lit texel towards the lamp (block s = sub-sample s).

    Each origin is lifted 2 mm off the face on the lamp's side and 1 mm along the ray; ``dist``
    (4 L,) is the distance from that origin to the lamp.
    """
    L = lit.shape[0]
    for s in range(4):
        su = -0.25 if s % 2 == 0 else 0.25
        sv = -0.25 if s < 2 else 0.25
        for a in range(L):
            e = lit[a]
            g = g_of[e]
            side = 2e-3 if facing[e] > 0 else (-2e-3 if facing[e] < 0 else 0.0)
            a0 = su * hu[g]
            a1 = sv * hv[g]
            ox = P[e, 0] + A[g, 0, 0] * a0 + A[g, 0, 1] * a1 + n[e, 0] * side
            oy = P[e, 1] + A[g, 1, 0] * a0 + A[g, 1, 1] * a1 + n[e, 1] * side
            oz = P[e, 2] + A[g, 2, 0] * a0 + A[g, 2, 1] * a1 + n[e, 2] * side
            dx = pos[0] - ox
            dy = pos[1] - oy
            dz = pos[2] - oz
            dd = math.sqrt(dx * dx + dy * dy + dz * dz)
            inv = 1.0 / max(dd, 1e-9)
            dx *= inv
            dy *= inv
            dz *= inv
            r = s * L + a
            rays[r, 0] = ox + dx * 1e-3
            rays[r, 1] = oy + dy * 1e-3
            rays[r, 2] = oz + dz * 1e-3
            rays[r, 3] = dx
            rays[r, 4] = dy
            rays[r, 5] = dz
            dist[r] = dd
