"""``lowlight-mapper fuse RECORDING --trajectory TUM --out DIR``: TSDF-fuse a recording's depth into a mesh."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser("fuse", help="fuse RGB-D frames with poses into a coloured mesh (Open3D TSDF)",
                       description="Integrate every frame of RECORDING that has a pose in --trajectory (TUM, "
                                   "world_from_cam) into an Open3D VoxelBlockGrid TSDF and write mesh.ply, "
                                   "pointcloud.ply and stats.json into --out. Colour from --frames (enhanced "
                                   "frames of an enhance stage) when given, else from the recording.")
    p.add_argument("recording", help="RGB-D recording (TUM, 7-Scenes, RealSense bag, ...)")
    p.add_argument("--trajectory", required=True, help="TUM trajectory of the camera (e.g. RUN/30_refine/trajectory.tum)")
    p.add_argument("--frames", default=None, help="FrameStore folder with enhanced colour (e.g. RUN/10_enhance/frames)")
    p.add_argument("--out", required=True, help="output folder (created; files replaced atomically)")
    p.add_argument("--voxel", type=float, default=None, help="voxel size in metres (default 0.02)")
    p.add_argument("--depth-max", type=float, default=None, help="ignore depth beyond this, metres (default 4)")
    p.add_argument("--weight-threshold", type=float, default=None, help="min. observations per extracted voxel (default 3)")
    p.add_argument("--site-frame", action="store_true", help="fit the floor, make z point up")
    p.add_argument("--decimate", type=int, default=None, metavar="TRIANGLES", help="also write a decimated viewing copy")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None)
    add_recipe_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses
    from pathlib import Path

    from ..config import load_recipe
    from ..errors import InputError
    from ..fuse.stage import fuse_stage
    from ..geometry import Trajectory
    from ..io.framestore import FrameStore
    from ..io.open import open_sequence

    recipe = load_recipe(args.recipe, args.overrides)
    changes = {k: v for k, v in {"voxel_size": args.voxel, "depth_max": args.depth_max,
                                 "weight_threshold": args.weight_threshold, "decimate_triangles": args.decimate,
                                 "device": args.device}.items() if v is not None}
    if args.site_frame:
        changes["site_frame"] = True
    cfg = dataclasses.replace(recipe.fuse, **changes)
    try:
        cfg.validate()
    except ValueError as e:
        from ..errors import ConfigError

        raise ConfigError(str(e)) from None
    traj = Trajectory.read_tum(args.trajectory)
    frames = None
    if args.frames:
        if not (Path(args.frames) / "index.csv").is_file():
            raise InputError(args.frames, "not a frame store (no index.csv)")
        frames = FrameStore(args.frames)
    out = Path(args.out)
    from .common import check_output

    check_output(out, "dir", not_inside=args.recording)
    with open_sequence(args.recording, recipe) as seq:
        res = fuse_stage(cfg, seq, traj, frames, out)
    print(f"fused {res['frames_integrated']} frames -> {out / 'mesh.ply'}: {res['triangles']} triangles, "
          f"{res['area_m2']:.1f} m^2, {res['blocks']} blocks; {res['integrate_ms_per_frame']:.1f} ms/frame integration, "
          f"{res['fps']:.1f} frames/s overall, peak {res['peak_rss_mib']:.0f} MiB")
    return 0
