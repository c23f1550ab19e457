"""``lowlight-mapper batch RECORDINGS... --recipe R --out DIR``: one run per recording on Dask."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser(
        "batch", help="map many recordings (one run each) on a Dask cluster; summary.csv / summary.html",
        description="One pipeline run per recording in DIR/<name>/, in parallel on a local Dask cluster "
        "(--workers) or an existing one (--scheduler, e.g. started by dask-jobqueue on SLURM). A failing "
        "recording is reported and the others go on; rerunning resumes every run from its cache.")
    p.add_argument("recordings", nargs="+", help="recordings (.bag files, dataset folders ...)")
    add_recipe_args(p, default="auto")
    for a in p._actions:
        if a.dest == "recipe":
            a.help += " (default auto: the shipped recipe for the recording's format, e.g. .bag -> realsense_d435)"
    p.add_argument("--out", required=True, help="batch folder: DIR/<name>/ per recording, DIR/summary.{csv,html}")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=2, help="local worker processes, one thread each (default 2)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="use an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 (workers must share the file system)")
    p.add_argument("--from", dest="from_stage", default=None, metavar="STAGE", help="rerun from this stage in every run")
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="rerun this stage in every run")
    p.set_defaults(func=run)


def _fmt(v, spec: str = "") -> str:
    if v is None or v == "":
        return "–"
    return format(v, spec) if spec else str(v)


def run(args) -> int:
    from ..batch import run_batch

    def show(row: dict) -> None:
        if row["status"] == "ok":
            print(f"  ok      {row['name']}: {row['frames']} frames, ATE {_fmt(row['ate_rmse_m'], '.3f')} m, "
                  f"mesh {_fmt(row['mesh_mb'], '.1f')} MB, {row['seconds']:.0f} s", flush=True)
        else:
            print(f"  FAILED  {row['name']}: {row['error']}", flush=True)

    from .common import check_output

    check_output(args.out, "dir")
    print(f"batch: {len(args.recordings)} recordings -> {args.out}", flush=True)
    rows = run_batch(args.recordings, args.recipe, args.out, workers=args.workers, scheduler=args.scheduler,
                     overrides=args.overrides, from_stage=args.from_stage, force=args.force, on_result=show)
    failed = [r for r in rows if r["status"] != "ok"]
    print(f"{len(rows) - len(failed)} of {len(rows)} mapped; summary: {args.out}/summary.csv, {args.out}/summary.html")
    return 1 if failed else 0
