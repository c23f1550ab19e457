"""``lowlight-mapper demo``: a dark synthetic site recording, mapped end to end, scored against its truth."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="make a dark synthetic site recording and map it end to end (ATE and F-score against truth)",
        description="Renders a dark synthetic construction site as a RealSense .bag (ground truth beside it), runs "
        "the whole pipeline on it with recipes/synthetic_site.yaml and prints where the mesh and the report are, "
        "with the trajectory ATE and the mesh F-score. Rerunning reuses the recording and every unchanged stage.")
    p.add_argument("--out", default="runs/demo", help="demo folder: site.bag (+ truth) and run/ (default runs/demo)")
    p.add_argument("--frames", type=int, default=300, help="frames of the recording, 30 Hz (default 300 = 10 s)")
    p.add_argument("--seed", type=int, default=0, help="site layout, textures and noise (default 0)")
    p.add_argument("--width", type=int, default=640, help="image width (default 640, the D435's)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument("--recipe", default="synthetic_site", help="recipe (default synthetic_site)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a recipe field (repeatable)")
    from .run_cmd import add_overlap_arg

    add_overlap_arg(p)
    p.set_defaults(func=run)


def _recording_matches(bag, frames: int, seed: int, width: int, height: int) -> bool:
    """True when ``bag`` and its truth exist and were made with these settings (NAME.synth.json)."""
    import json

    meta = bag.with_name(bag.stem + ".synth.json")
    truth = [bag, bag.with_name(bag.stem + ".groundtruth.tum"), bag.with_name(bag.stem + ".gt_mesh.ply"), meta]
    if not all(p.is_file() for p in truth):
        return False
    try:
        m = json.loads(meta.read_text())
        k = m.get("intrinsics", {})
        return (m.get("frames"), m.get("seed"), k.get("width"), k.get("height")) == (frames, seed, width, height)
    except (ValueError, OSError):
        return False


def run(args) -> int:
    import logging
    import time
    from pathlib import Path

    from ..errors import ConfigError
    from ..pipeline import run_pipeline
    from .run_cmd import add_log_file, print_summary

    if args.frames < 30:
        raise ConfigError(f"--frames {args.frames}: the demo needs at least 30 frames")
    log = logging.getLogger("lowlight_mapper.commands.demo")
    out = Path(args.out)
    from .common import check_output

    check_output(out, "dir")
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "site.bag"
    t0 = time.perf_counter()
    if _recording_matches(bag, args.frames, args.seed, args.width, args.height):
        print(f"recording: {bag} (reused: {args.frames} frames, seed {args.seed})", flush=True)
    else:
        from ..synth.generate import generate

        print(f"recording: rendering {args.frames} frames of the dark synthetic site to {bag} ...", flush=True)
        generate(bag, frames=args.frames, seed=args.seed, fmt="bag", width=args.width, height=args.height,
                 overwrite=True)
        print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)
    run_dir = out / "run"
    handler = add_log_file(run_dir / "log.txt")
    try:
        log.info("demo: %s -> %s", bag, run_dir)
        summary = run_pipeline(bag, args.recipe, run_dir, overrides=args.overrides, overlap=args.overlap)
    finally:
        logging.getLogger("lowlight_mapper").removeHandler(handler)
        handler.close()
    print_summary(summary, run_dir)
    m = summary.get("metrics") or {}
    print()
    print(f"mesh:       {run_dir / 'mesh.ply'}  (also mesh.glb, 50_export/plan.png)")
    print(f"report:     {run_dir / 'report.html'}")
    if m.get("ate_rmse_m") is not None:
        se3 = f", SE(3) {m['ate_se3_rmse_m']:.3f} m" if m.get("ate_se3_rmse_m") is not None else ""
        vo = f"; VO before refinement {m['vo_ate_rmse_m']:.3f} m" if m.get("vo_ate_rmse_m") is not None else ""
        print(f"trajectory: ATE RMSE {m['ate_rmse_m']:.3f} m ({m.get('align')}{se3}){vo}")
    if m.get("fscore") is not None:
        print(f"mesh:       F-score@{m.get('fscore_threshold_m', 0.02) * 100:.0f}cm {m['fscore']:.3f} "
              f"(precision {m['precision']:.3f}, recall {m['recall']:.3f}, accuracy {m['accuracy_m'] * 100:.1f} cm)")
    print(f"total:      {time.perf_counter() - t0:.0f} s")
    return 0
