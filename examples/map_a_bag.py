#!/usr/bin/env python3
"""Map a RealSense .bag from Python: the pipeline as six stage calls (what `lowlight-mapper run` does).

    python examples/map_a_bag.py [RECORDING.bag] [--out runs/example_map]

Without a recording, a short dark synthetic site is rendered first (lowlight_mapper.synth).
Each stage is a plain function ``stage(cfg, inputs..., out_dir) -> dict`` that writes the files
of docs/ARCHITECTURE.md into its folder; `run_pipeline` adds caching, resuming and the report
on top (last lines of this file).
"""

import argparse
import logging
from pathlib import Path

from lowlight_mapper.config import load_recipe
from lowlight_mapper.enhance.stage import enhance_stage
from lowlight_mapper.evaluate.stage import evaluate_stage
from lowlight_mapper.export.stage import export_stage
from lowlight_mapper.fuse.stage import fuse_stage
from lowlight_mapper.geometry import Trajectory
from lowlight_mapper.io.framestore import FrameStore
from lowlight_mapper.io.open import open_sequence
from lowlight_mapper.refine.stage import refine_stage
from lowlight_mapper.track.stage import track_stage


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", nargs="?", help="a .bag (default: render a synthetic one)")
    ap.add_argument("--out", default="runs/example_map")
    ap.add_argument("--recipe", default="synthetic_site")
    ap.add_argument("--frames", type=int, default=90, help="frames of the synthetic recording")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    bag = Path(args.recording) if args.recording else out / "site.bag"
    if not bag.exists():
        from lowlight_mapper.synth.generate import generate

        generate(bag, frames=args.frames, seed=0, fmt="bag", width=320, height=240)

    recipe = load_recipe(args.recipe)
    seq = open_sequence(bag, recipe)
    print(f"{bag}: {len(seq)} frames, {seq.sensor}, {seq.intrinsics.width}x{seq.intrinsics.height}")

    enhance_stage(recipe.enhance, seq, out / "10_enhance")
    frames = FrameStore(out / "10_enhance" / "frames")
    track_stage(recipe.track, seq, frames, out / "20_track")
    refine_stage(recipe.refine, seq, frames, out / "20_track", out / "30_refine")
    trajectory = Trajectory.read_tum(out / "30_refine" / "trajectory.tum")
    fuse_stage(recipe.fuse, seq, trajectory, frames, out / "40_fuse")
    export_stage(recipe.export, out / "40_fuse", out / "30_refine", out / "50_export")
    print(f"mesh: {out / '50_export' / 'mesh.ply'}, plan: {out / '50_export' / 'plan.png'}")

    if seq.groundtruth is not None:
        stages = {s: out / s for s in ("10_enhance", "20_track", "30_refine", "40_fuse", "50_export")}
        m = evaluate_stage(recipe.evaluate, seq, stages, out / "60_evaluate")
        print(f"ATE RMSE {m['ate_rmse_m']:.3f} m, mesh F-score {m.get('fscore', float('nan')):.3f}")
    seq.close()

    # The same with caching, resume and report.html, in one call:
    #   from lowlight_mapper.pipeline import run_pipeline
    #   summary = run_pipeline(bag, "synthetic_site", "runs/example_run")


if __name__ == "__main__":
    main()
