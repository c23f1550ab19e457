"""Procedural, tileable construction-site textures and their fast lookup.

Every material is a periodic RGB albedo tile (linear reflectance in [0, 1]) generated from the
site seed: spectral (FFT) noise is periodic by construction, so tiles repeat without seams; the
patterns (block courses, formwork panels, plywood sheets, spray marks) have the tile's period.
Tiles are stored with their mip-maps in one flat ``uint32`` atlas (RGBA8 packed) so a lookup is
a handful of integer gathers per pixel: :meth:`TextureAtlas.sample` picks the mip level from the
pixel footprint on the surface and samples bilinearly.

Texture coordinates are metres along a planar basis per triangle (see ``site.py``): each face is
mapped with its own tangent axes, which is what tri-planar mapping reduces to on flat faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: material names in id order; ``site.py`` refers to them by name
MATERIALS = (
    "floor_concrete",  # 0 trowelled slab: stains, low-mid texture
    "formwork_concrete",  # 1 columns, ceiling, some walls: panel joints and tie holes
    "blockwork",  # 2 CMU running bond with mortar joints: strong corners
    "plaster",  # 3 plain painted wall: almost no texture
    "plywood",  # 4 sheets with grain and joints
    "steel",  # 5 galvanised scaffold tube
    "rebar",  # 6 rusty ribbed bar
    "paint",  # 7 yellow floor marking over concrete
    "marked_concrete",  # 8 concrete with spray-paint survey marks
    "timber",  # 9 pallets, sleepers, scaffold boards
    "bags",  # 10 stacked cement bags
    "plastic",  # 11 blue drums, sheeting
    "insulation",  # 12 pink/green insulation boards
)
MATERIAL_ID = {n: i for i, n in enumerate(MATERIALS)}
#: physical size (u, v) of one tile in metres
TILE_M = {
    "floor_concrete": (2.0, 2.0), "formwork_concrete": (2.4, 2.4), "blockwork": (1.76, 1.72),
    "plaster": (2.0, 2.0), "plywood": (1.22, 2.44), "steel": (1.0, 1.0), "rebar": (0.5, 0.5),
    "paint": (2.0, 2.0), "marked_concrete": (2.4, 2.4), "timber": (1.2, 1.2), "bags": (1.0, 1.0),
    "plastic": (1.0, 1.0), "insulation": (1.2, 1.2),
}


def spectral_noise(n: int, rng: np.random.Generator, beta: float = 1.0, aniso: float = 1.0,
                   fmin: float = 1.0) -> np.ndarray:
    """(n, n) periodic noise with power spectrum ~ 1/f^(2 beta), zero mean, unit std.

    ``aniso`` > 1 stretches features along u (wood grain); ``fmin`` removes frequencies below it
    (cycles per tile).
    """
    fy = np.fft.fftfreq(n)[:, None] * n
    fx = np.fft.rfftfreq(n)[None, :] * n
    f = np.sqrt((fx / aniso) ** 2 + fy**2)
    amp = np.where(f >= fmin, 1.0 / np.maximum(f, 1e-9) ** beta, 0.0)
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    img = np.fft.irfft2(spec, s=(n, n))
    img -= img.mean()
    s = img.std()
    return (img / s if s > 0 else img).astype(np.float32)


def _smooth_lines(coord: np.ndarray, period: float, width: float) -> np.ndarray:
    """1 on lines of ``width`` every ``period`` (same units as coord), smooth edges; 0 elsewhere."""
    d = np.abs(((coord + period / 2) % period) - period / 2)
    return np.clip(1.5 - d / (width / 2), 0.0, 1.0)


def _dots(n: int, rng: np.random.Generator, count: int, radius_px: float) -> np.ndarray:
    """(n, n) periodic map of ``count`` soft round dots (bug holes, tie holes)."""
    out = np.zeros((n, n), np.float32)
    for _ in range(count):
        cx, cy = rng.uniform(0, n, 2)
        r = radius_px * rng.uniform(0.6, 1.4)
        w = int(np.ceil(1.5 * r)) + 1
        xs = np.arange(int(cx) - w, int(cx) + w + 2)
        ys = np.arange(int(cy) - w, int(cy) + w + 2)
        d = np.sqrt((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2)
        patch = np.clip(1.5 - d / r, 0, 1).astype(np.float32)
        iy, ix = np.ix_(ys % n, xs % n)
        out[iy, ix] = np.maximum(out[iy, ix], patch)
    return out


def _strokes(n: int, rng: np.random.Generator, count: int, width_px: float) -> np.ndarray:
    """(n, n) map of spray-paint strokes: crosses, lines, arrows and circles (not periodic near edges)."""
    import cv2

    img = np.zeros((n, n), np.uint8)
    for _ in range(count):
        kind = rng.integers(0, 4)
        c = rng.uniform(0.15 * n, 0.85 * n, 2).astype(int)
        s = int(rng.uniform(0.04, 0.12) * n)
        w = max(1, int(width_px * rng.uniform(0.7, 1.3)))
        if kind == 0:  # cross
            cv2.line(img, (int(c[0] - s), int(c[1] - s)), (int(c[0] + s), int(c[1] + s)), 255, w, cv2.LINE_AA)
            cv2.line(img, (int(c[0] - s), int(c[1] + s)), (int(c[0] + s), int(c[1] - s)), 255, w, cv2.LINE_AA)
        elif kind == 1:  # level line with ticks
            cv2.line(img, (int(c[0] - 2 * s), int(c[1])), (int(c[0] + 2 * s), int(c[1])), 255, w, cv2.LINE_AA)
            for k in range(-2, 3):
                cv2.line(img, (int(c[0] + k * s), int(c[1] - s // 3)), (int(c[0] + k * s), int(c[1] + s // 3)), 255, w,
                         cv2.LINE_AA)
        elif kind == 2:  # circle with centre mark
            cv2.circle(img, (int(c[0]), int(c[1])), s, 255, w, cv2.LINE_AA)
            cv2.circle(img, (int(c[0]), int(c[1])), max(2, s // 6), 255, -1, cv2.LINE_AA)
        else:  # arrow
            cv2.arrowedLine(img, (int(c[0] - s), int(c[1] + s)), (int(c[0] + s), int(c[1] - s)), 255, w, cv2.LINE_AA,
                            tipLength=0.3)
    return img.astype(np.float32) / 255.0


def _mix(base: np.ndarray, colour, mask: np.ndarray) -> np.ndarray:
    colour = np.asarray(colour, np.float32)
    return base * (1 - mask[..., None]) + colour * mask[..., None]


def make_tile(name: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, n, 3) float32 linear albedo tile of material ``name``."""
    su, sv = TILE_M[name]
    v_m, u_m = np.mgrid[0:n, 0:n].astype(np.float32)
    u_m *= su / n
    v_m *= sv / n
    grey = lambda g: np.repeat(g[..., None], 3, axis=2)  # noqa: E731

    def concrete(level: float, fine: float, blotch: float) -> np.ndarray:
        g = level + fine * spectral_noise(n, rng, 0.9) + blotch * spectral_noise(n, rng, 1.8)
        g -= 0.5 * level * _dots(n, rng, int(n * 0.12), n / 400)  # bug holes
        return grey(g) * np.array([1.0, 0.98, 0.94], np.float32)

    if name == "floor_concrete":
        t = concrete(0.32, 0.025, 0.05)
        t -= 0.06 * _dots(n, rng, 6, n / 12)[..., None] * np.array([1, 1, 1], np.float32)  # stains
    elif name == "formwork_concrete":
        t = concrete(0.42, 0.03, 0.04)
        joints = np.maximum(_smooth_lines(u_m, 1.2, 0.012), _smooth_lines(v_m, 0.6, 0.012))
        ties = np.zeros_like(u_m)
        for cu in (0.3, 0.9):
            for cv in (0.3,):
                du = np.abs(((u_m - cu + 0.6) % 1.2) - 0.6)
                dv = np.abs(((v_m - cv + 0.3) % 0.6) - 0.3)
                ties = np.maximum(ties, np.clip(1.5 - np.sqrt(du**2 + dv**2) / 0.012, 0, 1))
        t *= (1 - 0.45 * joints - 0.7 * ties)[..., None]
    elif name == "blockwork":
        course = np.floor(v_m / 0.215)
        uu = u_m + 0.22 * (course % 2)
        block_id = (np.floor(uu / 0.44) % 4 + 4 * (course % 8)).astype(int)
        shade = rng.uniform(-0.06, 0.06, 32).astype(np.float32)[block_id]
        mortar = np.maximum(_smooth_lines(v_m, 0.215, 0.01), _smooth_lines(uu, 0.44, 0.01))
        g = 0.40 + shade + 0.04 * spectral_noise(n, rng, 0.7)
        t = grey(g * (1 - mortar) + (0.55 + 0.03 * spectral_noise(n, rng, 1.0)) * mortar)
    elif name == "plaster":
        t = grey(0.62 + 0.006 * spectral_noise(n, rng, 1.5)) * np.array([1.0, 0.99, 0.96], np.float32)
    elif name == "plywood":
        grain = spectral_noise(n, rng, 1.2, aniso=12.0)
        knots = _dots(n, rng, 5, n / 80)
        g = 1.0 + 0.12 * grain - 0.35 * knots
        joints = np.maximum(_smooth_lines(u_m, 1.22, 0.006), _smooth_lines(v_m, 2.44, 0.006))
        t = grey(g * (1 - 0.6 * joints)) * np.array([0.62, 0.42, 0.22], np.float32)
    elif name == "steel":
        t = grey(0.5 + 0.04 * spectral_noise(n, rng, 1.0, aniso=4)) * np.array([0.95, 0.97, 1.0], np.float32)
    elif name == "rebar":
        ribs = _smooth_lines(v_m, 0.012, 0.004)
        g = 0.25 + 0.06 * spectral_noise(n, rng, 1.0) + 0.08 * ribs
        t = grey(g) * np.array([1.0, 0.6, 0.4], np.float32)
    elif name == "paint":
        wear = np.clip(0.5 + 0.6 * spectral_noise(n, rng, 1.0), 0, 1)
        base = concrete(0.32, 0.025, 0.04)
        t = _mix(base, (0.75, 0.55, 0.05), 0.85 * wear)
    elif name == "marked_concrete":
        base = concrete(0.40, 0.03, 0.05)
        red = _strokes(n, rng, 10, n / 250)
        blue = _strokes(n, rng, 5, n / 300)
        t = _mix(_mix(base, (0.65, 0.08, 0.05), red), (0.05, 0.15, 0.55), blue)
    elif name == "timber":
        grain = spectral_noise(n, rng, 1.3, aniso=10.0)
        boards = _smooth_lines(v_m, 0.15, 0.01)
        g = (0.9 + 0.15 * grain) * (1 - 0.5 * boards)
        t = grey(g) * np.array([0.6, 0.45, 0.3], np.float32)
    elif name == "bags":
        seams = np.maximum(_smooth_lines(u_m, 0.5, 0.02), _smooth_lines(v_m, 0.125, 0.015))
        print_ = (np.abs(((u_m + 0.25) % 0.5) - 0.25) < 0.08) & (np.abs(((v_m + 0.0625) % 0.125) - 0.0625) < 0.03)
        g = 0.75 + 0.03 * spectral_noise(n, rng, 1.0)
        t = grey(g * (1 - 0.3 * seams)) * np.array([0.95, 0.9, 0.78], np.float32)
        t = _mix(t, (0.6, 0.1, 0.08), print_.astype(np.float32) * 0.9)
    elif name == "plastic":
        t = grey(1.0 + 0.02 * spectral_noise(n, rng, 1.5)) * np.array([0.1, 0.22, 0.5], np.float32)
    elif name == "insulation":
        joints = _smooth_lines(v_m, 0.1, 0.004)
        t = grey(1.0 + 0.03 * spectral_noise(n, rng, 1.2) - 0.3 * joints) * np.array([0.8, 0.45, 0.5], np.float32)
    else:
        raise KeyError(name)
    return np.clip(t, 0.01, 0.95).astype(np.float32)


