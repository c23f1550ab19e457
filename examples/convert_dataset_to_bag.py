#!/usr/bin/env python3
"""Convert a dataset (TUM RGB-D / 7-Scenes folder, EuRoC, images, another bag) to a RealSense .bag.

    python examples/convert_dataset_to_bag.py [INPUT] [OUT.bag] [--recipe sevenscenes] [--frames N]

The bag is what the robots record, so converted datasets go through exactly the same reader as
site data. Ground truth (poses, mesh) is written beside it (OUT.groundtruth.tum, OUT.gt_mesh.ply)
and the bag reads back bit-exact. Without INPUT, the real 7-Scenes kitchen frames of
../shared/data/redkitchen_0000_0499 are used when present (the first 60 frames).
(`lowlight-mapper convert INPUT OUT.bag` does the same from the shell.)
"""

import argparse
import itertools
import sys
from pathlib import Path

from lowlight_mapper.config import load_recipe
from lowlight_mapper.data import shared_data_dir
from lowlight_mapper.io.open import open_sequence
from lowlight_mapper.io.write import write_sequence


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input", nargs="?")
    ap.add_argument("out", nargs="?", default="runs/example_convert/kitchen.bag")
    ap.add_argument("--recipe", default=None, help="recipe for intrinsics etc. (default: by format)")
    ap.add_argument("--frames", type=int, default=60, help="convert only the first N frames (0 = all)")
    args = ap.parse_args()
    src = args.input
    recipe_name = args.recipe
    if src is None:
        data = shared_data_dir()
        if data is None or not (data / "redkitchen_0000_0499").is_dir():
            print("give an INPUT recording (no ../shared/data/redkitchen_0000_0499 here)", file=sys.stderr)
            return 2
        src, recipe_name = data / "redkitchen_0000_0499", recipe_name or "sevenscenes"
    from lowlight_mapper.pipeline import auto_recipe

    recipe = load_recipe(recipe_name or auto_recipe(src))
    seq = open_sequence(src, recipe)
    n = len(seq) if args.frames <= 0 else min(args.frames, len(seq))
    frames = itertools.islice(iter(seq), n)
    gt = seq.groundtruth.subset(slice(0, n)) if seq.groundtruth is not None else None
    out = write_sequence(frames, args.out, "bag", seq.intrinsics, rate_hz=seq.rate or 30.0, groundtruth=gt,
                         gt_mesh=seq.gt_mesh_path, n_frames=n, overwrite=True)
    back = open_sequence(out)
    print(f"{src} ({seq.format}, {n} frames) -> {out}: reads back {len(back)} frames, "
          f"ground truth {'yes' if back.groundtruth is not None else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
