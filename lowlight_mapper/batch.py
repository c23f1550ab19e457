"""Many recordings, one run each, on Dask distributed: ``DIR/<name>/`` per recording + a summary.

By default a :class:`distributed.LocalCluster` (``workers`` processes, one thread each) runs the
recordings in parallel on this machine; ``scheduler="tcp://host:8786"`` uses an existing cluster
instead, which is how SLURM (dask-jobqueue) or Kubernetes (dask-kubernetes) clusters plug in.
The workers of such a cluster must see the recordings and the output folder at the same paths
(a shared file system). A recording that fails is reported in the summary and does not stop the
others; running the batch again resumes every run from its cache (finished runs take seconds).

Outputs: ``DIR/<name>/`` (a run directory each, see :mod:`lowlight_mapper.pipeline`),
``DIR/summary.csv`` and ``DIR/summary.html`` (status, frames, ATE where known, mesh size, time),
rewritten atomically after every finished recording.
"""

from __future__ import annotations

import csv
import html
import io
import logging
import re
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable

log = logging.getLogger(__name__)

COLUMNS = ["name", "status", "frames", "sensor", "ate_rmse_m", "fscore", "mesh_mb", "mesh_vertices", "stages_ran",
           "stages_cached", "seconds", "error", "recording", "run_dir"]


def run_names(recordings: Iterable[str | Path]) -> list[str]:
    """A folder name per recording (its stem; ``name-2``, ``name-3`` ... where stems repeat)."""
    out, seen = [], {}
    for r in recordings:
        p = Path(r)
        stem = p.with_suffix("").name if p.suffix else p.name
        if stem in ("", ".", "mav0"):  # EuRoC's mav0: name the run after the folder holding it
            stem = p.resolve().parent.name if stem == "mav0" else p.resolve().name
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", stem) or "run"
        n = seen.get(stem, 0) + 1
        seen[stem] = n
        out.append(stem if n == 1 else f"{stem}-{n}")
    return out


def row_from_summary(name: str, recording: str, run_dir: Path, summary: dict, seconds: float) -> dict:
    from .export.mesh import ply_vertex_count

    metrics = summary.get("metrics") or {}
    stages = summary.get("stages") or {}
    mesh = run_dir / "mesh.ply"
    return {
        "name": name, "status": "ok", "recording": recording, "run_dir": str(run_dir),
        "frames": (summary.get("info") or {}).get("frames"),
        "sensor": (summary.get("info") or {}).get("sensor"),
        "ate_rmse_m": metrics.get("ate_rmse_m"),
        "fscore": metrics.get("fscore"),
        "mesh_mb": round(mesh.stat().st_size / 1e6, 3) if mesh.is_file() else None,
        "mesh_vertices": ply_vertex_count(mesh) if mesh.is_file() else None,
        "stages_ran": sum(1 for s in stages.values() if s.get("status") == "ran"),
        "stages_cached": sum(1 for s in stages.values() if s.get("status") == "cached"),
        "seconds": round(seconds, 2), "error": "",
    }


def run_one(recording: str, recipe: Any, run_dir: str, overrides: list[str] | None = None,
            from_stage: str | None = None, force: Iterable[str] = (), stages=None, name: str | None = None) -> dict:
    """Run one recording (in a Dask worker); never raises: a failure becomes a row with the error.

    The run's log goes to ``run_dir/log.txt`` (and nowhere else: workers have no console).
    """
    from .pipeline import run_pipeline

    run_dir_p = Path(run_dir)
    name = name or run_dir_p.name
    t0 = time.perf_counter()
    root = logging.getLogger("lowlight_mapper")
    handler = None
    try:
        run_dir_p.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(run_dir_p / "log.txt", encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname).1s %(name)s: %(message)s"))
        root.addHandler(handler)
        if root.level == logging.NOTSET or root.level > logging.INFO:
            root.setLevel(logging.INFO)
        log.info("batch run %s: %s", name, recording)
        summary = run_pipeline(recording, recipe, run_dir_p, from_stage=from_stage, force=force,
                               overrides=overrides, stages=stages)
        return row_from_summary(name, str(recording), run_dir_p, summary, time.perf_counter() - t0)
    except BaseException as e:  # noqa: BLE001 - reported in the summary, the batch goes on
        if isinstance(e, KeyboardInterrupt):
            raise
        log.error("batch run %s failed: %s: %s", name, type(e).__name__, e)
        if handler is not None:
            handler.stream.write(traceback.format_exc())
        return failed_row(name, str(recording), run_dir_p, f"{type(e).__name__}: {e}", time.perf_counter() - t0)
    finally:
        if handler is not None:
            root.removeHandler(handler)
            handler.close()


def failed_row(name: str, recording: str, run_dir: Path, error: str, seconds: float = 0.0) -> dict:
    row = {c: None for c in COLUMNS}
    row.update(name=name, status="failed", recording=recording, run_dir=str(run_dir), error=error.splitlines()[0][:300]
               if error else "failed", seconds=round(seconds, 2), stages_ran=0, stages_cached=0)
    return row


# --------------------------------------------------------------------------------------------
# summary files
# --------------------------------------------------------------------------------------------


def summary_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})
    return buf.getvalue()


