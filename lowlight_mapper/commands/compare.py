"""``lowlight-mapper compare MESH_A MESH_B --out DIR``: what changed between two visits (or scan vs design)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("compare", help="progress monitoring: signed deviation of MESH_A from MESH_B, heat map, areas",
                       description="Measure every vertex of MESH_A (new visit / scan) against the surface of MESH_B "
                                   "(earlier visit / design): signed distance (+ = A in front of B along B's normals), "
                                   "heat-map mesh (PLY, GLB), histogram, and the areas added and removed beyond "
                                   "--threshold, grouped into regions.")
    p.add_argument("mesh_a", help="mesh of the new visit (or the scan)")
    p.add_argument("mesh_b", help="reference mesh (earlier visit or design/BIM mesh)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--icp", action="store_true", help="align A to B with robust ICP first")
    p.add_argument("--threshold", type=float, default=0.05, help="change threshold, metres (default 0.05)")
    p.add_argument("--max-distance", type=float, default=None,
                   help="farther than this A has no counterpart in B (default max(10 x threshold, 0.3 m))")
    p.add_argument("--min-region", type=float, default=0.05, help="smallest changed region reported, m^2 (default 0.05)")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from ..errors import ConfigError
    from ..evaluate.compare import compare_meshes, summary_text, write_comparison
    from ..fuse.clean import read_mesh

    if args.threshold <= 0:
        raise ConfigError("--threshold must be > 0")
    from .common import check_output

    check_output(args.out, "dir")
    a = read_mesh(args.mesh_a)
    b = read_mesh(args.mesh_b)
    summary, sd, _ = compare_meshes(a, b, threshold=args.threshold, icp=args.icp, max_distance=args.max_distance,
                                    min_region_m2=args.min_region)
    out = Path(args.out)
    files = write_comparison(a, summary, sd, out, Path(args.mesh_a).name, Path(args.mesh_b).name)
    print(summary_text(summary, Path(args.mesh_a).name, Path(args.mesh_b).name), end="")
    print(f"written to {out}: {', '.join(files)}")
    return 0
