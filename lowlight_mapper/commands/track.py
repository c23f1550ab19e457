"""``lowlight-mapper track RECORDING --recipe R --out DIR``: KLT visual odometry on one recording."""

from __future__ import annotations

from .common import add_recipe_args

ENHANCE = ["uvle", "uvle-fast", "uvle-full", "msrcr", "lime", "clahe", "gamma", "auto-gamma", "none",
           "zero-dce", "zero-dce-pp"]


def register(sub) -> None:
    p = sub.add_parser(
        "track", help="KLT visual odometry (RGB-D metric or monocular) on one recording",
        description="Track a recording with the KLT VO and write trajectory.tum, frames.csv, keyframes.txt, "
                    "tracks.npz, intrinsics.json and stats.png into DIR (the 20_track/ files of a run). "
                    "Frames are enhanced on the fly with --enhance (default: the recipe's enhance.method), so "
                    "comparing enhancers is one flag. RGB-D recordings give metric poses; monocular ones "
                    "(EuRoC cam0, videos) have an arbitrary scale.")
    p.add_argument("recording", help="recording: RealSense .bag, TUM RGB-D / 7-Scenes / EuRoC folder, images, video")
    add_recipe_args(p)
    p.add_argument("--out", required=True, help="output folder (replaced atomically only with --force)")
    p.add_argument("--enhance", choices=ENHANCE, default=None, help="enhancer before tracking (default: recipe's)")
    p.add_argument("--frontend", choices=["klt", "klt-lowq", "orb"], default=None, help="front end (default: recipe's)")
    p.add_argument("--mode", choices=["auto", "rgbd", "mono"], default=None, help="back end (default: recipe's)")
    p.add_argument("--seed", type=int, default=None, help="RANSAC seed")
    p.add_argument("--force", action="store_true", help="replace DIR if it exists")
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses
    import os
    import shutil
    from pathlib import Path

    from ..config import load_recipe
    from ..errors import InputError
    from ..io.open import open_sequence
    from ..track.stage import track_stage

    recipe = load_recipe(args.recipe, args.overrides)
    changes = {k: v for k, v in {"frontend": args.frontend, "mode": args.mode, "seed": args.seed}.items()
               if v is not None}
    cfg = dataclasses.replace(recipe.track, **changes)
    cfg.validate()
    src = Path(args.recording)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    out = Path(args.out)
    from .common import check_output

    check_output(out, "dir")
    if out.exists() and not args.force:
        raise InputError(out, "exists (use --force to replace it)")
    if out.resolve().is_relative_to(src.resolve()) and src.is_dir():
        raise InputError(out, "the output must not lie inside the recording")
    method = args.enhance or recipe.enhance.method
    enhancer = None
    if method != "none":
        from ..enhance.api import get_enhancer

        enhancer = get_enhancer(dataclasses.replace(recipe.enhance, method=method))
    seq = open_sequence(src, recipe)
    from ..io.write import remove_stale_partials

    remove_stale_partials(out, "tmp")  # of a track killed outright
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        with seq:
            summary = track_stage(cfg, seq, None, tmp, enhancer=enhancer)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    print(f"{summary['frames']} frames ({summary['mode']}, {summary['frontend']}, enhance {method}): "
          f"{summary['tracked']} tracked, {summary['relocalised']} relocalised, {summary['lost']} lost, "
          f"{summary['segments']} segment(s), {summary['keyframes']} keyframes, {summary['ms_mean']:.1f} ms/frame "
          f"(VO only), scale {summary['scale']}")
    print(f"written {out}/: " + ", ".join(summary["files"]))
    return 0
