"""``lowlight-mapper synth --out PATH``: render a synthetic dark construction site with ground truth."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "synth", help="render a synthetic dark construction-site recording with ground truth (bag or TUM)",
        description="Generate a procedural building interior under construction (slabs, walls with openings, "
                    "columns, stairs, ramp, scaffold, rebar, stacked materials) lit by a few work lamps, and "
                    "record a robot loop through lit and dark zones at 30 Hz as a RealSense-like camera "
                    "(640x480, fx=fy=615, D435 depth errors). Writes the recording with its ground-truth "
                    "trajectory and mesh beside it (NAME.groundtruth.tum, NAME.gt_mesh.ply; in a TUM folder "
                    "groundtruth.txt and gt_mesh.ply). Rendering uses compiled kernels (numba; the first run "
                    "compiles them once: a few seconds) and keeps the site's baked lamp light maps in "
                    "~/.cache/lowlight_mapper/lightmaps (or $LOWLIGHT_MAPPER_CACHE/lightmaps; "
                    "LOWLIGHT_MAPPER_CACHE=off disables it).")
    p.add_argument("--out", required=True, help="output .bag file (format bag) or folder (format tum)")
    p.add_argument("--frames", type=int, default=300, help="number of frames at 30 Hz (default 300 = 10 s)")
    p.add_argument("--seed", type=int, default=0, help="site layout, textures, path sway and noise (default 0)")
    p.add_argument("--format", dest="fmt", choices=["bag", "tum", "7scenes"], default=None,
                   help="output format (default: bag for a .bag name, else tum)")
    p.add_argument("--width", type=int, default=640, help="image width (intrinsics scale with it; default 640)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument("--moved-wall", type=float, default=0.0, metavar="M",
                   help="second visit: move the east-bay free-standing wall by M metres along +y (e.g. 0.1)")
    p.add_argument("--lamps", type=int, default=None, help="work lamps in the lit bay (0-6; default 3)")
    p.add_argument("--ambient", type=float, default=None,
                   help="ambient irradiance, linear (default 0.02: mean grey ~10-20 in the unlit zones)")
    p.add_argument("--flicker", type=float, default=None, help="lamp flicker amplitude 0-0.5 (default 0)")
    p.add_argument("--exposure", type=float, default=None, help="camera exposure multiplier (default 1)")
    p.add_argument("--speed", type=float, default=None, help="robot speed m/s (default: one lap, 0.3-1.0)")
    p.add_argument("--no-depth-noise", action="store_true", help="exact depth (no RealSense error model)")
    p.add_argument("--texture-size", type=int, default=None, choices=[128, 256, 512, 1024],
                   help="texels per texture tile side (default 512)")
    p.add_argument("--shadow-size", type=int, default=512,
                   help="light/shadow map texel = 20.48 m / N (512: 4 cm; 0 = no shadows)")
    p.add_argument("--workers", type=int, default=None, help="frames rendered at once (default: threads, max 4)")
    p.add_argument("--contact-sheet", default=None, metavar="PNG",
                   help="also write a contact sheet of 8 frames along the path (read back from the recording)")
    p.add_argument("--overwrite", action="store_true", help="replace the output if it exists")
    p.set_defaults(func=run)


def run(args) -> int:
    import time
    from dataclasses import replace
    from pathlib import Path

    from ..synth.generate import generate
    from ..synth.path import PathConfig
    from ..synth.render import CameraModel, DepthNoise
    from ..synth.site import SiteConfig

    out = Path(args.out)
    fmt = args.fmt or ("bag" if out.suffix.lower() == ".bag" else "tum")
    from .common import check_output

    check_output(out, "file" if fmt == "bag" else "dir")
    site = SiteConfig()
    changes = {k: v for k, v in (("lamps", args.lamps), ("ambient", args.ambient), ("flicker", args.flicker),
                                             ("texture_size", args.texture_size))
               if v is not None}
    site = replace(site, **changes)
    camera = CameraModel() if args.exposure is None else CameraModel(exposure=args.exposure)
    path = PathConfig(speed_mps=args.speed)
    depth = DepthNoise(enabled=not args.no_depth_noise)
    t0 = time.perf_counter()
    written = generate(out, frames=args.frames, seed=args.seed, fmt=fmt, width=args.width, height=args.height,
                       moved_wall_offset_m=args.moved_wall, site=site, path=path, camera=camera, depth_noise=depth,
                       overwrite=args.overwrite, workers=args.workers,
                       shadow_size=args.shadow_size)
    dt = time.perf_counter() - t0
    print(f"wrote {written} ({fmt}, {args.frames} frames {args.width}x{args.height}, seed {args.seed}"
          + (f", wall moved {args.moved_wall:+.3f} m" if args.moved_wall else "")
          + f") with ground truth in {dt:.1f} s ({args.frames / dt:.1f} frames/s)")
    if args.contact_sheet:
        from ..io import open_sequence
        from ..synth.contact import sequence_contact_sheet

        with open_sequence(written) as seq:
            sheet = sequence_contact_sheet(seq, args.contact_sheet)
        print(f"contact sheet: {sheet}")
    return 0
