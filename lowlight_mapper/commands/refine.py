"""``lowlight-mapper refine TRACK_DIR --out DIR``: pycolmap refinement of a track folder."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser("refine", help="pycolmap refinement: bundle adjustment, loop closure, segment merging",
                       description="Refine a track folder (20_track/: trajectory.tum, frames.csv, keyframes.txt, "
                                   "tracks.npz, intrinsics.json) into a COLMAP model (DIR/sparse/*.bin), a refined "
                                   "trajectory of every frame (DIR/trajectory.tum), the sparse cloud (sparse.ply), "
                                   "loops.txt and stats.json.")
    p.add_argument("track_dir", help="the track stage's folder (e.g. RUN/20_track), or a run directory RUN")
    p.add_argument("--out", required=True, help="output folder (created; files in it are replaced)")
    p.add_argument("--frames", default=None,
                   help="enhanced frames (a FrameStore) for loop closure; default: TRACK_DIR/../10_enhance/frames "
                        "when it exists")
    p.add_argument("--recording", default=None, help="the recording (its depth makes RGB-D loop checks metric)")
    p.add_argument("--no-loops", action="store_true", help="skip loop closure")
    p.add_argument("--incremental", choices=["auto", "always", "never"], default=None,
                   help="segment merging (default: the recipe's refine.incremental)")
    add_recipe_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses
    from pathlib import Path

    from ..config import load_recipe
    from ..errors import InputError
    from ..io.framestore import FrameStore
    from ..refine.stage import refine_stage

    recipe = load_recipe(args.recipe, args.overrides)
    cfg = recipe.refine
    if args.no_loops:
        cfg = dataclasses.replace(cfg, loop_closure=False)
    if args.incremental:
        cfg = dataclasses.replace(cfg, incremental=args.incremental)
    track_dir = Path(args.track_dir)
    if not track_dir.is_dir():
        raise InputError(track_dir, "no such track folder")
    if not (track_dir / "tracks.npz").is_file() and (track_dir / "20_track" / "tracks.npz").is_file():
        track_dir = track_dir / "20_track"  # a run directory: its track stage (as export takes RUN/40_fuse)
    out = Path(args.out)
    if out.resolve() == track_dir.resolve():
        raise InputError(out, "--out must not be the track folder (the input is never modified)")
    from .common import check_output

    check_output(out, "dir")
    frames = None
    fdir = Path(args.frames) if args.frames else track_dir.parent / "10_enhance" / "frames"
    if args.frames and not (fdir / "index.csv").is_file():
        raise InputError(fdir, "not a frame store (no index.csv)")
    if (fdir / "index.csv").is_file():
        frames = FrameStore(fdir)
    seq = None
    if args.recording:
        from ..io.open import open_sequence

        seq = open_sequence(args.recording, recipe)
    try:
        res = refine_stage(cfg, seq, frames, track_dir, out)
    finally:
        if seq is not None:
            seq.close()
    print(f"refined {res['keyframes']} keyframes ({res['frames']} frames): {res['points']} points, "
          f"{res['loops_found']} loops, {res['segments_merged']} segments merged, reprojection "
          f"{res['reproj_before_px']:.2f} -> {res['reproj_after_px']:.2f} px, safeguard {res.get('safeguard', 'off')}, "
          f"depth step {res.get('depth_graph', 'not run')} "
          f"in {res['seconds']:.1f} s -> {out}")
    return 0
