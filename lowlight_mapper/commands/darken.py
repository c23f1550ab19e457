"""``lowlight-mapper darken IN OUT``: the low-light camera model applied to a well-lit recording."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser(
        "darken", help="make a well-lit recording dark with a physical low-light camera model",
        description="Linearise each 8-bit frame (inverse sRGB response), scale it by an exposure factor "
                    "(constant, a named level or a schedule over time), apply lens fall-off, optional motion "
                    "blur, Poisson shot noise and Gaussian read noise in electrons, quantise to 8 bits and "
                    "re-apply the response (Lv et al., IJCV 2021; Foi et al., TIP 2008). Depth, timestamps "
                    "and ground truth pass through; OUT has IN's format unless --format says otherwise.")
    p.add_argument("input", help="recording file or folder (any format the readers take)")
    p.add_argument("output", help="output .bag file or folder")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--exposure", type=float, default=None, help="constant linear exposure factor, e.g. 0.03")
    g.add_argument("--level", choices=["dim", "dark", "very_dark"], default=None,
                   help="named darkness level (dim 0.12, dark 0.035, very_dark 0.012; default dark)")
    g.add_argument("--schedule", choices=["dim-to-dark", "dark-and-back", "flicker"], default=None,
                   help="exposure over time: dim-to-dark (lit area into a dark one), dark-and-back, flicker")
    p.add_argument("--start-exposure", type=float, default=None, help="schedule: exposure at the start (default dim)")
    p.add_argument("--end-exposure", type=float, default=None,
                   help="schedule: exposure at the darkest point (default very_dark)")
    p.add_argument("--config", default=None, metavar="YAML",
                   help="camera-model parameters (DarkenParams fields, strict); flags override them")
    p.add_argument("--seed", type=int, default=None, help="noise seed (default 0)")
    p.add_argument("--full-well", type=float, default=None, help="full-well capacity, electrons (default 6000)")
    p.add_argument("--read-noise", type=float, default=None, help="read noise, electrons rms (default 2.5)")
    p.add_argument("--gain", type=float, default=None, help="analog gain after the electrons (default 1)")
    p.add_argument("--vignetting", type=float, default=None, help="cos^4 fall-off strength 0-1 (default 1)")
    p.add_argument("--spot", type=float, default=None, help="head-lamp spot strength 0-1 (default 0)")
    p.add_argument("--motion-blur", type=float, default=None, metavar="PX", help="motion blur length in pixels")
    p.add_argument("--format", dest="fmt", choices=["bag", "tum", "7scenes"], default=None,
                   help="output format (default: the input's)")
    p.add_argument("--contact-sheet", default=None, metavar="PNG", help="also write a contact sheet of 8 frames of OUT")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    add_recipe_args(p)
    p.set_defaults(func=run)


def load_params(path):
    """:class:`DarkenParams` from a YAML mapping of its fields (unknown keys and wrong types are errors)."""
    from pathlib import Path

    import yaml

    from ..config import from_dict
    from ..errors import ConfigError, InputError
    from ..synth.darken import DarkenParams

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "darken config not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError:
        raise ConfigError(f"{path}: not valid YAML") from None
    return from_dict(DarkenParams, data, str(path))


def params_from_args(args):
    from dataclasses import replace

    from ..synth.darken import LEVELS, DarkenParams

    p = DarkenParams()
    if getattr(args, "config", None):
        p = load_params(args.config)
    if args.seed is not None:
        p = replace(p, seed=args.seed)
    if args.exposure is not None:
        p = replace(p, exposure=args.exposure)
    elif args.level is not None:
        p = replace(p, exposure=LEVELS[args.level])
    elif args.schedule is not None:
        p = replace(p, schedule=args.schedule)
    ch = {k: v for k, v in (("schedule_start", args.start_exposure), ("schedule_end", args.end_exposure),
                            ("full_well_e", args.full_well), ("read_noise_e", args.read_noise), ("gain", args.gain),
                            ("vignetting", args.vignetting), ("spot", args.spot),
                            ("motion_blur_px", args.motion_blur)) if v is not None}
    return replace(p, **ch)


def run(args) -> int:
    import time
    from pathlib import Path

    from ..io import open_sequence
    from ..synth.darken import darken_sequence
    from .common import check_output, load_recipe_from_args

    params = params_from_args(args)
    recipe = load_recipe_from_args(args)
    check_output(args.output, "file" if (args.fmt == "bag" or Path(args.output).suffix.lower() == ".bag") else "dir")
    t0 = time.perf_counter()
    with open_sequence(args.input, recipe) as seq:
        out = darken_sequence(seq, Path(args.output), params, fmt=args.fmt, overwrite=args.overwrite)
        n, fmt_in, gt = len(seq), seq.format, seq.groundtruth is not None
    dt = time.perf_counter() - t0
    what = (f"schedule {params.schedule} {params.schedule_start:g}->{params.schedule_end:g}"
            if params.schedule != "constant" else f"exposure {params.exposure:g}")
    print(f"{args.input} ({fmt_in}, {n} frames) -> {out} ({args.fmt or fmt_in}), {what}, seed {params.seed}, "
          f"in {dt:.1f} s" + (", ground truth kept" if gt else ""))
    if args.contact_sheet:
        from ..synth.contact import sequence_contact_sheet

        with open_sequence(out) as seq:
            print(f"contact sheet: {sequence_contact_sheet(seq, args.contact_sheet)}")
    return 0
