"""A procedural interior of a building under construction, repeatable from a seed.

World frame: metres, x east, y north, z up, floor at z = 0. The layout (default 18 m x 12 m,
3.2 m storey height) has two bays separated by a blockwork partition at x = ``partition_x`` with
two door openings; the robot loop (``path.py``) leaves the lit west bay through the south door,
turns in the dark east bay and comes back through the north door, so every loop passes lit and
unlit zones and revisits its start. Around it, placed from the seed: concrete columns, outer walls
(blockwork, formwork concrete, plain plaster) with window and door openings, a stair flight and a
ramp, a scaffold tower, rebar (a mat on sleepers and starter bars), stacked blocks, plywood,
cement bags, insulation, drums, floor markings and spray-paint survey marks, and a free-standing
"moved wall" in the east bay that ``moved_wall_offset_m`` shifts along +y (a second visit).

Geometry is a triangle soup of boxes and prisms with a material id and a planar texture basis per
triangle (the texture coordinate of a hit point ``p`` is ``(p . tri_u + tri_uv0[0], p . tri_v +
tri_uv0[1])`` in metres), which is what tri-planar mapping reduces to on flat faces.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .textures import MATERIAL_ID, MATERIALS

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Lamp:
    """A work lamp: a spot (``cos_outer`` > -1) or point light with inverse-square fall-off.

    Irradiance at a point at distance d: ``intensity * spot * max(0, n.l) / d^2 * window(d)``
    with ``window = clip(1 - (d / range_m)^4, 0, 1)^2`` (a smooth cut-off so far zones stay dark).
    """

    position: tuple[float, float, float]
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)  # spot axis (unit)
    cos_inner: float = 0.8  # full intensity inside this cone (cosine of half angle)
    cos_outer: float = 0.5  # zero outside this cone; -1 = point light
    intensity: tuple[float, float, float] = (36.0, 33.5, 28.8)  # linear RGB, warm white
    range_m: float = 9.0
    flicker_phase: float = 0.0


@dataclass(frozen=True)
class SiteConfig:
    """Parameters of the procedural site (everything not given here comes from ``seed``)."""

    seed: int = 0  # layout, clutter, textures
    size: tuple[float, float] = (18.0, 12.0)  # hall extent x, y in metres (>= 14 x 10)
    height: float = 3.2  # storey height (floor to ceiling), metres
    partition_x: float = 9.0  # x of the partition between the lit (west) and dark (east) bay
    lamps: int = 3  # work lamps in the lit bay (1-6); the dark bay gets one weak far lamp when >= 3
    lamp_power: float = 1.0  # multiplier on every lamp's intensity
    ambient: float = 0.02  # uniform ambient irradiance (linear units; dark zones live on this)
    flicker: float = 0.0  # relative amplitude of 100 Hz lamp flicker sampled at frame times (0-0.5)
    clutter: int = 24  # number of clutter items (boxes, drums, bags...)
    moved_wall_offset_m: float = 0.0  # shift of the east-bay free-standing wall along +y (second visit)
    texture_size: int = 512  # texels per tile side (level 0)

    def validate(self) -> None:
        if self.size[0] < 14 or self.size[1] < 10:
            raise ValueError(f"site size must be at least 14 x 10 m, got {self.size}")
        if not 2.5 <= self.height <= 6:
            raise ValueError(f"height must be 2.5-6 m, got {self.height}")
        if not 6 <= self.partition_x <= self.size[0] - 6:
            raise ValueError("partition_x must leave 6 m on both sides")
        if not 0 <= self.lamps <= 6:
            raise ValueError(f"lamps must be 0-6, got {self.lamps}")
        if self.ambient < 0 or self.lamp_power < 0:
            raise ValueError("ambient and lamp_power must be >= 0")
        if not 0 <= self.flicker <= 0.5:
            raise ValueError(f"flicker must be in [0, 0.5], got {self.flicker}")
        if abs(self.moved_wall_offset_m) > 1.0:
            raise ValueError("moved_wall_offset_m must be within +-1 m")
        if self.texture_size not in (128, 256, 512, 1024):
            raise ValueError("texture_size must be 128, 256, 512 or 1024")


class MeshBuilder:
    """Accumulates boxes/prisms as triangles with material ids, planar texture bases and part tags."""

    def __init__(self, rng: np.random.Generator, floor_z: float | None = None, ceiling_z: float | None = None):
        self.rng = rng
        # faces lying on the floor or against the ceiling can never be seen: not added (keeps the
        # ground-truth mesh to surfaces a camera inside can observe)
        self.floor_z = floor_z
        self.ceiling_z = ceiling_z
        self.V: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.tu: list[np.ndarray] = []
        self.tv: list[np.ndarray] = []
        self.uv0: list[np.ndarray] = []
        self.part: list[np.ndarray] = []
        self.part_names: list[str] = []
        self.nv = 0

    def _part_id(self, part: str) -> int:
        if part not in self.part_names:
            self.part_names.append(part)
        return self.part_names.index(part)

    def quad(self, corners: np.ndarray, material: str, part: str, u_axis: np.ndarray, v_axis: np.ndarray,
             uv0: np.ndarray | None = None) -> None:
        """Add a quad (4, 3) counter-clockwise seen from its front (normal = right-hand rule)."""
        c = np.asarray(corners, np.float64)
        self.V.append(c)
        self.F.append(np.array([[0, 1, 2], [0, 2, 3]]) + self.nv)
        self.nv += 4
        uv0 = self.rng.uniform(0, 10, 2) if uv0 is None else uv0
        for _ in range(2):
            self.mat.append(np.array([MATERIAL_ID[material]]))
            self.tu.append(np.asarray(u_axis, np.float64)[None])
            self.tv.append(np.asarray(v_axis, np.float64)[None])
            self.uv0.append(np.asarray(uv0, np.float64)[None])
            self.part.append(np.array([self._part_id(part)]))

    def box(self, lo, hi, material: str, part: str = "clutter", R: np.ndarray | None = None,
            centre: np.ndarray | None = None, faces: str = "xXyYzZ", mats: dict | None = None,
            skip: str = "") -> None:
        """Axis-aligned box [lo, hi], optionally rotated by R about ``centre`` (default: its centre).

        ``faces`` chooses which of -x +x -y +y -z +z faces to add (as letters x X y Y z Z), ``skip``
        removes some; ``mats`` overrides the material per face letter. A bottom face on the floor
        and a top face against the ceiling are left out (never visible) unless the box is tilted.
        """
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        if np.any(hi - lo <= 0):
            return
        upright = R is None or abs(np.asarray(R)[2, 2] - 1.0) < 1e-12
        if upright and self.floor_z is not None and lo[2] <= self.floor_z + 1e-9:
            skip += "z"
        if upright and self.ceiling_z is not None and hi[2] >= self.ceiling_z - 1e-9:
            skip += "Z"
        faces = "".join(f for f in faces if f not in skip)
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        ex, ey, ez = np.eye(3)
        spec = {
            "x": ([[x0, y0, z0], [x0, y0, z1], [x0, y1, z1], [x0, y1, z0]], -ey, ez),
            "X": ([[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]], ey, ez),
            "y": ([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]], ex, ez),
            "Y": ([[x0, y1, z0], [x0, y1, z1], [x1, y1, z1], [x1, y1, z0]], -ex, ez),
            "z": ([[x0, y0, z0], [x0, y1, z0], [x1, y1, z0], [x1, y0, z0]], ex, -ey),
            "Z": ([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], ex, ey),
        }
        if R is not None:
            R = np.asarray(R, np.float64)
            centre = (lo + hi) / 2 if centre is None else np.asarray(centre, np.float64)
        uv0 = self.rng.uniform(0, 10, 2)
        for letter in faces:
            corners, ua, va = spec[letter]
            corners = np.asarray(corners, np.float64)
            if R is not None:
                corners = (corners - centre) @ R.T + centre
                ua, va = R @ ua, R @ va
            m = (mats or {}).get(letter, material)
            self.quad(corners, m, part, ua, va, uv0)

    def prism(self, p0, p1, radius: float, material: str, part: str, sides: int = 8) -> None:
        """Closed n-sided prism (a tube, pole or drum) from ``p0`` to ``p1``."""
        p0 = np.asarray(p0, np.float64)
        p1 = np.asarray(p1, np.float64)
        axis = p1 - p0
        length = np.linalg.norm(axis)
        if length <= 0:
            return
        a = axis / length
        ref = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(a, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        ang = np.linspace(0, 2 * np.pi, sides + 1)[:-1]
        ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2  # (S, 3)
        uv0 = self.rng.uniform(0, 10, 2)
        for k in range(sides):
            r0, r1 = ring[k] * radius, ring[(k + 1) % sides] * radius
            corners = np.array([p0 + r0, p0 + r1, p1 + r1, p1 + r0])
            t = r1 - r0
            t /= np.linalg.norm(t)
            self.quad(corners, material, part, t, a, uv0 + np.array([k * 2 * np.pi * radius / sides, 0]))
        for end, sgn in ((p0, -1), (p1, 1)):
            cap_z = a[2] * sgn  # +1: cap faces up, -1: faces down
            if self.floor_z is not None and cap_z < -0.999 and end[2] <= self.floor_z + 1e-9:
                continue  # standing on the floor: never seen
            if self.ceiling_z is not None and cap_z > 0.999 and end[2] >= self.ceiling_z - 1e-9:
                continue
            c = end + ring * radius
            order = range(sides) if sgn > 0 else range(sides - 1, -1, -1)
            pts = c[list(order)]
            for k in range(1, sides - 1):  # fan as degenerate quads: (0, k, k+1, k+1)
                quad = np.array([pts[0], pts[k], pts[k + 1], pts[k + 1]])
                self.quad(quad, material, part, e1, e2, uv0)

    def build(self):
        V = np.concatenate(self.V)
        F = np.concatenate(self.F).astype(np.int32)
        return (V, F, np.concatenate(self.mat).astype(np.int16), np.concatenate(self.tu), np.concatenate(self.tv),
                np.concatenate(self.uv0), np.concatenate(self.part).astype(np.int16), list(self.part_names))


@dataclass
class Site:
    """The generated site: triangle mesh with per-triangle material/texture basis, lamps, loop."""

    config: SiteConfig
    vertices: np.ndarray  # (V, 3) float64 metres
    triangles: np.ndarray  # (T, 3) int32
    tri_material: np.ndarray  # (T,) int16 index into textures.MATERIALS
    tri_u: np.ndarray  # (T, 3) texture u axis (metres of u per metre along it)
    tri_v: np.ndarray  # (T, 3)
    tri_uv0: np.ndarray  # (T, 2) texture offset, metres
    tri_part: np.ndarray  # (T,) int16 index into ``part_names``
    part_names: list[str]
    lamps: list[Lamp]
    loop_xy: np.ndarray  # (K, 2) waypoints of the robot loop (closed; see path.py)
    moved_wall_box: tuple[tuple[float, float, float], tuple[float, float, float]]  # (lo, hi) after the offset
    extras: dict = field(default_factory=dict)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)

    def part_triangles(self, part: str) -> np.ndarray:
        """Indices of the triangles of a named part (e.g. ``"moved_wall"``)."""
        if part not in self.part_names:
            return np.zeros(0, np.int64)
        return np.flatnonzero(self.tri_part == self.part_names.index(part))

    def triangle_normals(self) -> np.ndarray:
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(ln > 0, ln, 1.0)

    def valid_triangles(self) -> np.ndarray:
        """Mask of non-degenerate triangles (the prism end-cap fans contain degenerate ones)."""
        v = self.vertices[self.triangles]
        return np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1) > 1e-12

    def to_open3d(self, colours: bool = True):
        """Legacy ``open3d.geometry.TriangleMesh`` (vertices not shared between faces)."""
        import open3d as o3d

        keep = self.valid_triangles()
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                      o3d.utility.Vector3iVector(self.triangles[keep]))
        if colours:
            from .textures import TextureAtlas

            atlas = TextureAtlas.build(self.config.seed, size=64, levels=1)
            col = np.zeros((len(self.vertices), 3))
            col[self.triangles.reshape(-1)] = np.repeat(atlas.mean_albedo[self.tri_material], 3, axis=0)
            srgb = np.clip(col, 0, 1) ** (1 / 2.2)
            m.vertex_colors = o3d.utility.Vector3dVector(srgb)
        m.compute_triangle_normals()
        return m

    def write_mesh(self, path: str | Path) -> Path:
        """Write the ground-truth mesh as PLY (vertex colours = mean albedo, sRGB), atomically."""
        import open3d as o3d

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp" + path.suffix)
        mesh = self.to_open3d()
        mesh.remove_duplicated_vertices()
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise OSError(f"could not write {tmp}")
        tmp.replace(path)
        return path


# --------------------------------------------------------------------------------------------
# layout
# --------------------------------------------------------------------------------------------


def _wall_x(b: MeshBuilder, x0: float, x1: float, y0: float, y1: float, h: float, material: str, part: str,
            openings: list[tuple[float, float, float, float]] = (), inner_mats: dict | None = None,
            skip: str = "") -> None:
    """A wall along x from x0 to x1, thickness [y0, y1], with openings (x_start, x_end, z_bottom, z_top).

    ``skip``: faces never seen (the outside face of an outer wall)."""
    cuts = sorted(openings)
    x = x0
    ends = "x" if skip else ""  # an outer wall's own ends stick out of the building
    for ox0, ox1, oz0, oz1 in cuts:
        b.box((x, y0, 0), (ox0, y1, h), material, part, mats=inner_mats, skip=skip + ends)
        ends = ""
        if oz0 > 0:
            b.box((ox0, y0, 0), (ox1, y1, oz0), material, part, mats=inner_mats, skip=skip)
        if oz1 < h:
            b.box((ox0, y0, oz1), (ox1, y1, h), material, part, mats=inner_mats, skip=skip)
        x = ox1
    b.box((x, y0, 0), (x1, y1, h), material, part, mats=inner_mats, skip=skip + ends + ("X" if skip else ""))


def _wall_y(b: MeshBuilder, y0: float, y1: float, x0: float, x1: float, h: float, material: str, part: str,
            openings: list[tuple[float, float, float, float]] = (), inner_mats: dict | None = None,
            skip: str = "") -> None:
    """A wall along y from y0 to y1, thickness [x0, x1], with openings (y_start, y_end, z_bottom, z_top)."""
    y = y0
    for oy0, oy1, oz0, oz1 in sorted(openings):
        b.box((x0, y, 0), (x1, oy0, h), material, part, mats=inner_mats, skip=skip)
        if oz0 > 0:
            b.box((x0, oy0, 0), (x1, oy1, oz0), material, part, mats=inner_mats, skip=skip)
        if oz1 < h:
            b.box((x0, oy0, oz1), (x1, oy1, h), material, part, mats=inner_mats, skip=skip)
        y = oy1
    b.box((x0, y, 0), (x1, y1, h), material, part, mats=inner_mats, skip=skip)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _seg_dist(p: np.ndarray, poly: np.ndarray) -> float:
    """Distance from point (2,) to a closed polyline (K, 2)."""
    a = poly
    bq = np.roll(poly, -1, axis=0)
    ab = bq - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    d = a + t[:, None] * ab - p
    return float(np.sqrt((d**2).sum(1)).min())


DOOR_Y = (4.8, 6.6)  # y of the partition's south and north door centres
DOOR_HALF_WIDTH = 0.6


def loop_waypoints(cfg: SiteConfig) -> np.ndarray:
    """Waypoints (K, 2) of the closed robot loop (counter-clockwise): a stadium through both doors.

    East through the south door, a 0.9 m radius turn in the dark bay, west through the north door,
    a turn in the lit bay: about 7.7 m per lap.
    """
    px = cfg.partition_x
    ys, yn = DOOR_Y
    r = (yn - ys) / 2
    ym = (ys + yn) / 2
    half = 0.5  # half length of the straights
    pts = [[px - half + 0.25 * k, ys] for k in range(5)]
    a = np.linspace(-np.pi / 2, np.pi / 2, 9)[1:-1]
    pts += [[px + half + r * np.cos(t), ym + r * np.sin(t)] for t in a]
    pts += [[px + half - 0.25 * k, yn] for k in range(5)]
    pts += [[px - half - r * np.cos(t), ym - r * np.sin(t)] for t in a]
    return np.asarray(pts, np.float64)


def make_site(seed: int = 0, moved_wall_offset_m: float = 0.0, config: SiteConfig | None = None, **changes) -> Site:
    """Generate the site for ``seed`` (``config`` and keyword changes override :class:`SiteConfig`).

    ``make_site(seed, moved_wall_offset_m=0.1)`` is the same site with the east-bay free-standing
    wall moved 10 cm along +y (everything else identical, textures included).
    """
    from dataclasses import replace

    cfg = config or SiteConfig()
    cfg = replace(cfg, seed=seed, moved_wall_offset_m=moved_wall_offset_m, **changes)
    cfg.validate()
    rng = np.random.default_rng([cfg.seed, 1])
    L, W = cfg.size
    H = cfg.height
    b = MeshBuilder(np.random.default_rng([cfg.seed, 2]), floor_z=0.0, ceiling_z=H)
    px = cfg.partition_x
    t = 0.25  # outer wall thickness
    loop = loop_waypoints(cfg)

    # slabs
    b.box((-t, -t, -0.25), (L + t, W + t, 0.0), "floor_concrete", "floor", faces="Z")
    b.box((-t, -t, H), (L + t, W + t, H + 0.25), "formwork_concrete", "ceiling", faces="z")
    # outer walls: south blockwork with windows, north plaster with a door, west blockwork, east formwork with windows
    win = []
    for x in np.arange(2.0, L - 2.0, 3.5):
        win.append((x, x + 1.6, 0.9, 2.2))
    _wall_x(b, -t, L + t, -t, 0.0, H, "blockwork", "wall_south", win, skip="y")
    _wall_x(b, -t, L + t, W, W + t, H, "plaster", "wall_north", [(px + 3.0, px + 4.2, 0.0, 2.2)], skip="Y")
    _wall_y(b, 0.0, W, -t, 0.0, H, "blockwork", "wall_west", [(W / 2 - 1.0, W / 2 + 1.0, 1.0, 2.2)], skip="x")
    _wall_y(b, 0.0, W, L, L + t, H, "formwork_concrete", "wall_east",
            [(y, y + 1.4, 0.9, 2.2) for y in np.arange(2.0, W - 2.0, 3.2)], skip="X")

    # partition between the bays, with the two doors the loop uses; east face spray-marked
    ys, yn = DOOR_Y
    dw = DOOR_HALF_WIDTH
    _wall_y(b, 0.0, W, px - 0.1, px + 0.1, H, "blockwork", "partition",
            [(ys - dw, ys + dw, 0.0, 2.3), (yn - dw, yn + dw, 0.0, 2.3)], inner_mats={"X": "marked_concrete"})

    # moved wall: free-standing blockwork wall in the east bay, facing the loop's north-east turn
    mw_lo = np.array([px + 1.2, 9.0 + cfg.moved_wall_offset_m, 0.0])
    mw_hi = np.array([px + 4.6, 9.2 + cfg.moved_wall_offset_m, 2.4])
    b.box(mw_lo, mw_hi, "blockwork", "moved_wall", mats={"y": "marked_concrete"})

    # columns on a grid (skipping any too close to the loop or inside walls)
    for cx in np.arange(3.0, L - 1.0, 4.5):
        for cy in np.arange(2.5, W - 1.0, 4.0):
            c = np.array([cx, cy]) + rng.uniform(-0.3, 0.3, 2)
            if abs(c[0] - px) < 0.8 or _seg_dist(c, loop) < 1.0:
                continue
            b.box((c[0] - 0.2, c[1] - 0.2, 0.0), (c[0] + 0.2, c[1] + 0.2, H), "formwork_concrete", "column")

    # stairs up the west wall (north end) and a ramp in the east bay (south end)
    sx, sy = 0.0, W - 4.5
    for k in range(12):
        b.box((sx, sy + 0.28 * k, 0.0), (sx + 1.1, sy + 0.28 * (k + 1), 0.18 * (k + 1)), "formwork_concrete", "stairs")
    ramp_len, ramp_rise = 4.0, 0.6
    ang = np.arctan2(ramp_rise, ramp_len)
    Ry = np.array([[np.cos(ang), 0, -np.sin(ang)], [0, 1, 0], [np.sin(ang), 0, np.cos(ang)]])
    rc = np.array([L - 3.0, 1.4, ramp_rise / 2 - 0.1])
    b.box(rc - [ramp_len / 2 + 0.1, 0.8, 0.12], rc + [ramp_len / 2 + 0.1, 0.8, 0.12], "floor_concrete", "ramp", R=Ry,
          centre=rc)
    b.box((L - 1.0, 0.6, 0.0), (L - 0.2, 2.2, ramp_rise), "formwork_concrete", "ramp")  # landing

    # scaffold tower against the south wall of the west bay
    sx0, sy0 = 2.0 + rng.uniform(0, 1.5), 0.5
    pw, pd = 2.5, 1.2
    for dx in (0, pw):
        for dy in (0, pd):
            b.prism((sx0 + dx, sy0 + dy, 0.0), (sx0 + dx, sy0 + dy, 2.9), 0.024, "steel", "scaffold")
    for z in (0.15, 1.0, 2.0):
        for dy in (0, pd):
            b.prism((sx0, sy0 + dy, z), (sx0 + pw, sy0 + dy, z), 0.024, "steel", "scaffold")
        for dx in (0, pw):
            b.prism((sx0 + dx, sy0, z + 0.05), (sx0 + dx, sy0 + pd, z + 0.05), 0.024, "steel", "scaffold")
    b.prism((sx0, sy0 + pd, 0.15), (sx0 + pw, sy0 + pd, 2.0), 0.024, "steel", "scaffold")  # diagonal brace
    for k in range(5):
        b.box((sx0, sy0 + 0.05 + k * 0.225, 2.05), (sx0 + pw, sy0 + 0.27 + k * 0.225, 2.1), "timber", "scaffold")

    # rebar: a mat on timber sleepers in the east bay and starter bars from a plinth in the west bay
    mx, my = px + 3.5, 3.2
    for k in range(3):
        b.box((mx, my + 0.9 * k, 0.0), (mx + 3.0, my + 0.9 * k + 0.1, 0.08), "timber", "rebar")
    for k in range(14):
        b.prism((mx + 0.1 + 0.2 * k, my - 0.1, 0.1), (mx + 0.1 + 0.2 * k, my + 1.9, 0.1), 0.008, "rebar", "rebar", 6)
    for k in range(10):
        b.prism((mx, my + 0.2 * k, 0.12), (mx + 3.0, my + 0.2 * k, 0.12), 0.008, "rebar", "rebar", 6)
    plx, ply = px - 4.0, 8.6
    b.box((plx, ply, 0.0), (plx + 2.0, ply + 0.5, 0.4), "formwork_concrete", "rebar")
    for k in range(8):
        for j in range(2):
            b.prism((plx + 0.15 + 0.24 * k, ply + 0.12 + 0.26 * j, 0.4), (plx + 0.15 + 0.24 * k, ply + 0.12 + 0.26 * j, 1.3),
                    0.008, "rebar", "rebar", 6)

    # floor markings: a yellow walkway edge line beside the loop, setting-out crosses
    for y in (ys - 1.15, yn + 1.15):
        b.box((px - 3.5, y - 0.05, 0.0), (px + 3.5, y + 0.05, 0.002), "paint", "marking", faces="Z")
    for k in range(6):
        c = rng.uniform([1.0, 1.0], [L - 1.0, W - 1.0])
        b.box((c[0] - 0.3, c[1] - 0.03, 0.0), (c[0] + 0.3, c[1] + 0.03, 0.002), "paint", "marking", faces="Z")
        b.box((c[0] - 0.03, c[1] - 0.3, 0.0), (c[0] + 0.03, c[1] + 0.3, 0.002), "paint", "marking", faces="Z")

    # stacked materials and clutter, kept off the loop, the doors and the walls
    kinds = ["blocks", "plywood", "bags", "insulation", "drum", "crate", "pallet"]
    placed = 0
    tries = 0
    occupied: list[tuple[np.ndarray, float]] = []
    while placed < cfg.clutter and tries < 400:
        tries += 1
        kind = kinds[int(rng.integers(0, len(kinds)))]
        c = rng.uniform([0.8, 0.8], [L - 0.8, W - 0.8])
        r = {"plywood": 1.37, "blocks": 0.8, "bags": 0.8, "insulation": 0.85, "drum": 0.95, "crate": 0.6,
             "pallet": 0.75}[kind]  # footprint radius
        if (_seg_dist(c, loop) < 1.0 + r or abs(c[0] - px) < 0.4 + r
                or any(np.linalg.norm(c - o) < r + ro for o, ro in occupied)):
            continue
        if c[0] < 1.6 and c[1] > W - 5.0:  # stairs
            continue
        if sx0 - 0.5 < c[0] < sx0 + pw + 0.5 and c[1] < sy0 + pd + 0.6:  # scaffold
            continue
        if mx - 0.5 < c[0] < mx + 3.5 and my - 0.5 < c[1] < my + 2.3:  # rebar mat
            continue
        if mw_lo[0] - 0.6 < c[0] < mw_hi[0] + 0.6 and 8.4 < c[1] < 9.9:  # moved wall (and its shifted place)
            continue
        yaw = rng.uniform(-0.4, 0.4) + (np.pi / 2 if rng.random() < 0.5 else 0)
        R = _rot_z(yaw)
        if kind == "blocks":  # pallet of concrete blocks
            b.box((c[0] - 0.6, c[1] - 0.5, 0), (c[0] + 0.6, c[1] + 0.5, 0.14), "timber", "stack", R=R,
                  centre=(c[0], c[1], 0))
            b.box((c[0] - 0.55, c[1] - 0.45, 0.14), (c[0] + 0.55, c[1] + 0.45, 0.14 + 0.215 * rng.integers(2, 5)),
                  "blockwork", "stack", R=R, centre=(c[0], c[1], 0))
        elif kind == "plywood":
            hgt = rng.uniform(0.3, 0.9)
            b.box((c[0] - 1.22, c[1] - 0.61, 0), (c[0] + 1.22, c[1] + 0.61, hgt), "plywood", "stack", R=R,
                  centre=(c[0], c[1], 0))
        elif kind == "bags":
            b.box((c[0] - 0.6, c[1] - 0.5, 0), (c[0] + 0.6, c[1] + 0.5, 0.14), "timber", "stack", R=R,
                  centre=(c[0], c[1], 0))
            b.box((c[0] - 0.5, c[1] - 0.4, 0.14), (c[0] + 0.5, c[1] + 0.4, 0.14 + 0.125 * rng.integers(3, 8)), "bags",
                  "stack", R=R, centre=(c[0], c[1], 0))
        elif kind == "insulation":
            b.box((c[0] - 0.6, c[1] - 0.6, 0), (c[0] + 0.6, c[1] + 0.6, rng.uniform(0.5, 1.2)), "insulation", "stack",
                  R=R, centre=(c[0], c[1], 0))
        elif kind == "drum":
            for k in range(int(rng.integers(1, 4))):
                o = c + 0.62 * np.array([np.cos(yaw + k * 2.1), np.sin(yaw + k * 2.1)]) * (k > 0)
                b.prism((o[0], o[1], 0.0), (o[0], o[1], 0.88), 0.29, "plastic", "clutter", 12)
        elif kind == "crate":
            s = rng.uniform(0.4, 0.8)
            b.box((c[0] - s / 2, c[1] - s / 2, 0), (c[0] + s / 2, c[1] + s / 2, s), "plywood", "clutter", R=R,
                  centre=(c[0], c[1], 0))
            s2 = s * rng.uniform(0.5, 0.8)
            b.box((c[0] - s2 / 2, c[1] - s2 / 2, s), (c[0] + s2 / 2, c[1] + s2 / 2, s + s2), "timber", "clutter", R=R,
                  centre=(c[0], c[1], 0))
        else:  # stack of pallets
            for k in range(int(rng.integers(2, 7))):
                b.box((c[0] - 0.6, c[1] - 0.4, 0.14 * k), (c[0] + 0.6, c[1] + 0.4, 0.14 * k + 0.12), "timber", "clutter",
                      R=R, centre=(c[0], c[1], 0))
        occupied.append((c, r))
        placed += 1

    # lamps: tripod floodlights in the west bay aimed at the loop's lit half, one weak far lamp in the east bay
    lamps = []
    P = cfg.lamp_power
    anchors = [(px - 1.8, 2.4), (px - 4.2, 8.4), (px - 5.0, 4.0), (2.5, 10.5), (px - 1.5, 10.0), (1.5, 1.5)]
    for k in range(min(cfg.lamps, len(anchors))):
        a = np.array(anchors[k]) + rng.uniform(-0.3, 0.3, 2)
        pos = np.array([a[0], a[1], rng.uniform(1.9, 2.4)])
        target = np.array([px - 1.2 + rng.uniform(-1.2, 0.8), 5.7 + rng.uniform(-1.0, 1.0), 0.6])
        d = target - pos
        d /= np.linalg.norm(d)
        warm = np.array([1.0, 0.93, 0.8]) * rng.uniform(30.0, 45.0) * P
        lamps.append(Lamp(tuple(pos), tuple(d), 0.75, 0.35, tuple(warm), 9.0, float(rng.uniform(0, 2 * np.pi))))
    if cfg.lamps >= 3:  # a distant weak lamp in the far east corner: a faint gradient in the dark bay
        pos = np.array([L - 1.0, W - 1.0, 2.6])
        d = np.array([-0.6, -0.6, -0.5])
        d /= np.linalg.norm(d)
        lamps.append(Lamp(tuple(pos), tuple(d), 0.85, 0.5, tuple(np.array([1.0, 0.95, 0.85]) * 5.0 * P), 6.0,
                          float(rng.uniform(0, 2 * np.pi))))

    V, F, mat, tu, tv, uv0, part, names = b.build()
    site = Site(cfg, V, F, mat, tu, tv, uv0, part, names, lamps, loop,
                (tuple(mw_lo.tolist()), tuple(mw_hi.tolist())))
    log.debug("site seed %d: %d triangles, %d lamps", cfg.seed, len(F), len(lamps))
    return site


__all__ = ["Lamp", "SiteConfig", "Site", "make_site", "loop_waypoints", "MATERIALS"]
