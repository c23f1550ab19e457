"""Top-down orthographic plan of a mesh (``plan.png``) a site manager can read.

The mesh is looked at from above along its "up" axis (``z`` in the site frame; otherwise an up
vector such as minus the cameras' mean y axis). Triangles are rasterised by dense barycentric
splatting into a z-buffer (numpy; large triangles, as in design meshes, are filled pixel by pixel
over their bounding box) and keep the top-most surface per pixel. As in an architect's plan the
building is cut at a height (``cut_height_m`` above the floor, default 1.8 m; the floor is the 1st
percentile of heights): triangles wholly above the cut (ceilings, beams) are left out, so the
plan shows the floor, the furniture and the walls' cut tops. Shading is by height
(a colour ramp from the floor up to the cut, legend in metres above the floor) or by the mesh's vertex colours,
both modulated by a light hill-shade from the surface normal so walls and edges stand out. A scale
bar in metres, the x/y axis arrows of the frame (in the site frame: walls along x/y) and the
camera path (red) are drawn. No
OffscreenRenderer / OpenGL is needed.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def basis_for_up(up: np.ndarray) -> np.ndarray:
    """3x3 rotation whose rows are (x', y', up): world -> plan coordinates (z' = height)."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    if abs(up[2]) > 0.99:  # already (nearly) z-up: keep x as close to world x as possible
        ref = np.array([1.0, 0.0, 0.0])
    else:
        ref = np.array([0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = ref - (ref @ up) * up
    x /= np.linalg.norm(x)
    y = np.cross(up, x)
    return np.stack([x, y, up])


def rasterise_top(vertices_plan: np.ndarray, faces: np.ndarray, attrs: np.ndarray, px_per_m: float,
                  margin_px: int = 10, extra_xy: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """Top-most surface per pixel: (height (H, W) NaN = empty, attrs (H, W, K), (x0, y1) of pixel (0, 0)).

    ``vertices_plan`` (N, 3) are plan coordinates (x, y, height) in metres; ``attrs`` (N, K) floats.
    """
    v = np.asarray(vertices_plan, dtype=np.float64)
    lo, hi = v[:, :2].min(axis=0), v[:, :2].max(axis=0)
    if extra_xy is not None and len(extra_xy):  # e.g. the camera path: keep it inside the image
        lo = np.minimum(lo, np.asarray(extra_xy)[:, :2].min(axis=0))
        hi = np.maximum(hi, np.asarray(extra_xy)[:, :2].max(axis=0))
    W = int(math.ceil((hi[0] - lo[0]) * px_per_m)) + 2 * margin_px + 1
    H = int(math.ceil((hi[1] - lo[1]) * px_per_m)) + 2 * margin_px + 1
    x0, y1 = lo[0] - margin_px / px_per_m, hi[1] + margin_px / px_per_m
    pv = np.stack([(v[:, 0] - x0) * px_per_m, (y1 - v[:, 1]) * px_per_m, v[:, 2]], axis=1)  # col, row, height
    att = np.asarray(attrs, dtype=np.float64)
    t = np.asarray(faces, dtype=np.int64)
    a, b, c = pv[t[:, 0], :2], pv[t[:, 1], :2], pv[t[:, 2], :2]
    e = np.maximum.reduce([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)])
    small = e <= 8.0
    zbuf = np.full(H * W, -np.inf)
    # samples: (pixel, height, attributes) per piece; the attributes of the small triangles' splats are
    # computed only once the top height of every pixel is known, for the samples on top (pts_a None)
    pts_lin, pts_z, pts_a, splat = [], [], [], []
    # small triangles (all of a TSDF mesh at ~1 px/cm): splat a barycentric grid, vectorised
    r_all = np.clip(np.ceil(e * 1.5).astype(int), 1, 12)
    for r in np.unique(r_all[small]):
        sel = np.nonzero(small & (r_all == r))[0]
        ii, jj = np.meshgrid(np.arange(r + 1), np.arange(r + 1), indexing="ij")
        keep = ii + jj <= r
        w1, w2 = ii[keep] / r, jj[keep] / r
        W3 = np.stack([1 - w1 - w2, w1, w2], axis=1)  # (P, 3)
        ts = t[sel]
        step = max(1, 2_000_000 // len(W3))  # bound memory
        for s0 in range(0, len(ts), step):
            tc = ts[s0:s0 + step]
            P = np.matmul(W3, pv[tc])  # (T, P, 3); matmul: ~8x faster than the same einsum
            col = np.clip(np.round(P[..., 0]).astype(np.int64), 0, W - 1).ravel()
            row = np.clip(np.round(P[..., 1]).astype(np.int64), 0, H - 1).ravel()
            pts_lin.append(row * W + col)
            pts_z.append(P[..., 2].ravel())
            pts_a.append(None)
            splat.append((W3, tc))
    # big triangles (design meshes, decimated copies): every pixel centre of the bounding box
    for k in np.nonzero(~small)[0]:
        tri = pv[t[k]]
        cmin = np.floor(tri[:, :2].min(axis=0)).astype(int)
        cmax = np.ceil(tri[:, :2].max(axis=0)).astype(int)
        cmin = np.maximum(cmin, 0)
        cmax = np.minimum(cmax, [W - 1, H - 1])
        if np.any(cmax < cmin):
            continue
        gx, gy = np.meshgrid(np.arange(cmin[0], cmax[0] + 1), np.arange(cmin[1], cmax[1] + 1))
        q = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
        M = np.array([tri[1, :2] - tri[0, :2], tri[2, :2] - tri[0, :2]]).T
        if abs(np.linalg.det(M)) < 0.5 * e[k]:  # vertical face: seen from above it is a line, draw its edges
            for i0, i1 in ((0, 1), (1, 2), (2, 0)):
                nseg = int(np.ceil(np.linalg.norm(tri[i1, :2] - tri[i0, :2]) * 2)) + 1
                wl = np.linspace(0, 1, nseg)[:, None]
                q = tri[i0] * (1 - wl) + tri[i1] * wl
                qc = np.clip(np.round(q[:, :2]).astype(np.int64), 0, [W - 1, H - 1])
                pts_lin.append(qc[:, 1] * W + qc[:, 0])
                pts_z.append(q[:, 2])
                pts_a.append(att[t[k][i0]] * (1 - wl) + att[t[k][i1]] * wl)
            continue
        l12 = np.linalg.solve(M, (q - tri[0, :2]).T).T
        bw = np.column_stack([1 - l12.sum(1), l12])
        inside = np.all(bw >= -1e-6, axis=1)
        if not inside.any():
            continue
        bw = bw[inside]
        qi = q[inside].astype(np.int64)
        pts_lin.append(qi[:, 1] * W + qi[:, 0])
        pts_z.append(bw @ tri[:, 2])
        pts_a.append(bw @ att[t[k]])
    if not pts_lin:
        return np.full((H, W), np.nan), np.zeros((H, W, att.shape[1])), (x0, y1)
    for lin_c, z_c in zip(pts_lin, pts_z):
        np.maximum.at(zbuf, lin_c, z_c)
    # the samples on top give the pixel its attributes; where several tie, the last one (in this order)
    out_a = np.zeros((H * W, att.shape[1]))
    k_splat = 0
    for lin_c, z_c, a_c in zip(pts_lin, pts_z, pts_a):
        top = z_c >= zbuf[lin_c]
        if a_c is None:
            W3, tc = splat[k_splat]
            k_splat += 1
            a_c = np.matmul(W3, att[tc]).reshape(-1, att.shape[1])
        out_a[lin_c[top]] = a_c[top]
    height = np.where(np.isfinite(zbuf), zbuf, np.nan).reshape(H, W)
    return height, out_a.reshape(H, W, -1), (x0, y1)


def _nice_length(m: float) -> float:
    """A round scale-bar length (1, 2, 5 x 10^k metres) not longer than ``m``."""
    k = 10 ** math.floor(math.log10(max(m, 1e-6)))
    for f in (5, 2, 1):
        if f * k <= m:
            return f * k
    return k


def render_plan(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
                up: np.ndarray | None = None, px_per_m: float = 100.0, shading: str = "height",
                max_px: int = 6000, title: str | None = None, trajectory_xyz: np.ndarray | None = None,
                cut_height_m: float | None = 1.8) -> np.ndarray:
    """BGR uint8 plan image of a mesh (see module doc). ``up`` defaults to +z; ``cut_height_m=None``: no cut."""
    import cv2

    R = basis_for_up(np.array([0.0, 0.0, 1.0]) if up is None else up)
    v = np.asarray(vertices, dtype=np.float64) @ R.T
    f = np.asarray(faces, dtype=np.int64)
    zcut = None
    if cut_height_m is not None and len(f):
        floor = float(np.percentile(v[:, 2], 1))
        zcut = floor + cut_height_m
        keep = v[f, 2].min(axis=1) <= zcut
        if keep.any():
            f = f[keep]
    ext = v[f.reshape(-1), :2].max(axis=0) - v[f.reshape(-1), :2].min(axis=0) if len(f) else np.ones(2)
    if trajectory_xyz is not None and len(trajectory_xyz) > 1:
        allxy = np.concatenate([v[:, :2], (np.asarray(trajectory_xyz) @ R.T)[:, :2]])
        ext = allxy.max(axis=0) - allxy.min(axis=0)
    if max(ext) * px_per_m > max_px:
        new = max_px / max(ext)
        log.info("plan: %.0f px/m would make a %d px image; using %.1f px/m", px_per_m, int(max(ext) * px_per_m), new)
        px_per_m = new
    # normals for hill-shading
    tri_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], tri_n)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    use_color = shading == "color" and colors is not None and len(colors) == len(v)
    attrs = np.concatenate([vn, np.asarray(colors, dtype=np.float64)[:, :3] if use_color else np.zeros((len(v), 3))], 1)
    tp = None if trajectory_xyz is None or len(trajectory_xyz) < 2 else np.asarray(trajectory_xyz) @ R.T
    height, att, (x0, y1) = rasterise_top(v, f, attrs, px_per_m, extra_xy=tp)
    H, W = height.shape
    empty = np.isnan(height)
    if zcut is not None:
        height = np.minimum(height, zcut)
    zlo = float(np.nanpercentile(height, 1)) if (~empty).any() else 0.0
    zhi = float(np.nanpercentile(height, 99.5)) if (~empty).any() else 1.0
    if zcut is not None:
        zhi = zcut
    if zhi - zlo < 1e-3:
        zhi = zlo + 1.0
    n = att[..., :3]
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)
    light = np.array([-0.4, 0.4, 0.82])
    shade = np.clip(0.55 + 0.45 * np.abs(n @ light), 0, 1)
    if use_color:
        rgb = np.clip(att[..., 3:6], 0, 1)
        img = (rgb[..., ::-1] * shade[..., None] * 255).astype(np.uint8)
    else:
        hn = np.clip((np.nan_to_num(height, nan=zlo) - zlo) / (zhi - zlo), 0, 1)
        ramp = cv2.applyColorMap((hn * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        img = (ramp.astype(np.float64) * shade[..., None]).astype(np.uint8)
    img[empty] = 255
    # walls (vertical surfaces seen edge-on) drawn dark and 3 px wide, as on a drawn plan
    wall = ~empty & (np.abs(n[..., 2]) < 0.35)
    if wall.any():
        wall = cv2.dilate(wall.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        img[wall] = (40, 40, 40)
    if tp is not None:
        pts = np.stack([(tp[:, 0] - x0) * px_per_m, (y1 - tp[:, 1]) * px_per_m], 1).round().astype(np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, (40, 40, 230), max(1, int(px_per_m / 100)), cv2.LINE_AA)
    # frame for annotations
    pad_b, pad_r = 70, 130 if not use_color else 20
    canvas = np.full((H + pad_b, W + pad_r, 3), 255, np.uint8)
    canvas[:H, :W] = img
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    # scale bar
    bar_m = _nice_length(0.3 * W / px_per_m)
    bar_px = int(round(bar_m * px_per_m))
    yb = H + 30
    cv2.rectangle(canvas, (15, yb - 6), (15 + bar_px, yb), (0, 0, 0), -1)
    cv2.rectangle(canvas, (15 + bar_px // 2, yb - 6), (15 + bar_px, yb), (255, 255, 255), -1)
    cv2.rectangle(canvas, (15, yb - 6), (15 + bar_px, yb), (0, 0, 0), 1)
    label = f"{bar_m:g} m" if bar_m >= 1 else f"{bar_m * 100:g} cm"
    cv2.putText(canvas, label, (15 + bar_px + 8, yb), font, fs, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"{px_per_m:g} px/m" + (f"  {title}" if title else ""), (15, yb + 25), font, 0.45,
                (60, 60, 60), 1, cv2.LINE_AA)
    # axes arrows (x right, y up) in the bottom-right corner of the plan
    ox, oy, L = W - 60, H + pad_b - 15, 40
    cv2.arrowedLine(canvas, (ox, oy), (ox + L, oy), (0, 0, 200), 2, cv2.LINE_AA, tipLength=0.25)
    cv2.arrowedLine(canvas, (ox, oy), (ox, oy - L), (0, 150, 0), 2, cv2.LINE_AA, tipLength=0.25)
    cv2.putText(canvas, "x", (ox + L + 3, oy + 5), font, fs, (0, 0, 200), 1, cv2.LINE_AA)
    cv2.putText(canvas, "y", (ox - 4, oy - L - 6), font, fs, (0, 150, 0), 1, cv2.LINE_AA)
    # height legend
    if not use_color:
        lx, ly0, ly1 = W + 20, 20, min(H - 10, 260)
        for yy in range(ly0, ly1):
            val = 1 - (yy - ly0) / max(ly1 - ly0 - 1, 1)
            c = cv2.applyColorMap(np.array([[int(val * 255)]], np.uint8), cv2.COLORMAP_VIRIDIS)[0, 0]
            canvas[yy, lx:lx + 18] = c
        cv2.rectangle(canvas, (lx, ly0), (lx + 18, ly1), (0, 0, 0), 1)
        for val in (0.0, 0.5, 1.0):
            yy = int(ly1 - val * (ly1 - ly0))
            cv2.putText(canvas, f"{val * (zhi - zlo):.2f} m", (lx + 22, yy + 4), font, 0.42, (0, 0, 0), 1,
                        cv2.LINE_AA)
        cv2.putText(canvas, "above floor", (lx - 10, ly0 - 6), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def write_plan(mesh_path: str | Path, out_path: str | Path, px_per_m: float = 100.0, shading: str = "height",
               up: np.ndarray | None = None, transform: np.ndarray | None = None, max_px: int = 6000,
               trajectory_xyz: np.ndarray | None = None, title: str | None = None,
               cut_height_m: float | None = 1.8) -> dict:
    """Render ``plan.png`` from a mesh file; returns size and scale."""
    import cv2

    from .mesh import load_mesh_arrays

    v, f, c, _ = load_mesh_arrays(mesh_path)
    if transform is not None:
        T = np.asarray(transform)
        v = v @ T[:3, :3].T + T[:3, 3]
        if trajectory_xyz is not None:
            trajectory_xyz = np.asarray(trajectory_xyz) @ T[:3, :3].T + T[:3, 3]
    img = render_plan(v, f, c, up=up, px_per_m=px_per_m, shading=shading, max_px=max_px, title=title,
                      trajectory_xyz=trajectory_xyz, cut_height_m=cut_height_m)
    out_path = Path(out_path)
    tmp = out_path.with_name(f".{out_path.stem}.tmp{out_path.suffix}")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"could not write {out_path}")
    tmp.replace(out_path)
    return {"plan_width_px": int(img.shape[1]), "plan_height_px": int(img.shape[0]), "plan_px_per_m": px_per_m}