def summary_html(rows: list[dict], title: str = "lowlight-mapper batch") -> str:
    def cell(r: dict, k: str) -> str:
        v = r.get(k)
        if v is None or v == "":
            return "<td>–</td>"
        if k == "name" and r.get("status") == "ok":
            return f'<td><a href="{html.escape(r["name"])}/report.html">{html.escape(str(v))}</a></td>'
        if isinstance(v, float):
            return f'<td class="num">{v:.4g}</td>'
        cls = f' class="{v}"' if k == "status" else (' class="num"' if isinstance(v, int) else "")
        return f"<td{cls}>{html.escape(str(v))}</td>"

    cols = [c for c in COLUMNS if c not in ("recording", "run_dir")] + ["recording"]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(cell(r, c) for c in cols) + "</tr>" for r in rows)
    ok = sum(1 for r in rows if r.get("status") == "ok")
    return (
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>" + html.escape(title) + "</title>"
        "<style>body{font-family:system-ui,sans-serif;margin:24px;color:#222}table{border-collapse:collapse;"
        "font-size:13px}td,th{padding:4px 10px;border-bottom:1px solid #e3e5e8;text-align:left}th{background:#f4f5f7}"
        "td.num{text-align:right;font-variant-numeric:tabular-nums}td.ok{color:#2e7d32;font-weight:600}"
        "td.failed{color:#c62828;font-weight:600}</style></head><body>"
        f"<h1>{html.escape(title)}</h1><p>{ok} of {len(rows)} recordings mapped · {time.strftime('%Y-%m-%d %H:%M')}</p>"
        f"<table><tr>{head}</tr>{body}</table></body></html>")


def write_summary(rows: list[dict], out_dir: str | Path) -> tuple[Path, Path]:
    """``summary.csv`` and ``summary.html`` in ``out_dir``, each written atomically."""
    from .run import atomic_write_text

    out = Path(out_dir)
    return (atomic_write_text(out / "summary.csv", summary_csv(rows)),
            atomic_write_text(out / "summary.html", summary_html(rows)))


# --------------------------------------------------------------------------------------------
# the batch
# --------------------------------------------------------------------------------------------


def _resolve_recipe(recipe: Any, overrides: list[str] | None, recordings: list[str]) -> list[dict]:
    """One resolved recipe per recording, as plain dicts (workers need no recipe files).

    Loading here means a bad recipe or ``--set`` fails before any cluster starts.
    """
    from .config import Recipe, apply_overrides, from_dict, load_recipe, to_dict
    from .pipeline import auto_recipe

    out, cache = [], {}
    for r in recordings:
        name = auto_recipe(r) if recipe == "auto" else recipe
        key = id(name) if isinstance(name, Recipe) else name
        if key not in cache:
            if isinstance(name, Recipe):
                rec = from_dict(Recipe, apply_overrides(to_dict(name), overrides), "") if overrides else name
            else:
                rec = load_recipe(name, overrides)
            cache[key] = to_dict(rec)
        out.append(cache[key])
    return out


def run_batch(
    recordings: Iterable[str | Path],
    recipe: Any,
    out_dir: str | Path,
    workers: int = 2,
    scheduler: str | None = None,
    overrides: list[str] | None = None,
    from_stage: str | None = None,
    force: Iterable[str] = (),
    stages=None,
    on_result: Callable[[dict], None] | None = None,
    cluster_kwargs: dict | None = None,
) -> list[dict]:
    """Run the pipeline on every recording; returns the summary rows (in the order given).

    Args:
        recordings: recording paths (each becomes ``out_dir/<name>/``).
        recipe: recipe name / path / Recipe for all, or ``"auto"`` (per recording, by format).
        workers: LocalCluster worker processes (ignored with ``scheduler``).
        scheduler: address of an existing Dask scheduler (``tcp://host:8786``).
        on_result: called with each row as its recording finishes (the CLI prints it).
        cluster_kwargs: extra LocalCluster arguments (tests: ``host="127.0.0.1"``).
    """
    from distributed import Client, LocalCluster, as_completed

    recs = [str(Path(r).resolve()) for r in recordings]
    if not recs:
        from .errors import InputError

        raise InputError(None, "no recordings given")
    recipes = _resolve_recipe(recipe, overrides, recs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = run_names(recs)
    rows: list[dict | None] = [None] * len(recs)
    force = list(force)

    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
        log.info("batch: %d recordings on the cluster at %s", len(recs), scheduler)
    else:
        kw = dict(n_workers=max(1, int(workers)), threads_per_worker=1, processes=True, dashboard_address=None)
        kw.update(cluster_kwargs or {})
        cluster = LocalCluster(**kw)
        client = Client(cluster)
        log.info("batch: %d recordings on a local cluster of %d workers", len(recs), kw["n_workers"])
    try:
        futures = {}
        for i, (rec, name, rcp) in enumerate(zip(recs, names, recipes)):
            fut = client.submit(run_one, rec, rcp, str((out / name).resolve()), overrides=None,
                                from_stage=from_stage, force=force, stages=stages, name=name,
                                key=f"lowlight-{name}-{time.time_ns()}", pure=False, retries=0)
            futures[fut] = i
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                row = fut.result()
            except Exception as e:  # the worker died (crash, out of memory): the others go on
                row = failed_row(names[i], recs[i], out / names[i], f"worker lost: {type(e).__name__}: {e}")
            rows[i] = row
            write_summary([r for r in rows if r is not None], out)
            if on_result is not None:
                on_result(row)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    final = [r for r in rows if r is not None]
    write_summary(final, out)
    return final
