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

By default (``overlap=None``: on unless ``LOWLIGHT_MAPPER_OVERLAP=0``; ``--no-overlap``) 10_enhance
and 20_track run concurrently when both must run (a thread each): track reads every enhanced frame
as soon as enhance has written it (:class:`~lowlight_mapper.io.framestore.LiveFrameStore`). Each
keeps its folder, key, manifest entry and atomic rename (track's folder only after enhance's); the
files are the same as one after the other (the demo's enhanced frames, trajectory and tracks
compared over 26 overlapped and 6 sequential runs, session 10; docs/notes/pipeline.md). It was off
from session 3 to 9: it saved little then, and in one of ~90 overlapped runs with the torch runtime
of that time four enhanced frames differed by one grey level. ``report.json: realtime`` is then the
wall time from the start of enhance to the end of fuse, not the sum of the stage times.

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
        self.live: dict[str, Any] = {}  # stage -> its output while it is being written (overlapped stages)
        self._seq = None
        import threading

        self._seq_lock = threading.Lock()  # overlapped stages (two threads) open the recording once

    @property
    def seq(self):
        """The recording as a :class:`~lowlight_mapper.io.base.Sequence` (opened once, lazily)."""
        with self._seq_lock:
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
        streams_to: a later stage that may run concurrently with this one, reading this stage's output
            as it is written (``ctx.live[name]``, made by ``live``) when both must run.
        live: ``live(ctx) -> channel`` for ``streams_to``: the reader the consumer gets; the pipeline
            calls its ``finish()`` when this stage is complete, ``fail(exc)`` when it raised, and
            ``index`` (waits for the end, raises on failure) before the consumer's folder is kept.
    """

    name: str
    sections: tuple[str, ...]
    needs: tuple[str, ...]
    run: Callable[[StageContext, Path], dict | None]
    module: str | None = None
    version: int | str | None = None
    applies: Callable[[StageContext], str | None] | None = None
    optional_needs: tuple[str, ...] = ()
    streams_to: str | None = None
    live: Callable[[StageContext], Any] | None = None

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
    fn = _stage_fn("lowlight_mapper.enhance.stage", "enhance_stage")
    live = ctx.live.get("10_enhance")
    if live is not None:
        return fn(ctx.recipe.enhance, ctx.seq, out, live=live)
    return fn(ctx.recipe.enhance, ctx.seq, out)


def _live_frames(ctx: StageContext):
    from .io.framestore import LiveFrameStore

    return LiveFrameStore(ctx.dir("10_enhance") / "frames")


def _frames(ctx: StageContext):
    from .io.framestore import FrameStore

    return FrameStore(ctx.dir("10_enhance") / "frames")


def _track(ctx: StageContext, out: Path) -> dict | None:
    fn = _stage_fn("lowlight_mapper.track.stage", "track_stage")
    frames = ctx.live.get("10_enhance")  # enhance is still writing them (overlapped), else the complete store
    if frames is None:
        frames = _frames(ctx)
    return fn(ctx.recipe.track, ctx.seq, frames, out, plot_default=False)  # report.html has the tracking plot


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
    fuse_dir = ctx.dir("40_fuse") if "40_fuse" in ctx.done else None
    return fn(ctx.recipe.export, fuse_dir, ctx.dir("30_refine"), out, frames=_frames(ctx))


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
    Stage("10_enhance", ("enhance",), ("00_read",), _enhance, module="lowlight_mapper.enhance.stage",
          streams_to="20_track", live=_live_frames),
    Stage("20_track", ("track",), ("00_read", "10_enhance"), _track, module="lowlight_mapper.track.stage"),
    Stage("30_refine", ("refine",), ("00_read", "10_enhance", "20_track"), _refine,
          module="lowlight_mapper.refine.stage"),
    Stage("40_fuse", ("fuse",), ("00_read", "10_enhance", "30_refine"), _fuse, module="lowlight_mapper.fuse.stage",
          applies=_applies_fuse),
    # without a mesh (no depth, or fuse off) export still writes the COLMAP model, its images and the trajectory
    Stage("50_export", ("export",), ("30_refine",), _export, module="lowlight_mapper.export.stage",
          optional_needs=("40_fuse",)),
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


def auto_recipe(recording: str | Path) -> str | None:
    """Name of the shipped recipe for the recording's format (None: the built-in defaults)."""
    from .io.open import FORMAT_RECIPES, detect_format

    try:
        fmt = detect_format(recording)
    except InputError:
        return None
    if fmt == "tum" and (Path(recording) / "camera.yaml").is_file():
        # a TUM folder with its own calibration (what `convert --format tum` writes, from any camera): the
        # tum_rgbd recipe's Freiburg 1 camera would override it (the kitchen's folder: fx 517.3 for 525)
        log.info("%s: the folder carries camera.yaml: built-in defaults, not the Freiburg 1 recipe", recording)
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
        if dst.is_file() and os.path.samefile(src, dst):
            return True  # already a link to it (renaming a link over the same file is a no-op: tmp would stay)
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


