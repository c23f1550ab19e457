#!/usr/bin/env python3
"""Map many recordings at once on Dask (a local cluster, or an existing one with --scheduler).

    python examples/batch_on_dask.py REC1.bag REC2.bag ... [--out runs/example_batch] [--workers 2]
    python examples/batch_on_dask.py /data/*.bag --scheduler tcp://head-node:8786

On SLURM, start the cluster with dask-jobqueue and hand its address over (the workers must see
the recordings and the output folder at the same paths):

    from dask_jobqueue import SLURMCluster
    cluster = SLURMCluster(cores=4, memory="16GB"); cluster.scale(jobs=8)
    run_batch(recordings, "realsense_d435", "/scratch/maps", scheduler=cluster.scheduler_address)

Without recordings, two short synthetic ones are rendered (one of them a copy cut in half, so a
broken recording shows how failures are reported without stopping the others).
"""

import argparse
from pathlib import Path

from lowlight_mapper.batch import run_batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="*")
    ap.add_argument("--out", default="runs/example_batch")
    ap.add_argument("--recipe", default="auto", help="recipe for all, or auto (by each recording's format)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None)
    args = ap.parse_args()
    recs = [Path(r) for r in args.recordings]
    if not recs:
        from lowlight_mapper.synth.generate import generate

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        good = out / "inputs" / "site_a.bag"
        if not good.exists():
            generate(good, frames=60, seed=1, fmt="bag", width=320, height=240)
        broken = out / "inputs" / "site_truncated.bag"
        data = good.read_bytes()
        broken.write_bytes(data[: len(data) // 2])
        recs = [good, broken]
    rows = run_batch(recs, args.recipe, args.out, workers=args.workers, scheduler=args.scheduler,
                     on_result=lambda r: print(f"  {r['status']:<6} {r['name']}: {r['error'] or r['frames']}"))
    print(f"{sum(r['status'] == 'ok' for r in rows)} of {len(rows)} mapped; see {args.out}/summary.html")


if __name__ == "__main__":
    main()
