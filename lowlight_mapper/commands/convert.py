"""``lowlight-mapper convert IN OUT``: any readable recording to a RealSense .bag, TUM or 7-Scenes folder."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser("convert", help="convert a recording to a RealSense .bag, a TUM RGB-D or a 7-Scenes folder",
                       description="Read IN with the recipe's reader settings (start/stop/stride, camera, depth "
                                   "registration) and write it as OUT. Colour and 16-bit depth are copied bit-exact; "
                                   "ground truth (and a gt mesh) go beside the output as the readers expect.")
    p.add_argument("input", help="recording file or folder")
    p.add_argument("output", help="output .bag file or folder")
    p.add_argument("--format", dest="fmt", choices=["bag", "tum", "7scenes"], default=None,
                   help="output format (default: bag for a .bag name, else required)")
    p.add_argument("--depth-scale", type=float, default=None,
                   help="bag depth units in metres (default: the input's, else 0.001)")
    p.add_argument("--rate", type=float, default=None, help="nominal frame rate written to a bag (default: measured)")
    p.add_argument("--gt-mesh", default=None, help="ground-truth mesh to put beside the output (default: the input's)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    add_recipe_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import time
    from pathlib import Path

    from ..errors import ConfigError, InputError
    from ..io import open_sequence
    from ..io.write import write_sequence
    from .common import check_output, load_recipe_from_args

    for flag, v in (("--rate", args.rate), ("--depth-scale", args.depth_scale)):
        if v is not None and not v > 0:  # 0 was taken as "unset", a negative value written as it is
            raise ConfigError(f"{flag} must be > 0, got {v:g}")
    src, dst = Path(args.input), Path(args.output)
    fmt = args.fmt or ("bag" if dst.suffix.lower() == ".bag" else None)
    if fmt is None:
        raise InputError(dst, "cannot tell the output format from the name: give --format bag|tum|7scenes")
    if src.exists() and src.is_dir():
        try:
            dst.resolve().relative_to(src.resolve())
            raise InputError(dst, "output inside the input recording: the input is never written to")
        except ValueError:
            pass
    if dst.resolve() == src.resolve():
        raise InputError(dst, "output is the input")
    if not (args.overwrite and dst.exists()):
        check_output(dst, "file" if fmt == "bag" else "dir")
    else:
        check_output(dst.parent, "dir")
    recipe = load_recipe_from_args(args)
    t0 = time.perf_counter()
    with open_sequence(src, recipe) as seq:
        depth_scale = args.depth_scale or (seq.depth_scale if seq.has_depth and seq.depth_scale else 0.001)
        rate = args.rate or (seq.rate if seq.rate > 0 else 30.0)
        out = write_sequence(seq, dst, fmt, seq.intrinsics, rate_hz=rate, depth_scale=depth_scale,
                             groundtruth=seq.groundtruth, gt_mesh=args.gt_mesh or seq.gt_mesh_path,
                             n_frames=len(seq), overwrite=args.overwrite)
        n = len(seq)
    dt = time.perf_counter() - t0
    print(f"{src} ({seq.format}, {n} frames) -> {out} ({fmt}) in {dt:.1f} s"
          + (", with ground truth" if seq.groundtruth is not None else ""))
    return 0
