"""``lowlight-mapper run RECORDING --recipe R --out RUN``: the whole pipeline, resumable."""

from __future__ import annotations

from .common import add_recipe_args

STAGE_HELP = "read, enhance, track, refine, fuse, export, evaluate (or 00_read, 10_enhance, ...)"


def register(sub) -> None:
    p = sub.add_parser(
        "run", help="the whole pipeline on one recording (resumable; unchanged stages are skipped)",
        description="Read, enhance, track, refine, fuse, export and (with ground truth) evaluate one recording "
        "into a run directory. Rerunning resumes: stages whose recipe section and inputs are unchanged are "
        "skipped; a changed parameter reruns that stage and those after it.")
    p.add_argument("recording", help="recording: RealSense .bag, TUM RGB-D / 7-Scenes / EuRoC folder, images, video")
    add_recipe_args(p, default="auto")
    for a in p._actions:
        if a.dest == "recipe":
            a.help += " (default auto: the shipped recipe for the recording's format, e.g. .bag -> realsense_d435)"
    p.add_argument("--out", default=None, help="run directory (default runs/<recording name>)")
    p.add_argument("--from", dest="from_stage", default=None, metavar="STAGE",
                   help=f"rerun this stage and every one after it ({STAGE_HELP})")
    p.add_argument("--only", default=None, metavar="STAGE", help="run only this stage (earlier ones must have run)")
    p.add_argument("--force", action="append", default=[], metavar="STAGE",
                   help="rerun this stage even when up to date (repeatable)")
    p.add_argument("--no-report", action="store_true", help="do not write report.html / report.json")
    add_overlap_arg(p)
    p.add_argument("--dry-run", action="store_true",
                   help="run nothing: say which stages would run and why (changed recipe keys, code, inputs)")
    p.set_defaults(func=run)


def add_overlap_arg(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--overlap", dest="overlap", action="store_true",
                   help="run enhance and track concurrently when both run, track reading each enhanced frame as it "
                        "is written (the default; the same files as one after the other)")
    g.add_argument("--no-overlap", dest="overlap", action="store_false",
                   help="run enhance and track one after the other (also LOWLIGHT_MAPPER_OVERLAP=0)")
    p.set_defaults(overlap=None)


RUN_DIR_MARKERS = ("manifest.json", "recipe.yaml", "log.txt", "00_read")


def check_run_dir(out) -> None:
    """Refuse a run directory that cannot be one: a file, an unwritable place, or a folder holding other things.

    A run used to be written into any existing folder (beside the user's files, which a later
    ``--force`` or cleanup may then take with it), and a file or an unwritable place as ``--out``
    failed only at the first write, as "unexpected FileExistsError" / "FileNotFoundError".
    """
    from pathlib import Path

    from ..errors import InputError
    from .common import check_output

    out = Path(out)
    check_output(out, "dir")
    if out.is_dir() and any(out.iterdir()) and not any((out / m).exists() for m in RUN_DIR_MARKERS):
        raise InputError(out, "exists and is not a run directory (no manifest.json); give a new or empty folder "
                              "as --out, or the run directory of an earlier run to resume it")


def add_log_file(path):
    """Append the library's log to ``path`` (the run's ``log.txt``); returns the handler to remove."""
    import logging
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    h = logging.FileHandler(path, encoding="utf-8")
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname).1s %(name)s: %(message)s"))
    root = logging.getLogger("lowlight_mapper")
    prev = root.level or logging.WARNING
    for other in root.handlers:  # the console keeps its level (-q: warnings only) ...
        if other.level == logging.NOTSET:
            other.setLevel(prev)
    root.setLevel(min(prev, logging.INFO))  # ... while the file always gets INFO (DEBUG under -vv)
    h.setLevel(min(prev, logging.INFO))
    root.addHandler(h)
    return h


