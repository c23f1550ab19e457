#!/usr/bin/env python3
"""Progress monitoring: map two visits of a site and show what changed between them.

    python examples/compare_two_visits.py [VISIT_A.bag VISIT_B.bag] [--out runs/example_compare]

Without recordings, two visits of the synthetic site are rendered, the second with one wall moved
by 10 cm. Both are mapped with the whole pipeline (cached: rerunning is quick), the meshes are
aligned (ICP) and compared: per-vertex signed distance, a heat-map mesh and the areas that moved.
(`lowlight-mapper compare MESH_A MESH_B` does the comparison from the shell.)
"""

import argparse
import logging
from pathlib import Path

from lowlight_mapper.evaluate.compare import compare_meshes, summary_text, write_comparison
from lowlight_mapper.fuse.clean import read_mesh
from lowlight_mapper.pipeline import run_pipeline


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("visits", nargs="*", help="two recordings (default: render two synthetic visits)")
    ap.add_argument("--out", default="runs/example_compare")
    ap.add_argument("--recipe", default="synthetic_site")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--threshold", type=float, default=0.05, help="change threshold, m")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if len(args.visits) == 2:
        visits = [Path(v) for v in args.visits]
    else:
        from lowlight_mapper.synth.generate import generate

        visits = [out / "visit_a.bag", out / "visit_b.bag"]
        for bag, moved in zip(visits, (0.0, 0.10)):
            if not bag.exists():
                generate(bag, frames=args.frames, seed=0, fmt="bag", width=320, height=240,
                         moved_wall_offset_m=moved)
    meshes = []
    for bag in visits:
        summary = run_pipeline(bag, args.recipe, out / bag.stem)
        meshes.append(out / bag.stem / "mesh.ply")
        print(f"{bag.name}: mapped, ATE {summary['metrics'].get('ate_rmse_m', float('nan')):.3f} m")
    mesh_b, mesh_a = read_mesh(meshes[0]), read_mesh(meshes[1])  # B: the reference (first visit)
    result, sd, _ = compare_meshes(mesh_a, mesh_b, threshold=args.threshold, icp=True)
    files = write_comparison(mesh_a, result, sd, out / "changes", name_a=visits[1].stem, name_b=visits[0].stem)
    print(summary_text(result, visits[1].stem, visits[0].stem))
    print("written:", ", ".join(str(out / "changes" / f) for f in files))


if __name__ == "__main__":
    main()
