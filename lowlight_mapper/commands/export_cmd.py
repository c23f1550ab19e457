"""``lowlight-mapper export FUSE_DIR|RUN --out DIR``: meshes (PLY/OBJ/GLB), clouds, COLMAP model, plan view."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser("export", help="export mesh (PLY/OBJ/GLB), clouds, COLMAP model, trajectory and a plan view",
                       description="Export what the fuse (and refine) stages made. SOURCE is a fuse folder "
                                   "(mesh.ply, ...) or a run directory (RUN/40_fuse and RUN/30_refine are used, "
                                   "--out defaults to RUN/50_export).")
    p.add_argument("source", help="fuse output folder or run directory")
    p.add_argument("--refine", default=None, help="refine folder (sparse/, sparse.ply, trajectory.tum)")
    p.add_argument("--out", default=None, help="output folder")
    p.add_argument("--formats", default=None, help="comma-separated mesh formats: ply,obj,glb (default all)")
    p.add_argument("--no-plan", action="store_true", help="skip plan.png")
    p.add_argument("--plan-px-per-m", type=float, default=None, help="plan resolution (default 100 px/m)")
    p.add_argument("--plan-shading", choices=["height", "color"], default=None)
    add_recipe_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses
    from pathlib import Path

    from ..config import load_recipe
    from ..errors import ConfigError, InputError
    from ..export.stage import export_stage

    src = Path(args.source)
    if not src.is_dir():
        raise InputError(src, "no such folder")
    if (src / "40_fuse").is_dir():
        fuse_dir, refine_dir = src / "40_fuse", Path(args.refine) if args.refine else src / "30_refine"
        out = Path(args.out) if args.out else src / "50_export"
    elif (src / "30_refine").is_dir():  # a run without a mesh (no depth, or fusion off): model and trajectory
        fuse_dir, refine_dir = None, Path(args.refine) if args.refine else src / "30_refine"
        out = Path(args.out) if args.out else src / "50_export"
    else:
        fuse_dir, refine_dir = src, Path(args.refine) if args.refine else None
        if not args.out:
            raise InputError(src, "not a run directory (no 40_fuse/ or 30_refine/); give --out")
        out = Path(args.out)
    from .common import check_output

    check_output(out, "dir")
    recipe = load_recipe(args.recipe, args.overrides)
    changes = {}
    if args.formats:
        changes["mesh_formats"] = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    if args.no_plan:
        changes["plan_view"] = False
    if args.plan_px_per_m is not None:
        changes["plan_px_per_m"] = args.plan_px_per_m
    if args.plan_shading:
        changes["plan_shading"] = args.plan_shading
    cfg = dataclasses.replace(recipe.export, **changes)
    try:
        cfg.validate()
    except ValueError as e:
        raise ConfigError(str(e)) from None
    frames = None
    if (src / "10_enhance" / "frames").is_dir():
        from ..io.framestore import FrameStore

        frames = FrameStore(src / "10_enhance" / "frames")
    res = export_stage(cfg, fuse_dir, refine_dir if refine_dir and refine_dir.is_dir() else None, out, frames=frames)
    print(f"exported to {out} ({res['frame']} frame): {', '.join(res['files'])}")
    if "glb_has_color" in res:
        print(f"  mesh.glb vertex colours (COLOR_0): {'yes' if res['glb_has_color'] else 'NO'}")
    return 0
