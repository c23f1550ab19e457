"""``lowlight-mapper eval EST GT``: ATE and RPE of an estimated trajectory against ground truth."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser("eval", help="trajectory error (ATE, RPE) of an estimate against ground truth",
                       description="EST: a TUM trajectory file (t tx ty tz qx qy qz qw, world_from_cam) or a run "
                                   "directory (its latest trajectory.tum). GT: a TUM file, an EuRoC "
                                   "state_groundtruth_estimate0/data.csv, or a recording with ground truth "
                                   "(EuRoC, TUM, 7-Scenes, .bag with a sidecar). Poses are associated by nearest "
                                   "timestamp within --max-dt, aligned with Umeyama, and reported in metres / "
                                   "degrees (the numbers agree with evo_ape / evo_rpe).")
    p.add_argument("est", help="estimated trajectory (TUM file or run directory)")
    p.add_argument("gt", help="ground truth (TUM file, EuRoC data.csv, or recording)")
    p.add_argument("--align", choices=["sim3", "se3", "none"], default=None,
                   help="alignment (default: the recipe's evaluate.align, sim3)")
    p.add_argument("--max-dt", type=float, default=None, help="association window, s (default: evaluate.max_dt, 0.02)")
    p.add_argument("--offset", type=float, default=0.0, help="time offset added to GT timestamps, s")
    p.add_argument("--rpe-delta", type=float, default=None, help="RPE pair distance (default: evaluate.rpe_delta)")
    p.add_argument("--rpe-unit", choices=["frames", "m"], default="frames", help="unit of --rpe-delta")
    p.add_argument("--all-pairs", action="store_true", help="RPE over every start pose, not consecutive pairs")
    p.add_argument("--json", dest="json_out", default=None, metavar="OUT",
                   help="also write the numbers as JSON to OUT ('-' = stdout only)")
    p.add_argument("--plot", default=None, metavar="PNG", help="save a top view and the error over time")
    add_recipe_args(p)
    p.set_defaults(func=run)


def _find_run_trajectory(d):
    from ..errors import InputError

    cands = sorted(d.glob("*/trajectory.tum"))
    if (d / "trajectory.tum").is_file():
        return d / "trajectory.tum"
    if not cands:
        raise InputError(d, "a folder without trajectory.tum (expected a run directory or a TUM file)")
    return cands[-1]  # highest-numbered stage: the most refined trajectory


def load_groundtruth(path, recipe=None):
    """Ground truth from a TUM file, an EuRoC data.csv, or a recording (returns Trajectory, description)."""
    from pathlib import Path

    from ..errors import InputError
    from ..geometry import Trajectory

    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_file() and p.suffix.lower() == ".csv":
        from ..io.euroc import read_groundtruth_csv

        return read_groundtruth_csv(p), "EuRoC body poses (data.csv)"
    if p.is_dir() and (p / "rgb.txt").is_file() and (p / "groundtruth.txt").is_file():
        return Trajectory.read_tum(p / "groundtruth.txt"), "TUM folder groundtruth.txt"
    if p.is_file() and p.suffix.lower() not in (".bag",) and p.suffix.lower() not in (".mp4", ".avi", ".mov", ".mkv"):
        return Trajectory.read_tum(p), "TUM file"
    from ..io import open_sequence

    with open_sequence(p, recipe) as seq:
        if seq.groundtruth is None:
            raise InputError(p, f"this {seq.format} recording has no ground truth")
        return seq.groundtruth, f"{seq.format} recording ground truth at frame times"


def run(args) -> int:
    import json
    from pathlib import Path

    from ..errors import InputError
    from ..evaluate.ate import ate, rpe
    from ..geometry import Trajectory
    from .common import load_recipe_from_args

    recipe = load_recipe_from_args(args)
    _check_outputs(args)
    ev = recipe.evaluate
    align = args.align or ev.align
    max_dt = args.max_dt if args.max_dt is not None else ev.max_dt
    delta = args.rpe_delta if args.rpe_delta is not None else ev.rpe_delta
    est_path = Path(args.est)
    if est_path.is_dir():
        est_path = _find_run_trajectory(est_path)
    est = Trajectory.read_tum(est_path)
    gt, gt_kind = load_groundtruth(args.gt, recipe)
    try:
        a = ate(est, gt, align=align, max_dt=max_dt, offset=args.offset)
    except InputError as e:  # name the estimate and the truth it was compared with
        if e.path is not None:
            raise
        raise InputError(est_path, f"{e.problem} (ground truth {args.gt})") from None
    try:
        r = rpe(est, gt, delta=delta, unit=args.rpe_unit, align=align, max_dt=max_dt, all_pairs=args.all_pairs,
                offset=args.offset)
    except InputError as e:
        r = None
        rpe_problem = e.problem
    out = {"est": str(est_path), "gt": str(args.gt), "gt_kind": gt_kind, "align": align, "max_dt": max_dt,
           "ate": a.to_dict(), "rpe": None if r is None else r.to_dict()}
    if args.plot:
        from ..evaluate.ate import plot_ate

        plot_ate(a, args.plot, title=f"{est_path.name}: ATE rmse {a.rmse:.4f} m ({align})")
    if args.json_out == "-":
        print(json.dumps(out, indent=2))
        return 0
    print(f"est  {est_path}  ({len(est)} poses)")
    print(f"gt   {args.gt}  ({len(gt)} poses, {gt_kind})")
    print(f"matched {a.n_matched} poses within {max_dt} s; align {align}"
          + (f", scale {a.scale:.6f}" if align == "sim3" else ""))
    cols = ("rmse", "mean", "median", "std", "min", "max")
    print(f"{'':<14}" + "".join(f"{c:>10}" for c in cols))
    print(f"{'ATE [m]':<14}" + "".join(f"{a[c]:>10.4f}" for c in cols))
    if r is not None:
        lbl = f"{r.delta:g} {'fr' if r.unit == 'frames' else 'm'}"
        print(f"{'RPE [m]':<14}" + "".join(f"{r.trans[c]:>10.4f}" for c in cols) + f"   ({r.n_pairs} pairs, {lbl})")
        print(f"{'RPE [deg]':<14}" + "".join(f"{r.rot[c]:>10.4f}" for c in cols))
    else:
        print(f"RPE: {rpe_problem}")
    if args.json_out:
        jp = Path(args.json_out)
        tmp = jp.with_name(jp.name + ".tmp")
        jp.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(out, indent=2) + "\n")
        tmp.replace(jp)
        print(f"wrote {jp}")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def _check_outputs(args) -> None:
    """``--plot`` / ``--json`` checked before the work: ``--plot ate.xyz`` used to write PNG bytes under that
    name, and an unwritable place failed after the evaluation naming a temporary file (``ate.png.tmp.png``)."""
    from pathlib import Path

    from ..errors import InputError
    from .common import check_output

    if args.plot:
        if Path(args.plot).suffix.lower() != ".png":
            raise InputError(args.plot, "the plot is written as PNG: give a name ending in .png")
        check_output(args.plot, "file")
    if args.json_out and args.json_out != "-":
        check_output(args.json_out, "file")