def print_summary(summary: dict, out) -> None:
    from pathlib import Path

    root = Path(summary["run_dir"])
    print(f"run directory: {root}")
    for name, st in summary["stages"].items():
        if st["status"] == "not applicable":
            print(f"  {name:<12} not applicable ({st.get('reason')})")
        else:
            cpu = f"  (CPU {st['cpu_seconds']:.1f} s)" if st.get("cpu_seconds") and st["status"] == "ran" else ""
            if cpu and st.get("overlapped_with"):
                cpu = f"  (CPU {st['cpu_seconds']:.1f} s, whole process; ran alongside {st['overlapped_with']})"
            if cpu and st.get("peak_rss_mib"):
                cpu += f"  peak {st['peak_rss_mib']:.0f} MiB"
            print(f"  {name:<12} {st['status']:<7} {st['seconds']:8.1f} s{cpu}")
    rt = summary.get("realtime")
    if rt:
        how = ("wall, start to end" if rt.get("measured") == "span" else "sum of the stages")
        if rt.get("overlapped"):
            how += "; " + ", ".join(" and ".join(n.split("_", 1)[1] for n in p) for p in rt["overlapped"]) + \
                f" overlapped: the stage times add up to {rt['stage_seconds_sum']:.1f} s"
        print(f"  mapping ({' + '.join(n.split('_', 1)[1] for n in rt['stages'])}): {rt['seconds']:.1f} s ({how}), "
              f"CPU {rt['cpu_seconds']:.1f} s, for a {rt['recording_seconds']:.1f} s recording = "
              f"{rt['realtime_factor']:.2f} x real time ({rt['ms_per_frame']:.1f} ms/frame; load average "
              f"{rt['load_avg_1min']})")
    for name in ("trajectory.tum", "mesh.ply", "mesh.glb", "sparse", "report.html"):
        if (root / name).exists():
            print(f"  {name:<15} {root / name}")
    m = summary.get("metrics") or {}
    parts = []
    if m.get("ate_rmse_m") is not None:
        parts.append(f"ATE RMSE {m['ate_rmse_m']:.3f} m ({m.get('align', '')})")
    if m.get("fscore") is not None:
        parts.append(f"mesh F-score@{m.get('fscore_threshold_m', 0.02) * 100:.0f}cm {m['fscore']:.3f}")
    if parts:
        print("  " + ", ".join(parts))


def run(args) -> int:
    import logging
    import shlex
    import sys
    from pathlib import Path

    from ..errors import InputError
    from ..pipeline import auto_recipe, run_pipeline

    recording = Path(args.recording)
    recipe = args.recipe
    if recipe == "auto":
        recipe = auto_recipe(recording)
        logging.getLogger("lowlight_mapper").info("recipe: %s", recipe or "built-in defaults")
    out = Path(args.out) if args.out else Path("runs") / recording.with_suffix("").name
    if not recording.exists():
        raise InputError(recording, "no such recording")
    check_run_dir(out)
    if not out.exists():
        from ..config import load_recipe
        from ..io.open import FORMATS, check_recipe_format, detect_format

        # not a recording at all (an empty folder, a text file), or one the recipe does not read: say so
        # before a run directory is made for it
        rec = load_recipe(recipe, args.overrides)
        if rec.reader.format == "auto":
            detect_format(recording)
        elif rec.reader.format in FORMATS:
            check_recipe_format(recording, rec.reader.format, rec)
    if args.dry_run:
        plan = run_pipeline(recording, recipe, out, from_stage=args.from_stage, only=args.only, force=args.force,
                            overrides=args.overrides, dry_run=True)
        print(f"run directory: {plan['run_dir']} (recipe {plan['recipe']}); dry run, nothing ran")
        for row in plan["plan"]:
            print(f"  {row['stage']:<12} {row['status']:<15} {row['why']}")
        return 0
    from ..errors import StageError
    from ..run import RunDir

    if RunDir.locked_by_another(out):
        # refused before its log lines go into the other run's log.txt
        raise StageError(f"{out}: another run is using this run directory")
    handler = add_log_file(out / "log.txt")
    cmd = sys.argv[1:] if Path(sys.argv[0]).name == "lowlight-mapper" else [
        "run", str(recording), "--out", str(out), *(["--recipe", str(args.recipe)] if args.recipe else []),
        *[f"--set={o}" for o in args.overrides]]
    logging.getLogger("lowlight_mapper.commands").info("command: %s", shlex.join(["lowlight-mapper"] + cmd))
    try:
        summary = run_pipeline(recording, recipe, out, from_stage=args.from_stage, only=args.only, force=args.force,
                               overrides=args.overrides, report=not args.no_report, overlap=args.overlap)
    except KeyboardInterrupt:
        handler.stream.write("run interrupted (Ctrl-C): the stage that was running left nothing behind; "
                             "rerun the same command to resume from it\n")
        handler.flush()
        raise
    except Exception as e:
        import traceback

        handler.stream.write(f"run failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
        handler.flush()
        raise
    finally:
        logging.getLogger("lowlight_mapper").removeHandler(handler)
        handler.close()
    print_summary(summary, out)
    return 0