def _joins_warm_imports_on_failure(fn):
    """A library caller whose run failed may exit at once: the background import thread (Open3D, numba kernels)
    must not be cut off mid-import, or the C++ runtime aborts the process after the error (the CLI does the same
    in its own exit path)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except BaseException:
            join_warm_imports()
            raise

    return wrapper


@_joins_warm_imports_on_failure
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
    overlap: bool | None = None,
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
        overlap: run a stage and the stage that reads its output concurrently when both must run in this
            invocation (enhance and track: track reads each enhanced frame as soon as it is written; same
            files, keys and results as one after the other). None (default): on unless
            ``LOWLIGHT_MAPPER_OVERLAP=0``.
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

    if overlap is None:
        overlap = os.environ.get("LOWLIGHT_MAPPER_OVERLAP", "1") not in ("0", "")
    run = RunDir(root)
    t_start = time.perf_counter()
    plan: list[dict] = []
    with run.lock():
        if not dry_run:
            passive_openmp()
        if not dry_run and stages is STAGES and os.environ.get("LOWLIGHT_MAPPER_WARM_IMPORTS", "1") != "0":
            # only what the stages of this invocation need (``--only refine`` loads neither Open3D nor trimesh)
            to_run = [only_name] if only_name else names[names.index(from_name):] if from_name else names
            warm_imports(**warm_plan(rec, to_run))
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

        def inputs_of(st: Stage, extra: dict[str, StageResult] | None = None) -> dict[str, str]:
            have = results if not extra else {**results, **extra}
            inputs = dict(digests) if not st.needs else {}
            for need in st.needs + st.optional_needs:
                if need in not_applicable or need not in names:
                    continue
                if need in have:
                    inputs[need] = have[need].key
                elif need in st.needs:
                    raise StageError(f"stage {st.name} needs {need}, which did not run")
            return inputs

        joined: set[str] = set()  # stages already run together with the one before them
        try:
            for pos, st in enumerate(stages):
                if st.name in joined:
                    continue
                if not dry_run and st.name not in EARLY_STAGES:
                    warm_later()  # enhance is over: WARM_LATER (if any) may load now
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
                inputs = inputs_of(st)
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
                partner = None
                if overlap and not only_name and st.streams_to and st.live is not None:
                    partner = _overlap_partner(run, ctx, rec, stages, pos, inputs, inputs_of, forced)
                if partner is not None:
                    other, other_inputs = partner
                    res, res_other = _run_overlapped(run, ctx, rec, st, inputs, other, other_inputs, forced)
                    results[st.name], results[other.name] = res, res_other
                    ctx.done += [st.name, other.name]
                    joined.add(other.name)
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
        summary = build_summary(root, results, not_applicable, published, time.perf_counter() - t_start, t_start)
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


#: the stages during which the warm-import thread holds back :data:`WARM_LATER` (empty by default since
#: session 7; when enhance overlaps track, the later imports start as soon as enhance is done)
EARLY_STAGES = ("00_read", "10_enhance")


def _overlap_partner(run: RunDir, ctx: StageContext, rec: Any, stages: list[Stage], pos: int, inputs: dict,
                     inputs_of: Callable, forced: set[str]) -> tuple[Stage, dict] | None:
    """The stage to run concurrently with ``stages[pos]`` (its ``streams_to``) and its inputs, or None.

    Only when the consumer is the next stage, applies, and both stages must run now (changed key or
    forced): a cached producer's output is complete anyway, a cached consumer needs nothing.
    Both keys are known up front (a key depends on the producer's key, not on its outputs).
    """
    st = stages[pos]
    if pos + 1 >= len(stages) or stages[pos + 1].name != st.streams_to:
        return None
    other = stages[pos + 1]
    if other.applies is not None and other.applies(ctx):
        return None
    key = RunDir.stage_key(st.name, st.code_version(), _section_config(rec, st.sections), inputs)
    if st.name not in forced and run.completed_key(st.name) == key:
        return None
    pending = StageResult(st.name, run.stage_dir(st.name), key, False, 0.0, {})
    other_inputs = inputs_of(other, {st.name: pending})
    other_key = RunDir.stage_key(other.name, other.code_version(), _section_config(rec, other.sections),
                                 other_inputs)
    if other.name not in forced and run.completed_key(other.name) == other_key:
        return None
    return other, other_inputs


def _run_overlapped(run: RunDir, ctx: StageContext, rec: Any, a: Stage, inputs_a: dict, b: Stage, inputs_b: dict,
                    forced: set[str]) -> tuple[StageResult, StageResult]:
    """Run stage ``a`` (a thread) and ``b`` (this thread, which gets Ctrl-C) concurrently.

    ``b`` reads ``a``'s output through ``ctx.live[a.name]`` while ``a`` writes it. Each stage keeps
    its own folder, key, manifest entry and atomic rename; ``b``'s folder is put in place only after
    ``a``'s (``b`` waits for ``a`` to finish), so a kill at any moment leaves at most ``a`` complete.
    A failing ``a`` makes ``b`` fail (its reads raise) and ``a``'s error is raised; a failing ``b``
    stops ``a`` at its next frame and ``b``'s error is raised. Neither leaves a folder behind.
    """
    import threading

    live = a.live(ctx)
    ctx.live[a.name] = live
    box: dict[str, Any] = {}

    def produce() -> None:
        try:
            box["a"] = run.run_stage(a.name, a.code_version(), _section_config(rec, a.sections), inputs_a,
                                     lambda tmp: a.run(ctx, tmp), force=a.name in forced,
                                     extra={"overlapped_with": b.name})
        except BaseException as e:  # noqa: BLE001 - handed to the consumer and re-raised below
            box["a_exc"], box["a_stopped"] = e, getattr(live, "cancelled", False)
            live.fail(e)
        else:
            live.finish()
            if a.name in EARLY_STAGES:
                warm_later()  # the rest of b leaves a core idle part of the time

    def consume(tmp: Path) -> dict | None:
        out = b.run(ctx, tmp)
        live.index  # wait until a's folder is in place (raises when a failed): b is never kept without a
        return out

    log.info("stages %s and %s run concurrently (%s reads %s's output as it is written)", a.name, b.name, b.name,
             a.name)
    th = threading.Thread(target=produce, name=f"stage-{a.short}", daemon=True)
    th.start()
    try:
        res_b = run.run_stage(b.name, b.code_version(), _section_config(rec, b.sections), inputs_b, consume,
                              force=b.name in forced, extra={"overlapped_with": a.name})
    except BaseException as e:
        live.cancel(f"{b.name} failed ({type(e).__name__}: {e})")
        th.join()
        if "a_exc" in box and not box["a_stopped"]:
            raise box["a_exc"] from None  # the cause; b failed because a did
        raise
    finally:
        ctx.live.pop(a.name, None)
        if not th.is_alive():
            getattr(live, "close", lambda: None)()
    th.join()
    getattr(live, "close", lambda: None)()
    if "a_exc" in box:  # cannot happen (b waits for a), but never report success without a
        raise box["a_exc"]
    if hasattr(live, "wait_s"):
        log.info("%s waited %.2f s in all for %s's output (%d waits): %s", b.name, live.wait_s, a.name, live.waits,
                 "it kept up with the writer" if live.wait_s > 0.5 * res_b.seconds else "the reader set the pace")
    return box["a"], res_b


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


#: what the stages import (``module``) or load (``module:function``, called), in the order they need it:
#: enhance torch (only where UVLE-Net runs on it), track cv2 and its compiled kernel, refine scipy and
#: pycolmap, fuse Open3D and its compiled kernels (~0.3 s from numba's cache, ~7 s of CPU to compile on
#: the first run after an install). All of it is loaded while enhance runs (session 7: with UVLE-Net on
#: OpenCV's DNN module enhance leaves ~0.7 core-seconds idle; loaded beside track, the same imports held
#: up its first ~25 frames by ~0.5 s). matplotlib and trimesh (report and export only; a pipeline run's
#: track stage leaves its plot to the report) are left to those stages.
WARM_MODULES = ("torch", "cv2", "lowlight_mapper.track.kernels:warm", "scipy.sparse.csgraph", "scipy.optimize",
                "pycolmap", "open3d", "lowlight_mapper.fuse.kernels:warm")
#: held back until :func:`warm_later` (the pipeline calls it once enhance is done); none by default
WARM_LATER: tuple[str, ...] = ()
#: the stage that needs each warm module / call first (the plan keeps only those of stages that run)
WARM_NEEDED_BY = {"torch": "10_enhance", "cv2": "20_track", "lowlight_mapper.track.kernels:warm": "20_track",
                  "scipy.sparse.csgraph": "30_refine", "scipy.optimize": "30_refine", "pycolmap": "30_refine",
                  "open3d": "40_fuse", "lowlight_mapper.fuse.kernels:warm": "40_fuse"}


def warm_plan(rec: Any, to_run: Iterable[str]) -> dict:
    """The arguments of :func:`warm_imports` for a run of the stages ``to_run`` with recipe ``rec``.

    :data:`WARM_MODULES` without those of stages that do not run (``--only refine`` loads neither Open3D
    nor the kernels), without torch unless the enhancer runs on it (UVLE-Net on the CPU runs on OpenCV),
    without the tracker's kernel for the ORB front end and the fusion's for ``fuse.kernels: open3d``.
    """
    from .enhance.api import uses_torch

    need = set(to_run)
    skip = set()
    if not uses_torch(rec.enhance):
        skip.add("torch")
    if rec.track.frontend == "orb":
        skip.add("lowlight_mapper.track.kernels:warm")
    if rec.fuse.kernels == "open3d":
        skip.add("lowlight_mapper.fuse.kernels:warm")

    def keep(names):
        return tuple(n for n in names if n not in skip and WARM_NEEDED_BY.get(n) in need)

    return {"modules": keep(WARM_MODULES), "later": keep(WARM_LATER)}


_warmed = False
_warm_gate = None  # threading.Event: set when the later modules may be imported
WARM_STATS: dict = {}  # cpu_s: CPU time of the warm-import thread (it shows in the CPU time of the stages it overlapped)


def defer_open3d_plotly() -> bool:
    """Let ``import open3d`` skip loading dash and plotly until Open3D's plotly viewer is used.

    ``open3d.visualization`` imports ``draw_plotly``, which imports dash and plotly (~0.35 s of CPU,
    half of Open3D's import) that the pipeline never uses. Before Open3D is imported, this puts a
    stand-in module there whose ``get_plotly_fig`` / ``draw_plotly`` / ``draw_plotly_server`` load
    the real module on their first call (any other name loads it at once), so Open3D behaves the
    same for a caller that does use them. Returns False (and does nothing) once Open3D is loaded.
    """
    import importlib.util
    import sys
    import types

    name = "open3d.visualization.draw_plotly"
    if "open3d" in sys.modules or name in sys.modules:
        return False
    try:
        spec = importlib.util.find_spec("open3d")
    except (ImportError, ValueError):
        return False
    if spec is None:
        return False
    real: dict = {}

    def load():
        if "module" not in real:
            parent = sys.modules.get("open3d.visualization")
            keep = getattr(parent, "draw_plotly", None)  # the function, not the module of that name
            sys.modules.pop(name, None)
            real["module"] = importlib.import_module(name)
            if parent is not None and keep is not None:
                parent.draw_plotly = keep  # importing the submodule set the attribute to the module
        return real["module"]

    stub = types.ModuleType(name, "stand-in: the real module is loaded on first use (lowlight_mapper)")
    for fn in ("get_plotly_fig", "draw_plotly", "draw_plotly_server"):
        def wrapper(*args, _fn=fn, **kwargs):
            return getattr(load(), _fn)(*args, **kwargs)

        wrapper.__name__ = wrapper.__qualname__ = fn
        setattr(stub, fn, wrapper)
    def other(attr: str):  # PEP 562: names the stand-in does not know (not the import system's dunders)
        if attr.startswith("__"):
            raise AttributeError(attr)
        return getattr(load(), attr)

    stub.__getattr__ = other
    sys.modules[name] = stub
    return True


def warm_later() -> None:
    """Allow the warm-import thread to load :data:`WARM_LATER` now."""
    if _warm_gate is not None:
        _warm_gate.set()


def warm_imports(modules: Iterable[str] = WARM_MODULES, later: Iterable[str] = WARM_LATER,
                 later_timeout_s: float = 60.0) -> None:
    """Import the heavy libraries of the later stages in a background thread (once per process).

    Loading Open3D, pycolmap, matplotlib, numba's compiled kernels (and torch, when the enhancer runs on
    it) takes 2-3 s of a 10 s recording's budget when each is imported by the stage that first needs it;
    most of it is reading and relocating shared libraries, which overlaps with the enhance stage's work.
    An entry ``"module:function"`` imports the module and calls the function (e.g. loading compiled
    kernels, or compiling them on the first run after an install). ``later`` entries wait until
    :func:`warm_later` is called (or ``later_timeout_s``). A module a
    stage imports while the thread is still on it is simply waited for (Python's per-module import
    lock), and a stage that needs a ``later`` module earlier imports it itself. Open3D is imported
    without dash and plotly (:func:`defer_open3d_plotly`). Off with ``LOWLIGHT_MAPPER_WARM_IMPORTS=0``.
    """
    global _warmed, _warm_gate
    if _warmed:
        return
    _warmed = True
    import sys
    import threading

    gate = _warm_gate = threading.Event()
    modules, later = tuple(modules), tuple(later)

    def work():
        import importlib as il

        t0 = time.thread_time()

        if "matplotlib" not in sys.modules and any(m.startswith("matplotlib") for m in modules + later):
            try:
                import matplotlib

                matplotlib.use("Agg")  # what the stages use; set before pyplot is imported
            except Exception:  # noqa: BLE001 - optional
                pass
        try:
            defer_open3d_plotly()
        except Exception as e:  # noqa: BLE001 - then Open3D is imported whole
            log.debug("open3d plotly stand-in not installed: %s", e)
        for i, m in enumerate(modules + later):
            if i == len(modules) and later:
                gate.wait(timeout=later_timeout_s)
            mod, _, fn = m.partition(":")
            try:
                loaded = il.import_module(mod)
                if fn:
                    getattr(loaded, fn)()
            except Exception as e:  # noqa: BLE001 - a stage that needs it reports the failure / does the work itself
                log.debug("warm import of %s failed: %s", m, e)
        WARM_STATS["cpu_s"] = round(time.thread_time() - t0, 3)
        log.debug("warm imports done: %.2f s of CPU (charged to the stages that were running)", WARM_STATS["cpu_s"])

    threading.Thread(target=work, name="warm-imports", daemon=True).start()


def join_warm_imports(timeout_s: float = 60.0) -> None:
    """Wait (at most ``timeout_s``) for the background import thread of :func:`warm_imports`, if it runs.

    A process that exits while that daemon thread is inside Open3D's or numba's import used to abort in the
    C++ runtime ("terminate called without an active exception", exit code 134) after its own error.
    """
    import threading

    try:
        for t in threading.enumerate():
            if t.name == "warm-imports" and t.is_alive() and t is not threading.current_thread():
                t.join(timeout_s)
    except KeyboardInterrupt:  # a second Ctrl-C: leave now
        pass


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

    ``seconds``: the wall time from the start of the first mapping stage that ran to the end of the
    last (``span_s`` of the stages: overlapped stages count once, the moments between stages count
    too); without spans (older reports) the sum of the stages' seconds. ``cpu_seconds`` likewise:
    the process's CPU time over that span, else the sum. ``stage_seconds_sum`` is the plain sum
    (larger than ``seconds`` when stages overlapped). ``realtime_factor`` = seconds / recording
    seconds (``frames / rate``): below 1 is faster than real time. None when the recording's rate is
    unknown or no mapping stage ran now.
    """
    ran = [n for n in MAPPING_STAGES if n in stages and stages[n].get("status") == "ran"]
    frames, rate = info.get("frames"), info.get("rate_hz")
    if not ran or not frames or not rate:
        return None
    total = sum(stages[n]["seconds"] for n in ran)
    cpu_total = sum(stages[n].get("cpu_seconds", 0.0) for n in ran)
    spans = [stages[n].get("span_s") for n in ran]
    cpu_spans = [stages[n].get("cpu_span_s") for n in ran]
    if all(spans) and all(cpu_spans):
        secs = max(s[1] for s in spans) - min(s[0] for s in spans)
        cpu = max(c[1] for c in cpu_spans) - min(c[0] for c in cpu_spans)
        how = "span"
    else:
        secs, cpu, how = total, cpu_total, "sum"
    overlapped = sorted({tuple(sorted((n, stages[n]["overlapped_with"]))) for n in ran
                         if stages[n].get("overlapped_with") in ran})
    rec_s = frames / rate
    return {"stages": ran, "complete": len(ran) == sum(1 for n in MAPPING_STAGES if n in stages),
            "seconds": round(secs, 3), "cpu_seconds": round(cpu, 3), "measured": how,
            "stage_seconds_sum": round(total, 3), "overlapped": [list(p) for p in overlapped],
            "recording_seconds": round(rec_s, 3),
            "realtime_factor": round(secs / rec_s, 3), "ms_per_frame": round(1000.0 * secs / frames, 2),
            "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def build_summary(root: Path, results: dict[str, StageResult], not_applicable: dict[str, str],
                  published: dict[str, str | None], seconds: float, t_start: float | None = None) -> dict:
    """The numbers of a run (``report.json``): recording, stages with timings, metrics, outputs.

    Stages that ran get ``span_s`` ([start, end] in seconds from ``t_start``, the run's start) and
    ``cpu_span_s`` ([start, end] of the process's CPU clock) beside ``seconds`` / ``cpu_seconds``;
    ``overlapped_with`` names the stage that ran concurrently (its CPU seconds are then shared);
    ``peak_rss_mib`` is the process's peak resident memory at the end of the stage (a high-water mark: the
    stage where it rises is the one that needed the memory).
    """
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
        if not res.skipped and res.span is not None and t_start is not None:
            stages[name]["span_s"] = [round(res.span[0] - t_start, 3), round(res.span[1] - t_start, 3)]
            stages[name]["cpu_span_s"] = [round(res.cpu_span[0], 3), round(res.cpu_span[1], 3)]
        if not res.skipped and stage_json.get("overlapped_with"):
            stages[name]["overlapped_with"] = stage_json["overlapped_with"]
        if not res.skipped and stage_json.get("peak_rss_mib") is not None:
            stages[name]["peak_rss_mib"] = float(stage_json["peak_rss_mib"])  # the process's high-water mark then
    for name, why in not_applicable.items():
        stages[name] = {"status": "not applicable", "reason": why}
    stages = dict(sorted(stages.items()))  # in stage order (a stage may run after one that did not apply)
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