def _pack(rgb: np.ndarray) -> np.ndarray:
    """(n, n, 3) float [0, 1] -> (n*n,) uint32 RGBA8 (alpha 255), sRGB-free linear*255 rounding."""
    q = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint32)
    return (q[..., 0] | (q[..., 1] << 8) | (q[..., 2] << 16) | np.uint32(255 << 24)).reshape(-1)


def bilinear_rows(table: np.ndarray, idx: np.ndarray, stride, fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """Bilinear samples ``(P, C)`` from a texel table stored as rows ``(N, C)`` (texture atlas, light maps).

    ``idx``: flat row of each sample's top-left texel (modified in place); ``stride``: the row
    stride of its tile (per sample or one value); ``fx``, ``fy``: the fractional offsets in [0, 1).
    """
    fx = fx[:, None]
    top = np.take(table, idx, axis=0)
    top += (np.take(table, idx + 1, axis=0) - top) * fx
    idx += stride
    bot = np.take(table, idx, axis=0)
    bot += (np.take(table, idx + 1, axis=0) - bot) * fx
    bot -= top
    bot *= fy[:, None]
    top += bot
    return top


@dataclass
class TextureAtlas:
    """All material tiles with mip-maps in one flat atlas; ``sample`` is the per-pixel lookup."""

    atlas: np.ndarray  # (N,) uint32 packed RGBA8 (linear albedo * 255)
    base: np.ndarray  # (M, L) int64 offset of material m, level l in the atlas
    size: int  # level-0 tile size in texels
    levels: int
    tile_m: np.ndarray  # (M, 2) tile size in metres (u, v)
    mean_albedo: np.ndarray  # (M, 3) float32

    @staticmethod
    def build(seed: int, size: int = 512, levels: int = 6) -> "TextureAtlas":
        import cv2

        parts, base, means, tiles = [], np.zeros((len(MATERIALS), levels), np.int64), [], []
        offset = 0
        for m, name in enumerate(MATERIALS):
            rng = np.random.default_rng([seed, 7919, m])
            tile = make_tile(name, size, rng)
            means.append(tile.reshape(-1, 3).mean(0))
            tiles.append(TILE_M[name])
            lvl = tile
            for li in range(levels):
                base[m, li] = offset
                packed = _pack(lvl)
                parts.append(packed)
                offset += packed.size
                if li + 1 < levels:
                    lvl = cv2.resize(lvl, (lvl.shape[1] // 2, lvl.shape[0] // 2), interpolation=cv2.INTER_AREA)
        return TextureAtlas(np.concatenate(parts), base, size, levels, np.asarray(tiles, np.float32),
                            np.asarray(means, np.float32))

    def sample(self, mat: np.ndarray, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Bilinear, mip-mapped albedo lookup (tiles wrap around).

        Args:
            mat: (P,) material ids.
            u_m, v_m: (P,) texture coordinates in metres.
            footprint_m: (P,) size of the pixel on the surface in metres (picks the mip level).

        Returns:
            (P, 3) float32 linear albedo.
        """
        atlas, base, stride, inv_tile = self.padded
        mat = mat.astype(np.int32, copy=False)
        inv_u = np.take(inv_tile[:, 0], mat)
        inv_v = np.take(inv_tile[:, 1], mat)
        # mip level: log2(footprint / texel) rounded slightly down (sharper), clamped
        ratio = footprint_m * inv_u
        ratio *= np.float32(self.size * 1.23)
        np.maximum(ratio, np.float32(1.0), out=ratio)
        lvl = np.frexp(ratio)[1]  # floor(log2(ratio * 1.23)) + 1
        lvl -= 1
        np.minimum(lvl, self.levels - 1, out=lvl)
        lvl = lvl.astype(np.int32, copy=False)
        ml = mat * np.int32(self.levels)
        ml += lvl
        nf = np.take(self._nf, ml)
        st = np.take(stride, ml)
        # x in [0.5, n + 0.5): padded texel x0 in [0, n] holds tile texel x0 - 1 (wrapped), x0 + 1 <= n + 1
        x = u_m * inv_u
        x -= np.floor(x)
        x *= nf
        x += np.float32(0.5)
        y = v_m * inv_v
        y -= np.floor(y)
        y *= nf
        y += np.float32(0.5)
        x0 = x.astype(np.int32)
        y0 = y.astype(np.int32)
        x -= x0
        y -= y0
        idx = np.take(base, ml)
        idx += y0 * st
        idx += x0
        return bilinear_rows(atlas, idx, st, x, y)

    @property
    def padded(self):
        """(atlas (N, 3) float32, base (M * L,) int32, stride (M * L,) int32, 1 / tile size (M, 2) float32).

        Every mip level of every tile stored with a one-texel wrapped border, so a bilinear lookup
        needs no modulo: level l of material m starts at ``base[m * L + l]``, rows ``stride`` long.
        """
        if getattr(self, "_padded", None) is None:
            a = self.atlas_f32
            parts, base, stride, nfs = [], [], [], []
            off = 0
            for m in range(self.base.shape[0]):
                for li in range(self.levels):
                    n = self.size >> li
                    tile = a[self.base[m, li]:self.base[m, li] + n * n].reshape(n, n, 3)
                    pad = np.pad(tile, ((1, 1), (1, 1), (0, 0)), mode="wrap")
                    parts.append(pad.reshape(-1, 3))
                    base.append(off)
                    stride.append(n + 2)
                    nfs.append(n)
                    off += pad.shape[0] * pad.shape[1]
            self._nf = np.asarray(nfs, np.float32)
            self._padded = (np.ascontiguousarray(np.concatenate(parts)), np.asarray(base, np.int32),
                            np.asarray(stride, np.int32), (1.0 / self.tile_m).astype(np.float32))
        return self._padded

    @property
    def padded_u8(self) -> np.ndarray:
        """(N, 4) uint8 RGBA: the texels of :attr:`padded` as stored (albedo * 255), same layout.

        ``padded[0] == padded_u8[:, :3] * float32(1 / 255)`` exactly; the compiled renderer reads
        this (a quarter of the memory traffic) and scales in the same float32 operation.
        """
        if getattr(self, "_padded_u8", None) is None:
            a = self.atlas.view(np.uint8).reshape(-1, 4)
            parts = []
            for m in range(self.base.shape[0]):
                for li in range(self.levels):
                    n = self.size >> li
                    tile = a[self.base[m, li]:self.base[m, li] + n * n].reshape(n, n, 4)
                    parts.append(np.pad(tile, ((1, 1), (1, 1), (0, 0)), mode="wrap").reshape(-1, 4))
            self._padded_u8 = np.ascontiguousarray(np.concatenate(parts))
        return self._padded_u8

    @property
    def base32(self) -> np.ndarray:
        return self.base

    @property
    def atlas_f32(self) -> np.ndarray:
        """(N, 3) float32 linear albedo (unpacked once and cached)."""
        if getattr(self, "_f32", None) is None:
            self._f32 = self.atlas.view(np.uint8).reshape(-1, 4)[:, :3].astype(np.float32) * np.float32(1 / 255.0)
        return self._f32
