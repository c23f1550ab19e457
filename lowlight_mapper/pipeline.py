"""The whole pipeline: the stage list and :func:`run_pipeline`.

Stages run in this order, each in its own folder of the run directory (``RUN/``)::

    00_read      info.json (what the recording holds: Sequence.info())
    10_enhance   frames/ (enhanced FrameStore), brightness.csv
    20_track     trajectory.tum, frames.csv, keyframes.txt, tracks.npz, intrinsics.json
    30_refine    sparse/, trajectory.tum, sparse.ply, loops.txt, stats.json
    40_fuse      mesh.ply, pointcloud.ply, stats.json            (recordings with depth)
    50_export    mesh.{ply,obj,glb}, plan.png, sparse/, trajectory.tum   (when there is a mesh)
    60_evaluate  metrics.json                                    (recordings with ground truth)

Each stage goes through :meth:`lowlight_mapper.run.RunDir.run_stage`: its cache key is the hash of
the stage name, the stage code version (``STAGE_VERSION`` of its module), its resolved recipe
section(s) and the keys of the stages it reads (the read stage: the digest of the recording and
of its ground-truth files). An unchanged stage is skipped; a changed parameter reruns that stage
and every stage after it that reads it; a killed run resumes at the stage it was in.

After the stages, the run directory's top level gets what users look for, each replaced
atomically: ``trajectory.tum``, ``mesh.ply``, ``mesh.glb``, ``sparse/``, ``report.json`` and
``report.html``; and ``recipe.yaml``, the resolved recipe.

Python use::

    from lowlight_mapper.pipeline import run_pipeline
    summary = run_pipeline("site.bag", "synthetic_site", "runs/site")
    print(summary["metrics"].get("ate_rmse_m"))
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from .errors import ConfigError, InputError, StageError
from .run import RunDir, StageResult, atomic_write_json, atomic_write_text, digest_path

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# context handed to every stage adapter
# --------------------------------------------------------------------------------------------


class StageContext:
    """What a stage adapter may use: the recipe, the recording (opened on first use), stage dirs."""

    def __init__(self, recording: Path, recipe: Any, run: RunDir):
        self.recording = Path(recording)
        self.recipe = recipe
        self.run = run
        self.done: list[str] = []  # stages complete (run or cached) in this invocation, in order
        self._seq = None

    @property
    def seq(self):
        """The recording as a :class:`~lowlight_mapper.io.base.Sequence` (opened once, lazily)."""
        if self._seq is None:
            from .io.open import open_sequence

            self._seq = open_sequence(self.recording, self.recipe)
        return self._seq

    def dir(self, stage: str) -> Path:
        return self.run.stage_dir(stage)

    def info(self) -> dict:
        """``00_read/info.json`` (the recording's ``Sequence.info()``)."""
        f = self.dir("00_read") / "info.json"
        if f.is_file():
            return json.loads(f.read_text())
        return {}

    def close(self) -> None:
        if self._seq is not None:
            try:
                self._seq.close()
            finally:
                self._seq = None


@dataclass(frozen=True)
class Stage:
    """One pipeline stage.

    Attributes:
        name: folder name, e.g. ``"20_track"`` (the number orders the stages).
        sections: recipe sections whose resolved values enter the cache key.
        needs: stages whose outputs this stage reads (their keys enter its cache key).
        run: ``run(ctx, out_dir) -> dict`` writes the stage's files into ``out_dir``.
        module: module holding the stage function; its ``STAGE_VERSION`` (default 1) is the code version.
        applies: ``applies(ctx) -> str | None``: None when the stage runs, else why it does not.
        optional_needs: stages read when present (not applicable ones are left out of the key).
    """

    name: str
    sections: tuple[str, ...]
    needs: tuple[str, ...]
    run: Callable[[StageContext, Path], dict | None]
    module: str | None = None
    version: int | str | None = None
    applies: Callable[[StageContext], str | None] | None = None
    optional_needs: tuple[str, ...] = ()

    @property
    def short(self) -> str:
        return self.name.split("_", 1)[1] if "_" in self.name else self.name

    def code_version(self) -> str:
        if self.version is not None:
            return str(self.version)
        if self.module:
            mod = importlib.import_module(self.module)
            return str(getattr(mod, "STAGE_VERSION", getattr(mod, "VERSION", 1)))
        return "1"


# --------------------------------------------------------------------------------------------
# the real stages (thin adapters to the stage functions of ARCHITECTURE.md)
# --------------------------------------------------------------------------------------------


def _stage_fn(module: str, fn: str) -> Callable:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and module.startswith(e.name):
            raise StageError(f"{module}: stage not available in this build") from None
        raise
    return getattr(mod, fn)


def _read(ctx: StageContext, out: Path) -> dict:
    info = ctx.seq.info()
    if info.get("frames", 0) < 2:
        raise InputError(ctx.recording, f"only {info.get('frames', 0)} frame(s): nothing to map")
    atomic_write_json(out / "info.json", info)
    return {"frames": info.get("frames"), "sensor": info.get("sensor"), "groundtruth": info.get("groundtruth"),
            "files": ["info.json"]}


def _enhance(ctx: StageContext, out: Path) -> dict | None:
    return _stage_fn("lowlight_mapper.enhance.stage", "enhance_stage")(ctx.recipe.enhance, ctx.seq, out)


def _frames(ctx: StageContext):
    from .io.framestore import FrameStore

    return FrameStore(ctx.dir("10_enhance") / "frames")


def _track(ctx: StageContext, out: Path) -> dict | None:
    fn = _stage_fn("lowlight_mapper.track.stage", "track_stage")
    return fn(ctx.recipe.track, ctx.seq, _frames(ctx), out)


def _refine(ctx: StageContext, out: Path) -> dict | None:
    fn = _stage_fn("lowlight_mapper.refine.stage", "refine_stage")
    return fn(ctx.recipe.refine, ctx.seq, _frames(ctx), ctx.dir("20_track"), out)


def best_trajectory_path(run_root: str | Path) -> Path | None:
    """The most refined trajectory of a run: export's, refine's, then track's."""
    root = Path(run_root)
    for rel in ("50_export/trajectory.tum", "30_refine/trajectory.tum", "20_track/trajectory.tum"):
        if (root / rel).is_file():
            return root / rel
    return None


def _fuse(ctx: StageContext, out: Path) -> dict | None:
    from .geometry import Trajectory

    src = ctx.dir("30_refine") / "trajectory.tum"
    if not src.is_file():
        src = ctx.dir("20_track") / "trajectory.tum"
    fn = _stage_fn("lowlight_mapper.fuse.stage", "fuse_stage")
    return fn(ctx.recipe.fuse, ctx.seq, Trajectory.read_tum(src), _frames(ctx), out)


def _export(ctx: StageContext, out: Path) -> dict | None:
    fn = _stage_fn("lowlight_mapper.export.stage", "export_stage")
    return fn(ctx.recipe.export, ctx.dir("40_fuse"), ctx.dir("30_refine"), out, frames=_frames(ctx))


def _evaluate(ctx: StageContext, out: Path) -> dict | None:
    fn = _stage_fn("lowlight_mapper.evaluate.stage", "evaluate_stage")
    dirs = {s: ctx.dir(s) for s in ctx.done}  # never a stale folder of a stage that did not apply
    return fn(ctx.recipe.evaluate, ctx.seq, dirs, out)


def _applies_fuse(ctx: StageContext) -> str | None:
    if not ctx.recipe.fuse.enabled:
        return "fuse.enabled is false"
    if "depth" not in ctx.info().get("streams", []):
        return "the recording has no depth"
    return None


def _applies_evaluate(ctx: StageContext) -> str | None:
    info = ctx.info()
    if not info.get("groundtruth") and not info.get("gt_mesh"):
        return "the recording has no ground truth"
    return None


STAGES: list[Stage] = [
    Stage("00_read", ("reader", "camera"), (), _read, version=1),
    Stage("10_enhance", ("enhance",), ("00_read",), _enhance, module="lowlight_mapper.enhance.stage"),
    Stage("20_track", ("track",), ("00_read", "10_enhance"), _track, module="lowlight_mapper.track.stage"),
    Stage("30_refine", ("refine",), ("00_read", "10_enhance", "20_track"), _refine,
          module="lowlight_mapper.refine.stage"),
    Stage("40_fuse", ("fuse",), ("00_read", "10_enhance", "30_refine"), _fuse, module="lowlight_mapper.fuse.stage",
          applies=_applies_fuse),
    Stage("50_export", ("export",), ("30_refine", "40_fuse"), _export, module="lowlight_mapper.export.stage",
          applies=lambda ctx: _applies_fuse(ctx) and f"no mesh to export ({_applies_fuse(ctx)})"),
    Stage("60_evaluate", ("evaluate",), ("00_read", "20_track", "30_refine"), _evaluate,
          module="lowlight_mapper.evaluate.stage", applies=_applies_evaluate, optional_needs=("40_fuse", "50_export")),
]


def stage_names(stages: Iterable[Stage] | None = None) -> list[str]:
    return [s.name for s in (STAGES if stages is None else stages)]


def resolve_stage(name: str, stages: Iterable[Stage] | None = None) -> str:
    """``"track"``, ``"20"`` or ``"20_track"`` -> ``"20_track"``; ConfigError when unknown."""
    names = stage_names(stages)
    for n in names:
        if name in (n, n.split("_", 1)[-1], n.split("_", 1)[0]):
            return n
    raise ConfigError(f"unknown stage {name!r} (stages: {', '.join(n.split('_', 1)[-1] for n in names)})")


FORMAT_RECIPES = {"bag": "realsense_d435", "tum": "tum_rgbd", "7scenes": "sevenscenes", "euroc": "euroc_mono"}


def auto_recipe(recording: str | Path) -> str | None:
    """Name of the shipped recipe for the recording's format (None: the built-in defaults)."""
    from .io.open import detect_format

    try:
        fmt = detect_format(recording)
    except InputError:
        return None
    return FORMAT_RECIPES.get(fmt)


# --------------------------------------------------------------------------------------------
# the recording's digest
# --------------------------------------------------------------------------------------------


def sidecar_files(recording: str | Path) -> list[Path]:
    """Ground truth beside a recording file (``X.groundtruth.tum``, ``X.gt_mesh.ply``; ARCHITECTURE.md)."""
    p = Path(recording)
    if p.is_dir():
        return []  # inside the folder: covered by the folder's digest
    stem = p.with_suffix("")
    return [c for c in (Path(f"{stem}.groundtruth.tum"), Path(f"{stem}.gt_mesh.ply")) if c.is_file()]


def recording_digest(recording: str | Path) -> dict[str, str]:
    """Digests of the recording and its ground-truth sidecar files (the read stage's inputs)."""
    p = Path(recording)
    if not p.exists():
        raise InputError(p, "no such recording")
    out = {"recording": digest_path(p)}
    for s in sidecar_files(p):
        out[s.name.split(".", 1)[1]] = digest_path(s)
    return out


# --------------------------------------------------------------------------------------------
# top-level outputs
# --------------------------------------------------------------------------------------------


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def publish(src: Path | None, dst: Path) -> bool:
    """Make ``dst`` a copy (hard link where possible) of file or folder ``src``, atomically.

    ``src`` None or missing: a stale ``dst`` from an earlier run is removed. Returns True when published.
    """
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
    if src is None or not src.exists():
        if dst.is_dir():
            shutil.rmtree(dst)
        elif dst.exists():
            dst.unlink()
        return False
    if src.is_dir():
        shutil.copytree(src, tmp, copy_function=lambda s, d: _link_or_copy(Path(s), Path(d)))
        if dst.exists():
            old = dst.with_name(f".{dst.name}.old-{os.getpid()}")
            if old.exists():
                shutil.rmtree(old)
            os.replace(dst, old)
            os.replace(tmp, dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dst)
    else:
        _link_or_copy(src, tmp)
        if dst.is_dir():
            shutil.rmtree(dst)
        os.replace(tmp, dst)
    return True


def _first(*paths: Path) -> Path | None:
    for p in paths:
        if p.exists():
            return p
    return None


def publish_outputs(root: Path, done: Iterable[str] | None = None) -> dict[str, str | None]:
    """Top-level ``trajectory.tum``, ``mesh.ply``, ``mesh.glb``, ``sparse/`` from the stage folders.

    ``done``: the stages complete in this run (default: every complete folder); a folder left from an
    earlier run with another recipe (e.g. a mesh when this recipe fuses none) never feeds the top level.
    """
    ex, rf, fu = root / "50_export", root / "30_refine", root / "40_fuse"
    done_set = None if done is None else set(done)

    def ok(*cands: Path) -> list[Path]:
        """Candidates in complete stage folders of this run."""
        return [c for c in cands if (c.parent / ".stage.json").is_file()
                and (done_set is None or c.parent.name in done_set)]

    published = {}
    pick = {
        "trajectory.tum": _first(*ok(ex / "trajectory.tum", rf / "trajectory.tum", root / "20_track" / "trajectory.tum")),
        "mesh.ply": _first(*ok(ex / "mesh.ply", fu / "mesh.ply")),
        "mesh.glb": _first(*ok(ex / "mesh.glb")),
        "sparse": _first(*ok(ex / "sparse", rf / "sparse")),
    }
    for name, src in pick.items():
        published[name] = str(src.relative_to(root)) if publish(src, root / name) else None
    return published


# --------------------------------------------------------------------------------------------
# run_pipeline
# --------------------------------------------------------------------------------------------


def _load(recipe: Any, overrides: list[str] | None):
    from .config import Recipe, apply_overrides, from_dict, load_recipe, to_dict

    if isinstance(recipe, dict):  # a resolved recipe as plain data (batch workers get it so)
        recipe = from_dict(Recipe, recipe, "")
    if isinstance(recipe, Recipe):
        if overrides:
            try:
                return from_dict(Recipe, apply_overrides(to_dict(recipe), overrides), "")
            except ConfigError as e:
                raise ConfigError(f"recipe {recipe.name}: {str(e).lstrip('.: ')}") from None
        return recipe
    return load_recipe(recipe, overrides)


def _section_config(recipe: Any, sections: tuple[str, ...]) -> dict:
    from .config import to_dict

    return {s: to_dict(getattr(recipe, s)) for s in sections}


def run_pipeline(
    recording: str | Path,
    recipe: Any = None,
    out_dir: str | Path | None = None,
    from_stage: str | None = None,
    only: str | None = None,
    force: Iterable[str] = (),
    overrides: list[str] | None = None,
    stages: list[Stage] | None = None,
    report: bool = True,
    dry_run: bool = False,
) -> dict:
    """Run (or resume) the pipeline on one recording; returns the summary written to ``report.json``.

    Args:
        recording: the recording (any format ``open_sequence`` reads). Only read, never written.
        recipe: a :class:`~lowlight_mapper.config.Recipe` (or its plain dict), a recipe name, a YAML path,
            ``"auto"`` (the shipped recipe for the recording's format) or None (built-in defaults).
        out_dir: the run directory (created; default ``runs/<recording name>``).
        from_stage: rerun this stage and every stage after it even when up to date.
        only: run only this stage (the stages it reads must be complete in ``out_dir``).
        force: rerun these stages even when up to date (the stages after them rerun only if their inputs changed).
        overrides: ``key=value`` strings applied to the recipe (``--set``).
        stages: the stage list (default :data:`STAGES`; tests pass their own).
        report: write ``report.json`` / ``report.html`` at the end.
        dry_run: run nothing, write nothing but the run folder; return ``{"plan": [{stage, status, why}]}``
            saying which stages would run and why (changed keys of the recipe, code version, inputs).
    """
    from .config import dump_recipe

    recording = Path(recording)
    if not recording.exists():
        raise InputError(recording, "no such recording")
    stages = STAGES if stages is None else stages
    if isinstance(recipe, str) and recipe == "auto":
        recipe = auto_recipe(recording)
        log.info("recipe for %s: %s", recording.name, recipe or "built-in defaults")
    rec = _load(recipe, overrides)
    root = Path(out_dir) if out_dir is not None else Path("runs") / recording.with_suffix("").name
    try:
        if root.resolve() == recording.resolve() or recording.resolve() in root.resolve().parents:
            raise InputError(root, "the run directory must not be inside the recording")
    except OSError:
        pass
    names = stage_names(stages)
    from_name = resolve_stage(from_stage, stages) if from_stage else None
    only_name = resolve_stage(only, stages) if only else None
    forced = {resolve_stage(f, stages) for f in force}
    if from_name:
        forced |= set(names[names.index(from_name):])

    run = RunDir(root)
    t_start = time.perf_counter()
    plan: list[dict] = []
    with run.lock():
        if not dry_run:
            passive_openmp()
        if not dry_run and stages is STAGES and os.environ.get("LOWLIGHT_MAPPER_WARM_IMPORTS", "1") != "0":
            warm_imports()
        if not dry_run:
            atomic_write_text(root / "recipe.yaml", dump_recipe(rec))
        digests = recording_digest(recording)
        from . import __version__

        if not dry_run:
            run.set_meta(recording=str(recording.resolve()), recipe=rec.name, lowlight_mapper=__version__,
                         started=time.strftime("%Y-%m-%dT%H:%M:%S"), recording_digest=digests["recording"])
        ctx = StageContext(recording, rec, run)
        results: dict[str, StageResult] = {}
        not_applicable: dict[str, str] = {}
        try:
            for st in stages:
                why = st.applies(ctx) if st.applies else None
                if why:
                    log.info("stage %s: not applicable (%s)", st.name, why)
                    not_applicable[st.name] = why
                    if dry_run:
                        plan.append({"stage": st.name, "status": "not applicable", "why": why})
                    else:
                        run.mark_stage(st.name, "not applicable", reason=why)
                    continue
                if only_name and st.name != only_name:
                    if names.index(st.name) > names.index(only_name):
                        continue  # later stages may now be stale: they neither run nor feed the top level
                    key = run.completed_key(st.name)
                    if key is None:
                        raise StageError(f"--only {only_name}: stage {st.name} has not run in {root} yet "
                                         f"(run without --only first)")
                    results[st.name] = _cached_result(run, st.name)
                    ctx.done.append(st.name)
                    continue
                inputs = dict(digests) if not st.needs else {}
                for need in st.needs + st.optional_needs:
                    if need in not_applicable or need not in names:
                        continue
                    if need in results:
                        inputs[need] = results[need].key
                    elif need in st.needs:
                        raise StageError(f"stage {st.name} needs {need}, which did not run")
                if dry_run:
                    version, cfg = st.code_version(), _section_config(rec, st.sections)
                    status, why = run.explain(st.name, version, cfg, inputs, force=st.name in forced)
                    plan.append({"stage": st.name, "status": status, "why": why})
                    key = RunDir.stage_key(st.name, version, cfg, inputs)
                    results[st.name] = StageResult(st.name, run.stage_dir(st.name), key, status == "up to date",
                                                   0.0, {})
                    if status != "up to date" and st.name == "00_read":
                        plan.append({"stage": "...", "status": "unknown",
                                     "why": "which later stages apply is known once the recording is read"})
                        break
                    continue
                res = run.run_stage(st.name, st.code_version(), _section_config(rec, st.sections), inputs,
                                    lambda tmp, st=st: st.run(ctx, tmp), force=st.name in forced)
                results[st.name] = res
                ctx.done.append(st.name)
        finally:
            ctx.close()
        if dry_run:
            return {"run_dir": str(root.resolve()), "recipe": rec.name, "plan": plan}
        published = publish_outputs(root, ctx.done)
        summary = build_summary(root, results, not_applicable, published, time.perf_counter() - t_start)
        if report:
            atomic_write_json(root / "report.json", summary)
            try:
                from .export.report import write_report

                write_report(root, summary, root / "report.html")
            except Exception as e:  # the report must never lose a finished run
                log.warning("report.html not written: %s: %s", type(e).__name__, e)
                log.debug("report failure", exc_info=True)
        run.set_meta(finished=time.strftime("%Y-%m-%dT%H:%M:%S"))
    return summary


def passive_openmp() -> None:
    """``OMP_WAIT_POLICY=PASSIVE`` unless the user set a policy: idle OpenMP threads sleep instead of spinning.

    torch and Open3D (both GNU OpenMP) otherwise spin their idle threads for a while after every
    parallel region; on 2 cores shared with the pipeline's reader threads (or other users) that
    spinning burns the CPU the other threads need: the enhance stage took 2.5x the CPU time and
    wall time with the default policy under load (docs/notes/pipeline.md). Only effective before
    the OpenMP runtime is loaded, i.e. before torch / Open3D are imported.
    """
    if "OMP_WAIT_POLICY" not in os.environ:
        import sys

        if "torch" in sys.modules or "open3d" in sys.modules:
            log.debug("OMP_WAIT_POLICY not set: OpenMP is already loaded")
            return
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


#: what the later stages import, in the order they need it (enhance: torch; track: cv2, matplotlib
#: for stats.png; refine: pycolmap, scipy; fuse: open3d; export: trimesh)
WARM_MODULES = ("torch", "cv2", "scipy.sparse.csgraph", "scipy.optimize", "pycolmap", "open3d", "matplotlib.pyplot",
                "trimesh")
_warmed = False
WARM_STATS: dict = {}  # cpu_s: CPU time of the warm-import thread (it shows in the CPU time of the stage it overlapped)


def warm_imports(modules: Iterable[str] = WARM_MODULES) -> None:
    """Import the heavy libraries of the later stages in a background thread (once per process).

    Loading torch, Open3D, pycolmap, matplotlib and trimesh takes 2-3 s of a 10 s recording's budget
    when each is imported by the stage that first needs it; most of it is reading and relocating
    shared libraries, which overlaps with the enhance stage's work. A module a stage imports while
    the thread is still on it is simply waited for (Python's per-module import lock). Off with
    ``LOWLIGHT_MAPPER_WARM_IMPORTS=0``.
    """
    global _warmed
    if _warmed:
        return
    _warmed = True
    import sys
    import threading

    def work():
        import importlib as il

        t0 = time.thread_time()

        if "matplotlib" not in sys.modules:
            try:
                import matplotlib

                matplotlib.use("Agg")  # what the stages use; set before pyplot is imported
            except Exception:  # noqa: BLE001 - optional
                pass
        for m in modules:
            try:
                il.import_module(m)
            except Exception as e:  # noqa: BLE001 - a stage that needs it reports the failure itself
                log.debug("warm import of %s failed: %s", m, e)
        WARM_STATS["cpu_s"] = round(time.thread_time() - t0, 3)
        log.debug("warm imports done: %.2f s of CPU (charged to the stage that was running)", WARM_STATS["cpu_s"])

    threading.Thread(target=work, name="warm-imports", daemon=True).start()


def _cached_result(run: RunDir, name: str) -> StageResult:
    d = run.stage_dir(name)
    info = json.loads((d / ".stage.json").read_text())
    return StageResult(name, d, info["key"], True, 0.0, info.get("outputs", {}))


def _read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except json.JSONDecodeError:
        return {}


#: the stages of the real-time target (issue 9): reading to mesh, without export and evaluation
MAPPING_STAGES = ("10_enhance", "20_track", "30_refine", "40_fuse")


def realtime_summary(stages: dict, info: dict) -> dict | None:
    """Mapping time (:data:`MAPPING_STAGES`, as they ran) against the recording's length.

    ``realtime_factor`` = mapping seconds / recording seconds (``frames / rate``): below 1 is faster
    than real time. None when the recording's rate is unknown or a mapping stage did not run now.
    """
    ran = [n for n in MAPPING_STAGES if n in stages and stages[n].get("status") == "ran"]
    frames, rate = info.get("frames"), info.get("rate_hz")
    if not ran or not frames or not rate:
        return None
    secs = sum(stages[n]["seconds"] for n in ran)
    cpu = sum(stages[n].get("cpu_seconds", 0.0) for n in ran)
    rec_s = frames / rate
    return {"stages": ran, "complete": len(ran) == sum(1 for n in MAPPING_STAGES if n in stages),
            "seconds": round(secs, 3), "cpu_seconds": round(cpu, 3), "recording_seconds": round(rec_s, 3),
            "realtime_factor": round(secs / rec_s, 3), "ms_per_frame": round(1000.0 * secs / frames, 2),
            "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def build_summary(root: Path, results: dict[str, StageResult], not_applicable: dict[str, str],
                  published: dict[str, str | None], seconds: float) -> dict:
    """The numbers of a run (``report.json``): recording, stages with timings, metrics, outputs."""
    meta = run_meta = RunDir(root).manifest().get("meta", {})
    stages = {}
    for name, res in results.items():
        stage_json = _read_json(res.path / ".stage.json")
        stages[name] = {
            "status": "cached" if res.skipped else "ran",
            "seconds": float(stage_json.get("seconds", res.seconds)),  # the time the stage took when it ran
            "cpu_seconds": float(stage_json.get("cpu_seconds", res.cpu_seconds)),
            "key": res.key,
            "outputs": res.outputs,
        }
    for name, why in not_applicable.items():
        stages[name] = {"status": "not applicable", "reason": why}
    info = _read_json(root / "00_read" / "info.json")
    metrics = _read_json(root / "60_evaluate" / "metrics.json") if "60_evaluate" in results else {}
    files = {}
    for name, rel in published.items():
        if rel is None:
            continue
        p = root / name
        size = sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size
        files[name] = {"from": rel, "bytes": size}
    return {
        "recording": run_meta.get("recording"),
        "recipe": meta.get("recipe"),
        "lowlight_mapper": meta.get("lowlight_mapper"),
        "run_dir": str(root.resolve()),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "wall_seconds": round(seconds, 3),
        "info": info,
        "stages": stages,
        "realtime": realtime_summary(stages, info),
        "warm_imports_cpu_s": WARM_STATS.get("cpu_s"),
        "metrics": metrics,
        "files": files,
    }
