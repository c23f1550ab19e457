"""Progress monitoring: where two meshes of one site differ (two visits, or a scan against a design).

``compare_meshes(A, B)`` measures every vertex of A against B's surface:

1. optional ICP of A onto B (point-to-plane with a Tukey kernel whose width is the change
   threshold, so changed parts act as outliers and do not drag the alignment);
2. signed distance of each A vertex to B: the distance to the closest point of B's surface
   (``RaycastingScene.compute_closest_points``), signed by B's triangle normal there. It does not
   need watertight meshes (``compute_signed_distance`` does). For a TSDF mesh the normals point
   to the side the cameras were on, so **positive = A stands in front of B** (material added, a
   wall moved into the room) and **negative = A lies behind B** (material removed, a wall moved
   away). Vertices farther than ``max_distance`` from B have no counterpart (B never saw that
   part) and are reported apart rather than as change;
3. per triangle the mean of its vertices' distances; areas (m^2) beyond +threshold ("added"),
   beyond -threshold ("removed"), within ("unchanged") and without counterpart; changed triangles
   are grouped into connected regions (area, mean shift, centroid), biggest first; B's area that
   A does not cover within the threshold is reported as ``b_not_in_a_m2``.

Outputs (``write_comparison``): ``heatmap.ply`` and ``heatmap.glb`` (A coloured by signed
distance: blue behind, white unchanged, red in front, grey no counterpart), ``histogram.png``,
``summary.json``, ``summary.txt`` and ``signed_distance.npy`` (per A vertex, NaN = no counterpart).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def signed_distance_to_mesh(points: np.ndarray, mesh) -> tuple[np.ndarray, np.ndarray]:
    """(signed distance (N,), closest points (N, 3)) of ``points`` to a legacy mesh, sign by its triangle normals."""
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    ans = scene.compute_closest_points(o3c.Tensor(np.asarray(points, dtype=np.float32)))
    q = ans["points"].numpy().astype(np.float64)
    n = ans["primitive_normals"].numpy().astype(np.float64)
    diff = np.asarray(points, dtype=np.float64) - q
    d = np.linalg.norm(diff, axis=1)
    s = np.einsum("ij,ij->i", diff, n)
    # closest point on an edge/corner: the normal of that triangle may be nearly perpendicular to
    # diff; the sign is still that of the dot product (0 -> positive)
    return np.where(s < 0, -d, d), q


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    v, t = np.asarray(vertices), np.asarray(triangles)
    if len(t) == 0:
        return np.zeros(0)
    return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)


def diverging_colors(d: np.ndarray, vmax: float) -> np.ndarray:
    """Signed distances -> RGB in [0, 1]: blue (-vmax) .. white (0) .. red (+vmax); NaN grey."""
    x = np.clip(np.nan_to_num(d, nan=0.0) / vmax, -1.0, 1.0)
    col = np.ones((len(d), 3))
    pos, neg = x > 0, x < 0
    col[pos, 1] = 1 - x[pos]
    col[pos, 2] = 1 - x[pos]
    col[neg, 0] = 1 + x[neg]
    col[neg, 1] = 1 + x[neg] * 0.6
    col[np.isnan(d)] = (0.55, 0.55, 0.55)
    return col


def _regions(vertices, triangles, mask, tri_d, areas, min_area: float, top: int = 20) -> list[dict]:
    """Connected regions of the triangles in ``mask``: area, mean signed distance, centroid."""
    import open3d as o3d

    idx = np.nonzero(mask)[0]
    if len(idx) == 0:
        return []
    sub = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices)),
                                    o3d.utility.Vector3iVector(np.asarray(triangles)[idx]))
    clusters, _, _ = sub.cluster_connected_triangles()
    clusters = np.asarray(clusters)
    out = []
    v = np.asarray(vertices)
    t = np.asarray(triangles)[idx]
    cent = v[t].mean(axis=1)
    a = areas[idx]
    dd = tri_d[idx]
    for c in np.unique(clusters):
        sel = clusters == c
        area = float(a[sel].sum())
        if area < min_area:
            continue
        w = a[sel] / max(area, 1e-12)
        out.append({"area_m2": round(area, 4), "mean_signed_m": round(float((dd[sel] * w).sum()), 4),
                    "max_abs_m": round(float(np.abs(dd[sel]).max()), 4),
                    "centroid": (cent[sel] * w[:, None]).sum(axis=0).round(3).tolist(),
                    "bbox_min": cent[sel].min(axis=0).round(3).tolist(),
                    "bbox_max": cent[sel].max(axis=0).round(3).tolist(),
                    "kind": "added (in front of B)" if (dd[sel] * w).sum() > 0 else "removed (behind B)"})
    out.sort(key=lambda r: -r["area_m2"])
    return out[:top]


def compare_meshes(mesh_a, mesh_b, threshold: float = 0.05, icp: bool = False, max_distance: float | None = None,
                   min_region_m2: float = 0.05) -> tuple[dict, np.ndarray, np.ndarray]:
    """Compare legacy meshes A (e.g. the new visit) and B (the reference); see the module doc.

    Returns ``(summary, signed_distance per A vertex (NaN = no counterpart), A_from_input 4x4)``.
    ``mesh_a`` is transformed in place when ``icp`` is set.
    """
    from .mesh import icp_align, sample_surface

    if threshold <= 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    max_distance = float(max_distance) if max_distance is not None else max(10 * threshold, 0.3)
    va = np.asarray(mesh_a.vertices)
    ta = np.asarray(mesh_a.triangles)
    T = np.eye(4)
    icp_info = None
    if icp:
        pa = sample_surface(va, ta, 100000, seed=0)
        pb = sample_surface(np.asarray(mesh_b.vertices), np.asarray(mesh_b.triangles), 100000, seed=1)
        T, icp_info = icp_align(pa, pb, threshold, max_dist=max(4 * threshold, 0.1))
        mesh_a.transform(T)
        va = np.asarray(mesh_a.vertices)
    sd, _ = signed_distance_to_mesh(va, mesh_b)
    sd[np.abs(sd) > max_distance] = np.nan
    areas = triangle_areas(va, ta)
    tri_d = sd[ta].mean(axis=1) if len(ta) else np.zeros(0)
    nan_tri = np.isnan(tri_d)
    added = ~nan_tri & (tri_d > threshold)
    removed = ~nan_tri & (tri_d < -threshold)
    unchanged = ~nan_tri & ~added & ~removed
    # B's surface that A does not cover (e.g. an object taken away, seen from the other side)
    vb, tb = np.asarray(mesh_b.vertices), np.asarray(mesh_b.triangles)
    d_b, _ = signed_distance_to_mesh(vb, mesh_a)
    tri_db = np.abs(d_b)[tb].mean(axis=1) if len(tb) else np.zeros(0)
    areas_b = triangle_areas(vb, tb)
    b_not_in_a = (tri_db > threshold) & (tri_db <= max_distance)
    valid = sd[~np.isnan(sd)]
    summary = {
        "threshold_m": threshold,
        "max_distance_m": max_distance,
        "sign": "positive = A in front of B (along B's normals: added / moved towards the cameras)",
        "icp": icp_info,
        "a_vertices": int(len(va)), "a_triangles": int(len(ta)),
        "a_area_m2": round(float(areas.sum()), 4),
        "b_area_m2": round(float(areas_b.sum()), 4),
        "added_m2": round(float(areas[added].sum()), 4),
        "removed_m2": round(float(areas[removed].sum()), 4),
        "unchanged_m2": round(float(areas[unchanged].sum()), 4),
        "no_counterpart_m2": round(float(areas[nan_tri].sum()), 4),
        "b_not_in_a_m2": round(float(areas_b[b_not_in_a].sum()), 4),
        "vertices_with_counterpart": int(len(valid)),
        "mean_abs_m": round(float(np.abs(valid).mean()), 5) if len(valid) else None,
        "median_signed_m": round(float(np.median(valid)), 5) if len(valid) else None,
        "rms_m": round(float(np.sqrt((valid ** 2).mean())), 5) if len(valid) else None,
        "p95_abs_m": round(float(np.percentile(np.abs(valid), 95)), 5) if len(valid) else None,
        "regions": _regions(va, ta, added | removed, np.nan_to_num(tri_d), areas, min_region_m2),
    }
    return summary, sd, T


def histogram_png(sd: np.ndarray, threshold: float, vmax: float, path: str | Path, bins: int = 80) -> Path:
    """Area-free histogram of signed distances (cv2 drawing), threshold lines and labels."""
    import cv2


    d = sd[~np.isnan(sd)]
    W, H, ml, mb, mt = 900, 420, 70, 60, 40
    img = np.full((H, W, 3), 255, np.uint8)
    edges = np.linspace(-vmax, vmax, bins + 1)
    counts, _ = np.histogram(np.clip(d, -vmax, vmax), edges)
    cmax = max(int(counts.max()) if len(counts) else 1, 1)
    pw, ph = W - ml - 20, H - mb - mt
    cols = (diverging_colors((edges[:-1] + edges[1:]) / 2, vmax) * 255).astype(int)
    for i, c in enumerate(counts):
        x0 = ml + int(pw * i / bins)
        x1 = ml + int(pw * (i + 1) / bins) - 1
        y = mt + ph - int(ph * c / cmax)
        bgr = tuple(int(v) for v in cols[i][::-1])
        cv2.rectangle(img, (x0, y), (x1, mt + ph), bgr, -1)
        cv2.rectangle(img, (x0, y), (x1, mt + ph), (90, 90, 90), 1)
    cv2.line(img, (ml, mt + ph), (ml + pw, mt + ph), (0, 0, 0), 1)
    cv2.line(img, (ml, mt), (ml, mt + ph), (0, 0, 0), 1)
    for val in np.linspace(-vmax, vmax, 5):
        x = ml + int(pw * (val + vmax) / (2 * vmax))
        cv2.line(img, (x, mt + ph), (x, mt + ph + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{val * 100:+.3g} cm" if abs(val) > 1e-9 else "0", (x - 28, mt + ph + 22),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for val in (-threshold, threshold):
        x = ml + int(pw * (val + vmax) / (2 * vmax))
        cv2.line(img, (x, mt), (x, mt + ph), (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"signed distance A to B (vertices; |d| > {vmax * 100:.0f} cm clipped; lines: +/-{threshold * 100:.0f} cm)",
                (ml, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{cmax}", (5, mt + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "0", (50, mt + ph), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "behind B (removed)", (ml + 5, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (160, 90, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "in front of B (added)", (W - 200, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 170), 1, cv2.LINE_AA)
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"could not write {path}")
    tmp.replace(path)
    return path


def summary_text(summary: dict, name_a: str = "A", name_b: str = "B") -> str:
    s = summary
    lines = [
        f"compare {name_a} (A) against {name_b} (B), threshold {s['threshold_m'] * 100:.1f} cm",
        f"  A: {s['a_area_m2']:.2f} m^2, B: {s['b_area_m2']:.2f} m^2" +
        (f"; ICP fitness {s['icp']['fitness']:.3f}, rmse {s['icp']['inlier_rmse'] * 100:.2f} cm" if s["icp"] else ""),
        f"  unchanged (|d| <= threshold): {s['unchanged_m2']:.2f} m^2",
        f"  added   (A in front of B by more): {s['added_m2']:.2f} m^2",
        f"  removed (A behind B by more):      {s['removed_m2']:.2f} m^2",
        f"  A without counterpart in B (> {s['max_distance_m'] * 100:.0f} cm): {s['no_counterpart_m2']:.2f} m^2;"
        f" B not covered by A: {s['b_not_in_a_m2']:.2f} m^2",
    ]
    if s["mean_abs_m"] is not None:
        lines.append(f"  |d| mean {s['mean_abs_m'] * 100:.2f} cm, rms {s['rms_m'] * 100:.2f} cm, "
                     f"95% {s['p95_abs_m'] * 100:.2f} cm, median signed {s['median_signed_m'] * 100:+.2f} cm")
    if s["regions"]:
        lines.append("  changed regions (biggest first):")
        for r in s["regions"][:10]:
            c = r["centroid"]
            lines.append(f"    {r['area_m2']:7.2f} m^2  {r['mean_signed_m'] * 100:+6.1f} cm  at ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f})"
                         f"  {r['kind']}")
    else:
        lines.append("  no changed region above the minimum area")
    return "\n".join(lines) + "\n"


def write_comparison(mesh_a, summary: dict, sd: np.ndarray, out_dir: str | Path, name_a: str = "A",
                     name_b: str = "B") -> list[str]:
    """Write heat-map meshes, histogram, summary JSON/text and distances into ``out_dir``."""
    import os

    import open3d as o3d

    from ..export.mesh import write_glb
    from ..fuse.clean import write_mesh_atomic
    from ..run import atomic_write_json, atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vmax = 3 * summary["threshold_m"]
    heat = o3d.geometry.TriangleMesh(mesh_a)
    heat.vertex_colors = o3d.utility.Vector3dVector(diverging_colors(sd, vmax))
    if not heat.has_vertex_normals():
        heat.compute_vertex_normals()
    write_mesh_atomic(heat, out / "heatmap.ply")
    write_glb(np.asarray(heat.vertices), np.asarray(heat.triangles), np.asarray(heat.vertex_colors),
              out / "heatmap.glb")
    histogram_png(sd, summary["threshold_m"], vmax, out / "histogram.png")
    tmp = out / f".signed_distance.tmp-{os.getpid()}.npy"
    np.save(tmp, sd.astype(np.float32))
    os.replace(tmp, out / "signed_distance.npy")
    atomic_write_json(out / "summary.json", summary | {"a": name_a, "b": name_b})
    atomic_write_text(out / "summary.txt", summary_text(summary, name_a, name_b))
    return ["heatmap.ply", "heatmap.glb", "histogram.png", "summary.json", "summary.txt", "signed_distance.npy"]
