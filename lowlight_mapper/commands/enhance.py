"""``lowlight-mapper enhance IN OUT``: enhance a photo, a folder of photos or a whole recording."""

from __future__ import annotations

from ..enhance.config import METHODS  # a dataclass module: light
from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser("enhance", help="enhance dark frames: a photo, a folder of photos or a recording",
                       description="Enhance IN into OUT. A photo gives a photo; a folder of photos a folder "
                                   "with the same names; a recording (TUM, 7-Scenes, bag) a recording of "
                                   "the same kind with enhanced images (depth, poses, calibration unchanged). "
                                   "EuRoC folders and videos cannot be written back as such: give --format "
                                   "tum|bag|7scenes for them.")
    p.add_argument("input", help="photo, folder of photos, or recording")
    p.add_argument("output", help="output photo / folder / recording (must not exist inside the input)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="enhancer (default: the recipe's enhance.method, uvle = UVLE-Net fast path)")
    p.add_argument("--iterations", type=int, default=None, help="UVLE-Net iterations n (0..8, default 5)")
    p.add_argument("--downscale", type=int, default=None, help="UVLE-Net map resolution 1/N (default 0 = auto: 16 for 480-row frames, 8 for 240; 1 = full)")
    p.add_argument("--weights", default=None, help="UVLE-Net (or Zero-DCE) weights file; default: shipped weights")
    p.add_argument("--temporal-smoothing", type=float, default=None, help="0..1 smoothing of the maps over frames")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None)
    p.add_argument("--format", dest="fmt", choices=["bag", "tum", "7scenes"], default=None,
                   help="output format of a recording (default: the input's; needed for EuRoC and videos)")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    add_recipe_args(p)
    p.set_defaults(func=run)


def _cfg(args):
    import dataclasses

    from ..config import load_recipe

    recipe = load_recipe(args.recipe, args.overrides)
    changes = {k: v for k, v in {"method": args.method, "iterations": args.iterations, "downscale": args.downscale,
                                 "weights": args.weights, "temporal_smoothing": args.temporal_smoothing,
                                 "device": args.device}.items() if v is not None}
    cfg = dataclasses.replace(recipe.enhance, **changes)
    return recipe, cfg


def run(args) -> int:
    from pathlib import Path

    from ..enhance.files import enhance_path
    from ..errors import InputError

    recipe, cfg = _cfg(args)
    src, dst = Path(args.input), Path(args.output)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    _check_output(src, dst, args.fmt, recipe, args.force)
    summary = enhance_path(cfg, src, dst, recipe=recipe, fmt=args.fmt, force=args.force)
    print(f"{summary['kind']}: {summary['frames']} frame(s) enhanced with {cfg.method} -> {summary['output']} "
          f"(mean grey {summary['raw_mean']:.1f} -> {summary['enhanced_mean']:.1f}, "
          f"{summary['ms_per_frame']:.1f} ms/frame)")
    return 0


def _check_output(src, dst, fmt, recipe, force: bool = False) -> None:
    """What ``enhance`` would fail on only after the work (or with a misleading message), said first.

    A photo to a name without an image extension used to end in "unexpected error: OpenCV ... could
    not find a writer"; a photo into a folder that does not exist in "could not write the image
    (unknown extension?)"; a EuRoC folder or a video in "cannot write format 'euroc'" after reading it.
    """
    from ..enhance.files import PHOTO_EXTS
    from ..errors import InputError
    from .common import check_output

    if src.is_file() and src.suffix.lower() in PHOTO_EXTS:
        if dst.is_dir():
            check_output(dst, "dir")
            return
        if dst.suffix.lower() not in PHOTO_EXTS:
            raise InputError(dst, f"the enhanced photo needs an image extension ({', '.join(sorted(PHOTO_EXTS))}), "
                                  "or give an existing folder")
        check_output(dst, "file")
        dst.parent.mkdir(parents=True, exist_ok=True)
        return
    if fmt is None:
        from ..io.open import detect_format

        reader_fmt = getattr(getattr(recipe, "reader", None), "format", "auto")
        try:
            kind = detect_format(src) if reader_fmt in (None, "auto") else reader_fmt
        except InputError:
            kind = None  # the enhancer says what is wrong with it
        if kind in ("euroc", "video"):
            name = "EuRoC folders" if kind == "euroc" else "videos"
            raise InputError(dst, f"{name} cannot be written back as such: give --format tum, bag or 7scenes")
        fmt = "bag" if kind == "bag" else None
    if force and dst.exists():
        check_output(dst.parent, "dir")  # --force replaces it, whatever it is
        return
    check_output(dst, "file" if (fmt == "bag" or (src.is_file() and dst.suffix.lower() == ".bag")) else "dir")
