"""``lowlight-mapper bench pipeline``: the whole pipeline beside its peers, accuracy, speed and memory.

Sequences (each skipped with a note when its data or generator is missing):

* ``synthetic site``: :func:`lowlight_mapper.synth.generate` renders the dark construction site
  (RealSense-layout bag, 640x480 RGB-D at 30 Hz) into ``OUT/pipeline_work/``, with its ground-truth
  trajectory and mesh beside it, so the rows carry ATE and a mesh F-score;
* ``redkitchen lit`` / ``redkitchen <level>``: the 7-Scenes frames of ``shared/data/redkitchen_0000_0499``
  as recorded, and darkened by the project's low-light camera model (:mod:`lowlight_mapper.synth.darken`:
  constant ``dim`` / ``dark`` exposures and the ``dim-to-dark`` schedule), depth registered to colour;
* ``euroc V1_01 (speed)``: the 50-frame EuRoC excerpt, monocular; the drone stands still there, so
  only the times are meaningful (no ATE is reported).

Systems, all in the same invocation, each run in its own child process (``python -m
lowlight_mapper.bench.pipeline SPEC``) so that its peak resident memory (``VmHWM``: ``ru_maxrss`` would keep the parent's) is its own:

* ``ours (ENHANCER)``: :func:`lowlight_mapper.pipeline.run_pipeline` with ``enhance.method`` set to
  UVLE-Net at full resolution (``uvle-full``), its fast path (``uvle-fast``, what the recipes' ``uvle``
  runs), each classic enhancer and ``none``;
* ``ours (orb front end)``: the same with ``track.frontend=orb``;
* ``Open3D RGB-D odometry``: ``open3d.pipelines.odometry.compute_rgbd_odometry`` (hybrid term) chained
  frame to frame on the raw frames (as ``bench track`` does, but streamed), then fused by the same
  TSDF stage so a mesh F-score can be compared;
* ``COLMAP``: pycolmap SIFT + sequential matching + incremental mapping on every 3rd raw grey frame
  (:func:`lowlight_mapper.bench.refine.colmap_peer`).

Our runs are random through RANSAC (``track.seed``): each runs ``--seeds`` times; the first run of a
system starts from an empty run directory and gives the times and the memory, the others reuse its
cached enhancement (same run directory) and only change the tracking seed. Open3D's odometry is
deterministic; COLMAP runs once (its cost).

A separate table checks memory against frame count: the kitchen's first 300 frames against 1000
frames that play the same 300 forward and back (same scanned volume, 3.3x the frames), and, when
not ``--quick``, the synthetic site at 300 and 1000 frames (a longer lap: more volume).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .common import Table

log = logging.getLogger(__name__)

KITCHEN = "redkitchen_0000_0499"
EUROC = "euroc_v1_01_first50"
CLASSIC_ENHANCERS = ("gamma", "auto-gamma", "clahe", "msrcr", "lime")
#: the camera of a kitchen copy written by this project: the file's K is the colour camera, depth registered
_FILE_CAMERA = ["camera.fx=null", "camera.fy=null", "camera.cx=null", "camera.cy=null", "camera.depth_fx=null",
                "camera.depth_fy=null", "camera.depth_cx=null", "camera.depth_cy=null", "camera.depth_to_color_x_m=0"]

COLUMNS = ["sequence", "system", "frames", "runs", "ATE Sim3 cm (median)", "ATE spread cm", "ATE SE3 cm",
           "RPE 1 s cm", "with pose %", "segments", "enhance ms/f", "track ms/f", "refine ms/f", "fuse ms/f",
           "e2e ms/f", "e2e / duration", "wall s", "peak RSS MiB", "F@2cm"]


@dataclass
class SeqSpec:
    """One benchmark sequence: a recording the pipeline reads, with the recipe to read it."""

    name: str
    recording: str
    recipe: str | None
    overrides: list[str] = field(default_factory=list)
    frames: int = 0
    duration_s: float = 0.0
    depth: bool = True
    dark: bool = False
    speed_only: bool = False


@dataclass
class SystemSpec:
    """One system: ``kind`` is ``ours`` (run_pipeline with ``overrides``), ``open3d`` or ``colmap``."""

    name: str
    kind: str
    overrides: list[str] = field(default_factory=list)
    seeded: bool = True
    needs_depth: bool = False
    on_lit: bool = True  # also run on sequences that are not dark


def default_systems(quick: bool) -> list[SystemSpec]:
    """Ours under UVLE-Net, its fast path, the classic enhancers, none; ORB front end; Open3D; COLMAP."""
    # uvle-full: UVLE-Net at full resolution; uvle-fast (= the recipes' "uvle"): maps estimated at 1/8, upsampled
    # --quick leaves uvle-full out: ~1-3 s per 640x480 frame on 2 CPU cores
    enh = ["uvle-fast", "clahe", "none"] if quick else ["uvle-full", "uvle-fast", *CLASSIC_ENHANCERS, "none"]
    # --quick: on lit sequences only the enhancer-free run and the fast path
    out = [SystemSpec(f"ours ({e})", "ours", [f"enhance.method={e}"], on_lit=not quick or e in ("uvle-fast", "none"))
           for e in enh]
    out.append(SystemSpec("ours (uvle-fast, orb front end)", "ours", ["enhance.method=uvle-fast", "track.frontend=orb"],
                          on_lit=not quick))
    out.append(SystemSpec("Open3D RGB-D odometry + TSDF", "open3d", seeded=False, needs_depth=True))
    out.append(SystemSpec("COLMAP (SIFT, sequential, every 3rd)", "colmap", seeded=False))
    return out


# --------------------------------------------------------------------------------------------
# sequences
# --------------------------------------------------------------------------------------------


def _duration(timestamps: np.ndarray) -> float:
    n = len(timestamps)
    if n < 2:
        return 0.0
    return float((timestamps[-1] - timestamps[0]) * n / (n - 1))


def _spec_from(name: str, recording: Path, recipe: str | None, overrides: list[str], **kw) -> SeqSpec:
    from ..config import load_recipe
    from ..io.open import open_sequence

    seq = open_sequence(recording, load_recipe(recipe, overrides))
    try:
        return SeqSpec(name, str(recording), recipe, list(overrides), len(seq), _duration(seq.timestamps),
                       depth="depth" in seq.streams, **kw)
    finally:
        seq.close()


def synthetic_site(work: Path, frames: int, seed: int = 0, name: str | None = None, width: int = 640,
                   height: int = 480, shadow_size: int = 512, overrides: list[str] | None = None) -> SeqSpec:
    """The synthetic dark site with ``frames`` frames (rendered once into ``work``; reused when there).

    ``overrides`` are recipe ``key=value`` settings every system runs this sequence with.
    """
    from ..synth import generate

    size = "" if (width, height) == (640, 480) else f"_{width}x{height}"
    path = work / f"site_{frames}f_s{seed}{size}.bag"
    if not path.is_file():
        t0 = time.perf_counter()
        generate(path, frames=frames, seed=seed, width=width, height=height, shadow_size=shadow_size, overwrite=True)
        log.info("synthetic site: %d frames rendered in %.0f s", frames, time.perf_counter() - t0)
    return _spec_from(name or f"synthetic site ({frames} f{size.replace('_', ', ')})", path, "synthetic_site",
                      list(overrides or []), dark=True)


def kitchen_lit(data: Path, frames: int) -> SeqSpec:
    return _spec_from("redkitchen lit", data / KITCHEN, "sevenscenes", [f"reader.stop={frames}"])


def kitchen_dark(data: Path, work: Path, frames: int, level: str) -> SeqSpec:
    """The kitchen darkened at ``level`` (``dim``, ``dark``, ``very_dark``) or by the ``dim-to-dark`` schedule."""
    from ..config import load_recipe
    from ..io.open import open_sequence
    from ..synth.darken import DarkenParams, darken_sequence, params_for_level

    out = work / f"kitchen_{level}_{frames}f"
    if not out.is_dir():
        params = DarkenParams(schedule="dim-to-dark", seed=0) if level == "dim-to-dark" else params_for_level(level)
        seq = open_sequence(data / KITCHEN, load_recipe("sevenscenes", [f"reader.stop={frames}"]))
        try:
            darken_sequence(seq, out, params, fmt="7scenes", overwrite=True)
        finally:
            seq.close()
    return _spec_from(f"redkitchen {level}", out, "sevenscenes", list(_FILE_CAMERA), dark=True)


def kitchen_pingpong(data: Path, work: Path, source_frames: int, frames: int) -> SeqSpec:
    """``frames`` frames playing the kitchen's first ``source_frames`` forward, back, forward...

    A 7-Scenes folder of symbolic links to the original files (nothing copied): the same scanned
    volume as the first ``source_frames`` frames, with more frames.
    """
    src = data / KITCHEN
    out = work / f"kitchen_pingpong_{source_frames}x{frames}"
    if not out.is_dir():
        tmp = out.with_name(out.name + f".tmp-{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        period = max(2 * source_frames - 2, 1)
        ext = "jpg" if (src / "frame-000000.color.jpg").is_file() else "png"
        for i in range(frames):
            k = i % period
            j = k if k < source_frames else period - k
            for suffix in (f"color.{ext}", "depth.png", "pose.txt"):
                (tmp / f"frame-{i:06d}.{suffix}").symlink_to((src / f"frame-{j:06d}.{suffix}").resolve())
        (tmp / "camera-intrinsics.txt").symlink_to((src / "camera-intrinsics.txt").resolve())
        os.replace(tmp, out)
    name = f"redkitchen {source_frames} f" + (f" played fwd/back to {frames} f" if frames > source_frames else "")
    return _spec_from(name, out, "sevenscenes", [])


def euroc(data: Path) -> SeqSpec:
    return _spec_from("euroc V1_01 (speed only)", data / EUROC, "euroc_mono", [], speed_only=True)


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------


def rpe_seconds(est, gt, delta_s: float = 1.0, scale: float = 1.0, max_dt: float = 0.01, tol_s: float = 0.025) -> float:
    """RMSE (m) of the relative translation error over ``delta_s`` seconds.

    Pairs are estimated poses ``delta_s`` apart (within ``tol_s``) that both have ground truth;
    the estimate's translations are multiplied by ``scale`` (the Sim(3) scale: monocular, COLMAP).
    Time-based so that systems that keep every frame and COLMAP (every 3rd) are judged alike.
    """
    from ..geometry import associate_timestamps, invert_pose

    ie, ig = associate_timestamps(est.timestamps, gt.timestamps, max_dt)
    if len(ie) < 2:
        return float("nan")
    t = est.timestamps[ie]
    E = est.world_from_cam[ie].copy()
    E[:, :3, 3] *= scale
    G = gt.world_from_cam[ig]
    j = np.searchsorted(t, t + delta_s)
    errs = []
    for i in range(len(t)):
        cands = [jj for jj in (j[i] - 1, j[i]) if 0 <= jj < len(t) and jj != i]
        if not cands:
            continue
        jj = min(cands, key=lambda k: abs((t[k] - t[i]) - delta_s))  # the pose nearest to delta_s later
        if abs((t[jj] - t[i]) - delta_s) <= tol_s:
            de = invert_pose(E[i]) @ E[jj]
            dg = invert_pose(G[i]) @ G[jj]
            errs.append(float(np.linalg.norm((invert_pose(dg) @ de)[:3, 3])))
    return float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")


def trajectory_metrics(est, gt, n_frames: int) -> dict:
    """ATE (Sim(3) and SE(3)), RPE over 1 s and the share of frames with a pose, in metres."""
    from ..errors import InputError
    from ..evaluate.ate import ate

    out = {"with_pose": len(est) / max(n_frames, 1), "ate_sim3_m": None, "ate_se3_m": None, "rpe_1s_m": None,
           "scale": None}
    if gt is None or len(est) < 3:
        return out
    try:
        a = ate(est, gt, align="sim3", max_dt=0.01)
        b = ate(est, gt, align="se3", max_dt=0.01)
    except InputError as e:
        log.warning("ATE not computed: %s", e)
        return out
    out.update(ate_sim3_m=a.rmse, ate_se3_m=b.rmse, scale=a.scale, rpe_1s_m=rpe_seconds(est, gt, 1.0, a.scale))
    return out


# --------------------------------------------------------------------------------------------
# one system on one sequence (in a child process)
# --------------------------------------------------------------------------------------------


def _ours(spec: dict) -> dict:
    from ..geometry import Trajectory
    from ..io.open import open_sequence
    from ..config import load_recipe
    from ..pipeline import run_pipeline

    out = Path(spec["out"])
    if spec.get("fresh", True) and out.exists():
        shutil.rmtree(out)
    overrides = list(spec["seq_overrides"]) + list(spec["overrides"]) + [f"track.seed={int(spec['seed'])}"]
    t0 = time.perf_counter()
    summary = run_pipeline(spec["recording"], spec["recipe"], out, overrides=overrides)
    wall = time.perf_counter() - t0
    st = summary["stages"]
    n = int(summary.get("info", {}).get("frames") or spec["frames"])

    def sec(name):
        s = st.get(name, {})
        return float(s["seconds"]) if s.get("status") in ("ran", "cached") and "seconds" in s else None

    res: dict[str, Any] = {"frames": n, "wall_s": wall}
    for key, name in (("enhance", "10_enhance"), ("track", "20_track"), ("refine", "30_refine"), ("fuse", "40_fuse")):
        s = sec(name)
        res[f"{key}_s"] = s
        res[f"{key}_ms"] = None if s is None else 1000.0 * s / max(n, 1)
        c = st.get(name, {}).get("cpu_seconds")
        res[f"{key}_cpu_ms"] = None if s is None or c is None else 1000.0 * float(c) / max(n, 1)
    rt = summary.get("realtime") or {}
    if rt.get("measured") == "span" and rt.get("complete"):
        # the mapping's wall time from the start of enhance to the end of fuse (enhance and track overlap:
        # their seconds add up to more) and the process's CPU time over it
        res["e2e_s"], res["e2e_cpu_s"] = float(rt["seconds"]), float(rt["cpu_seconds"])
    else:
        res["e2e_s"] = sum(res[f"{k}_s"] or 0.0 for k in ("enhance", "track", "refine", "fuse"))
        res["e2e_cpu_s"] = sum(1e-3 * n * (res[f"{k}_cpu_ms"] or 0.0)
                               for k in ("enhance", "track", "refine", "fuse"))
    res["overlapped"] = rt.get("overlapped") or []
    res["load_avg"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    res["cached"] = [k for k, v in st.items() if v.get("status") == "cached"]
    tr = st.get("20_track", {}).get("outputs", {})
    res["segments"] = tr.get("segments")
    fu = st.get("40_fuse", {}).get("outputs", {})
    res["fuse_blocks"] = fu.get("blocks")
    traj_file = out / "30_refine" / "trajectory.tum"
    if not traj_file.is_file():
        traj_file = out / "20_track" / "trajectory.tum"
    est = Trajectory.read_tum(traj_file, allow_empty=True)  # a run whose tracking never started: 0 % posed
    seq = open_sequence(spec["recording"], load_recipe(spec["recipe"], spec["seq_overrides"]))
    try:
        res.update(trajectory_metrics(est, seq.groundtruth, n))
    finally:
        seq.close()
    res["fscore"] = summary.get("metrics", {}).get("fscore")
    return res


def _open_recording(spec: dict):
    from ..config import load_recipe
    from ..io.open import open_sequence

    return open_sequence(spec["recording"], load_recipe(spec["recipe"], spec["seq_overrides"]))


def open3d_odometry(seq, depth_trunc: float = 4.0):
    """Open3D RGB-D odometry (hybrid photometric + geometric term) chained frame to frame, streamed.

    :func:`lowlight_mapper.bench.track.open3d_odometry_chain` over the raw grey frames of ``seq``
    one at a time, so the peak memory is the method's, not a list of decoded frames. Returns
    (Trajectory, seconds in odometry, failures).
    """
    from ..geometry import Trajectory
    from ..io.base import rgb_to_grey
    from .track import open3d_odometry_chain

    items = ((fr.timestamp, fr.grey_u8 if fr.grey_u8 is not None else rgb_to_grey(fr.color_u8), fr.depth_m)
             for fr in seq)
    times, poses, secs, fails = [], [], 0.0, 0
    for t, pose, ok, s in open3d_odometry_chain(items, seq.intrinsics, depth_trunc):
        times.append(t)
        poses.append(pose)
        secs += s
        fails += not ok
    return Trajectory(np.asarray(times), np.stack(poses)), secs, fails


def _open3d(spec: dict) -> dict:
    from ..evaluate.config import EvaluateConfig
    from ..evaluate.stage import mesh_metrics, pose_alignment
    from ..fuse.config import FuseConfig
    from ..fuse.stage import fuse_stage

    out = Path(spec["out"])
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    t0 = time.perf_counter()
    seq = _open_recording(spec)
    try:
        if "depth" not in seq.streams:
            raise ValueError("Open3D RGB-D odometry needs depth")
        n = len(seq)
        traj, odo_s, fails = open3d_odometry(seq)
        t1 = time.perf_counter()
        fuse_stage(FuseConfig(voxel_size=0.02, depth_max=4.0), seq, traj, None, out / "40_fuse")
        fuse_s = time.perf_counter() - t1
        wall = time.perf_counter() - t0
        res: dict[str, Any] = {"frames": n, "wall_s": wall, "track_s": odo_s, "track_ms": 1000 * odo_s / n,
                               "fuse_s": fuse_s, "fuse_ms": 1000 * fuse_s / n, "e2e_s": wall, "segments": 1,
                               "odometry_failures": fails}
        res.update(trajectory_metrics(traj, seq.groundtruth, n))
        res["with_pose"] = 1.0 - fails / max(n - 1, 1)
        gt_mesh = getattr(seq, "gt_mesh_path", None)
        mesh = out / "40_fuse" / "mesh.ply"
        if gt_mesh is not None and seq.groundtruth is not None and mesh.is_file():
            m = mesh_metrics(EvaluateConfig(mesh_samples=100000), seq, mesh, Path(gt_mesh),
                             pose_alignment(traj, seq.groundtruth), seq.groundtruth)
            res["fscore"] = m["fscore"]
        return res
    finally:
        seq.close()


def _colmap(spec: dict) -> dict:
    from ..io.base import rgb_to_grey
    from .refine import colmap_peer

    step = int(spec.get("step", 3))
    t0 = time.perf_counter()
    seq = _open_recording(spec)
    try:
        n = len(seq)
        frames = []
        for i in range(0, n, step):
            fr = seq[i]
            grey = fr.grey_u8 if fr.grey_u8 is not None else rgb_to_grey(fr.color_u8)
            frames.append((fr.index, fr.timestamp, grey))
        traj, info = colmap_peer(frames, seq.intrinsics, Path(spec["out"]), step=1)
        wall = time.perf_counter() - t0
        sparse = Path(spec["out"]) / "sparse"
        models = sum(1 for d in sparse.iterdir() if d.is_dir()) if sparse.is_dir() else 0
        res: dict[str, Any] = {"frames": n, "wall_s": wall, "e2e_s": info["seconds"], "images": info["images"],
                               "registered": info["registered"], "segments": models}
        res.update(trajectory_metrics(traj, seq.groundtruth, n))
        res["ate_se3_m"] = None  # monocular: COLMAP's scale is arbitrary, a rigid fit means nothing
        res["with_pose"] = info["registered"] / max(info["images"], 1)  # share of the images it was given
        return res
    finally:
        seq.close()


def child_main(spec: dict) -> dict:
    """Run one system on one sequence (``spec``: see :func:`run_system`); numbers + peak RSS (MiB)."""
    from .common import peak_rss_mib

    kind = spec["kind"]
    fn = {"ours": _ours, "open3d": _open3d, "colmap": _colmap}[kind]
    res = fn(spec)
    res["peak_rss_mib"] = peak_rss_mib()
    return res


def run_system(seq: SeqSpec, system: SystemSpec, out_dir: Path, seed: int = 0, fresh: bool = True,
               isolate: bool = True, timeout_s: float = 3600.0) -> dict:
    """One run of ``system`` on ``seq``; never raises: a failure comes back as ``{"error": "..."}``.

    ``isolate`` runs it in a fresh child process (peak memory is then the run's own); ``fresh``
    starts from an empty run directory (``False`` reuses the cached stages of an earlier seed).
    """
    spec = {"kind": system.kind, "recording": seq.recording, "recipe": seq.recipe, "seq_overrides": seq.overrides,
            "overrides": system.overrides, "frames": seq.frames, "out": str(out_dir), "seed": seed, "fresh": fresh}
    if not isolate:
        try:
            return child_main(spec)
        except Exception as e:  # one system failing is a row, not a crash
            log.warning("bench pipeline: %s on %s failed: %s: %s", system.name, seq.name, type(e).__name__, e)
            log.debug("failure", exc_info=True)
            return {"error": f"{type(e).__name__}: {e}"}
    cmd = [sys.executable, "-m", "lowlight_mapper.bench.pipeline", json.dumps(spec)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    if p.returncode != 0:
        lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit code {p.returncode}"
        log.warning("bench pipeline: %s on %s failed: %s", system.name, seq.name, last)
        return {"error": last[-300:]}
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"error": "the child printed no result"}


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------


def _cm(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else 100.0 * float(x)


def _safe_name(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s).strip("_")[:60]


def bench_sequence(seq: SeqSpec, systems: list[SystemSpec], work: Path, seeds: int = 1, isolate: bool = True,
                   timeout_s: float = 3600.0) -> list[dict]:
    """Every system on one sequence; one record per system: the runs and their aggregate."""
    records = []
    for system in systems:
        if (system.needs_depth and not seq.depth) or (not system.on_lit and not seq.dark):
            continue
        out = work / "runs" / _safe_name(seq.name) / _safe_name(system.name)
        n_runs = seeds if (system.seeded and not seq.speed_only) else 1
        runs = []
        for s in range(n_runs):
            t0 = time.perf_counter()
            r = run_system(seq, system, out, seed=s, fresh=(s == 0), isolate=isolate, timeout_s=timeout_s)
            log.info("bench pipeline: %s / %s seed %d: %s in %.0f s", seq.name, system.name, s,
                     r.get("error") or f"ATE {r.get('ate_sim3_m')}", time.perf_counter() - t0)
            runs.append(r)
            if "error" in r:
                break
        records.append({"sequence": seq.name, "system": system.name, "kind": system.kind, "runs": runs,
                        "duration_s": seq.duration_s, "frames": seq.frames, "dark": seq.dark,
                        "speed_only": seq.speed_only})
    return records


def _median(vals):
    v = [float(x) for x in vals if x is not None and math.isfinite(float(x))]
    return float(np.median(v)) if v else None


def aggregate(rec: dict) -> dict:
    """Median ATE / RPE over the seeds, spread, and the first (fresh) run's times and memory."""
    runs = [r for r in rec["runs"] if "error" not in r]
    err = next((r["error"] for r in rec["runs"] if "error" in r), None)
    if not runs:
        return {"error": err or "no run"}
    first = runs[0]
    a = [r.get("ate_sim3_m") for r in runs]
    finite = [x for x in a if x is not None and math.isfinite(x)]
    out = {k: first.get(k) for k in ("frames", "enhance_ms", "track_ms", "refine_ms", "fuse_ms", "e2e_s", "wall_s",
                                     "peak_rss_mib", "fuse_blocks", "enhance_cpu_ms", "track_cpu_ms",
                                     "refine_cpu_ms", "fuse_cpu_ms", "e2e_cpu_s", "load_avg")}
    out.update(runs=len(runs), ate_sim3_m=_median(a), ate_min_m=min(finite) if finite else None,
               ate_max_m=max(finite) if finite else None, ate_se3_m=_median([r.get("ate_se3_m") for r in runs]),
               rpe_1s_m=_median([r.get("rpe_1s_m") for r in runs]),
               with_pose=_median([r.get("with_pose") for r in runs]),
               segments=_median([r.get("segments") for r in runs]), fscore=_median([r.get("fscore") for r in runs]),
               error=err)
    n = out["frames"] or rec["frames"]
    out["e2e_ms"] = 1000.0 * out["e2e_s"] / n if out.get("e2e_s") is not None and n else None
    d = rec["duration_s"]
    out["rt_ratio"] = out["e2e_s"] / d if out.get("e2e_s") is not None and d else None
    return out


def main_table(records: list[dict], title: str) -> Table:
    t = Table(title, list(COLUMNS))
    for rec in records:
        g = aggregate(rec)
        rec["aggregate"] = g
        if "frames" not in g:
            t.add(rec["sequence"], rec["system"], rec["frames"], 0, f"error: {g['error']}",
                  *([None] * (len(COLUMNS) - 5)))
            continue
        so = rec["speed_only"]
        spread = (f"{100 * g['ate_min_m']:.2f}-{100 * g['ate_max_m']:.2f}"
                  if g["runs"] > 1 and g["ate_min_m"] is not None and not so else "–")
        seg = g["segments"]
        t.add(rec["sequence"], rec["system"], g["frames"], g["runs"],
              None if so else _cm(g["ate_sim3_m"]), spread, None if so else _cm(g["ate_se3_m"]),
              None if so else _cm(g["rpe_1s_m"]), None if g["with_pose"] is None else 100.0 * g["with_pose"],
              None if seg is None else int(seg), g["enhance_ms"], g["track_ms"], g["refine_ms"], g["fuse_ms"],
              g["e2e_ms"], g["rt_ratio"], g["wall_s"], g["peak_rss_mib"], g["fscore"])
        if g.get("error"):
            t.notes.append(f"{rec['sequence']} / {rec['system']}: a later seed failed: {g['error']}")
    return t


SPEED_COLUMNS = ["sequence", "system", "frames", "recording s", "enhance ms/f", "track ms/f", "refine ms/f",
                 "fuse ms/f", "e2e s", "real-time factor", "enhance CPU ms/f", "track CPU ms/f", "refine CPU ms/f",
                 "fuse CPU ms/f", "e2e CPU s", "load avg"]


def speed_table(records: list[dict]) -> Table:
    """Our runs only: wall and CPU time per frame by stage, the real-time factor and the machine's load.

    CPU time (all threads of the run's process) is what a loaded, shared machine distorts least;
    the wall times are upper bounds there.
    """
    t = Table("Speed of the pipeline by stage (ours)", list(SPEED_COLUMNS))
    for rec in records:
        if not rec["system"].startswith("ours"):
            continue
        g = rec.get("aggregate") or aggregate(rec)
        if "frames" not in g:
            continue
        t.add(rec["sequence"], rec["system"], g["frames"], rec["duration_s"], g["enhance_ms"], g["track_ms"],
              g["refine_ms"], g["fuse_ms"], g["e2e_s"], g["rt_ratio"], g.get("enhance_cpu_ms"), g.get("track_cpu_ms"),
              g.get("refine_cpu_ms"), g.get("fuse_cpu_ms"), g.get("e2e_cpu_s"), g.get("load_avg"))
    t.notes.append("ms/f: stage seconds (.stage.json) over all frames of the recording; CPU: the process's CPU time "
                   "while the stage ran (every thread); enhance and track run concurrently (the default; --no-overlap: "
                   "one after the other), so their ms/f overlap and their CPU columns both count the shared span; "
                   "e2e s: wall time from the start of enhance to the end of fuse (report.json realtime.seconds), "
                   "e2e CPU s the process's CPU time over it; real-time factor = e2e s / recording s (< 1: faster "
                   "than real time); load avg: 1-minute load average when the run ended (2 cores: above 2 the wall "
                   "times are inflated by other work).")
    return t


def memory_table(records: list[dict]) -> Table:
    t = Table("Peak memory against frame count and scanned volume (ours, uvle-fast, fresh process per run)",
              ["recording", "frames", "TSDF blocks", "TSDF volume m^3", "peak RSS MiB", "e2e ms/f", "ATE Sim3 cm"])
    block_m3 = (16 * 0.02) ** 3
    for rec in records:
        g = aggregate(rec)
        if "frames" not in g:
            t.add(rec["sequence"], rec["frames"], f"error: {g['error']}", None, None, None, None)
            continue
        b = g.get("fuse_blocks")
        t.add(rec["sequence"], g["frames"], b, None if b is None else b * block_m3, g["peak_rss_mib"], g["e2e_ms"],
              _cm(g["ate_sim3_m"]))
    return t


def targets_table(records: list[dict], mem_records: list[dict]) -> Table:
    """The issue's three targets, each met or missed on the numbers of this run."""
    t = Table("Targets", ["target", "sequence", "ours", "measured", "needed", "met"])
    agg = [(r, r.get("aggregate") or aggregate(r)) for r in records]
    for r, g in agg:
        if r["system"] not in ("ours (uvle-full)", "ours (uvle-fast)") or g.get("rt_ratio") is None:
            continue
        if g.get("fuse_ms") is None:
            continue  # no depth, no fusion: not the end-to-end target
        t.add("faster than real time (enhance+track+refine+fuse)", r["sequence"], r["system"],
              f"{g['e2e_s']:.1f} s for {r['duration_s']:.1f} s ({g['rt_ratio']:.2f}x)", "< 1.00x",
              "yes" if g["rt_ratio"] < 1.0 else "no")
    by_seq: dict[str, dict[str, dict]] = {}
    for r, g in agg:
        by_seq.setdefault(r["sequence"], {})[r["system"]] = g
    for seq_name, systems in by_seq.items():
        dark = any(r["dark"] for r in records if r["sequence"] == seq_name)
        col = next((g for s, g in systems.items() if s.startswith("COLMAP")), None)
        if not dark or col is None or col.get("e2e_ms") is None:
            continue
        for ours_name in ("ours (uvle-full)", "ours (uvle-fast)"):
            g = systems.get(ours_name)
            if g is None or g.get("e2e_ms") is None:
                continue
            speed = col["e2e_ms"] / g["e2e_ms"]
            acc_ok = (g.get("ate_sim3_m") is not None and
                      (col.get("ate_sim3_m") is None or g["ate_sim3_m"] <= col["ate_sim3_m"]))
            col_ate = "no poses" if col.get("ate_sim3_m") is None else f"{100 * col['ate_sim3_m']:.1f} cm"
            ours_ate = "–" if g.get("ate_sim3_m") is None else f"{100 * g['ate_sim3_m']:.1f} cm"
            t.add(">= 20x faster per frame than COLMAP, ATE <= COLMAP's (dark)", seq_name, ours_name,
                  f"{speed:.1f}x; ATE {ours_ate} vs {col_ate} (COLMAP registered "
                  f"{100 * (col.get('with_pose') or 0):.0f} % of its images)", ">= 20x and ATE <=",
                  "yes" if speed >= 20 and acc_ok else "no")
    for r in mem_records:
        g = r.get("aggregate") or aggregate(r)
        if g.get("peak_rss_mib") is None or r["frames"] < 1000:
            continue
        t.add("peak memory < 2 GiB for 1000 frames 640x480 RGB-D", r["sequence"], r["system"],
              f"{g['peak_rss_mib']:.0f} MiB", "< 2048 MiB", "yes" if g["peak_rss_mib"] < 2048 else "no")
    if not t.rows:
        t.notes.append("no row measured a target in this run (see the notes of the other tables)")
    return t


# --------------------------------------------------------------------------------------------
# the suite
# --------------------------------------------------------------------------------------------


def run_suite(work: Path, data: Path | None, frames: int = 300, synth_frames: int | None = None,
              levels: tuple[str, ...] = ("dim", "dark", "dim-to-dark"), lit: bool = True, use_euroc: bool = True,
              systems: list[SystemSpec] | None = None, seeds: int = 5, memory_check: bool = True,
              memory_synthetic: bool = True, isolate: bool = True, quick: bool = False,
              timeout_s: float = 3600.0) -> list[Table]:
    """The whole suite with explicit arguments (``run`` maps the CLI flags onto it)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    systems = default_systems(quick) if systems is None else systems
    skipped: list[str] = []
    seqs: list[SeqSpec] = []

    def add(what: str, fn, *a):
        try:
            seqs.append(fn(*a))
        except Exception as e:  # a sequence that cannot be prepared is a note, not a crash
            log.warning("bench pipeline: %s not prepared: %s: %s", what, type(e).__name__, e)
            skipped.append(f"{what}: skipped ({type(e).__name__}: {e})")

    if synth_frames:
        add("synthetic site", synthetic_site, work, synth_frames)
    if data is not None and (data / KITCHEN).is_dir():
        if lit:
            add("redkitchen lit", kitchen_lit, data, frames)
        for lv in levels:
            add(f"redkitchen {lv}", kitchen_dark, data, work, frames, lv)
    elif levels or lit:
        skipped.append(f"redkitchen: skipped ({KITCHEN} not found in the shared data"
                       f"{'' if data is None else ' at ' + str(data)}; --data or $LOWLIGHT_MAPPER_DATA)")
    if use_euroc:
        if data is not None and (data / EUROC).is_dir():
            add("euroc", euroc, data)
        else:
            skipped.append(f"EuRoC: skipped ({EUROC} not found in the shared data)")
    tables, records = bench_tables(seqs, systems, work, seeds=seeds, isolate=isolate, quick=quick,
                                   timeout_s=timeout_s, notes=skipped)
    mem_records: list[dict] = []
    if memory_check:
        mem_table, mem_records = memory_check_table(work, data, memory_synthetic, timeout_s)
        tables.append(mem_table)
    tables.append(targets_table(records, mem_records))
    return tables


def bench_tables(seqs: list[SeqSpec], systems: list[SystemSpec], work: Path, seeds: int = 1, isolate: bool = True,
                 quick: bool = False, timeout_s: float = 3600.0, notes: list[str] | None = None
                 ) -> tuple[list[Table], list[dict]]:
    """Every system on every sequence: ([the main table], the per-system records with their runs)."""
    records = []
    for seq in seqs:
        records += bench_sequence(seq, systems, work, seeds=seeds, isolate=isolate, timeout_s=timeout_s)
    main = main_table(records, "Whole pipeline against its peers: accuracy, speed, memory")
    main.notes += list(notes or [])
    where = "in a fresh child process" if isolate else "in this process (not isolated: peak RSS is the process's so far)"
    main.notes.append(
        f"ATE: RMSE after Sim(3) alignment (median over the runs; spread = min-max), SE(3) beside it, of the "
        f"refined trajectory (ours: 30_refine/trajectory.tum); RPE: translation RMSE over 1 s after the Sim(3) scale. "
        f"'runs': {seeds} seed(s) of track.seed for our systems{' (--quick: fewer seeds)' if quick else ''}; Open3D "
        f"is deterministic, COLMAP runs once. 'with pose %': frames with a pose (COLMAP: share of the images it was "
        f"given, every 3rd frame, in its largest model; 'segments': the models it made; no SE(3) ATE, its scale is "
        f"arbitrary). ms/f: stage seconds from the run's .stage.json over all frames of the recording "
        f"(Open3D: odometry and TSDF; COLMAP: feature extraction + matching + mapping, over all frames, i.e. 1/3 of "
        f"its per-image cost). e2e = enhance + track + refine + fuse (ours; export/evaluate/report only in 'wall s'); "
        f"'e2e / duration' < 1 is faster than real time. Times and memory are those of the first run of each system, "
        f"{where}. F@2cm: mesh F-score against the true surface (synthetic site only), mesh aligned "
        f"by the rigid fit of the poses. Peers get the raw (dark) frames.")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    main.notes.append(f"Load average at the end: {load:.1f} on {os.cpu_count()} cores (times on a shared machine are "
                      f"upper bounds).")
    return [main, speed_table(records)], records


def memory_check_table(work: Path, data: Path | None, synthetic: bool = True, timeout_s: float = 3600.0
                       ) -> tuple[Table, list[dict]]:
    """Peak memory of 300 against 1000 frames: the kitchen (same volume) and the synthetic site (more volume)."""
    mem_sys = [SystemSpec("ours (uvle-fast)", "ours", ["enhance.method=uvle-fast"])]
    mem_seqs: list[SeqSpec] = []
    notes = []
    if data is not None and (data / KITCHEN).is_dir():
        for a, b in ((300, 300), (300, 1000)):
            try:
                mem_seqs.append(kitchen_pingpong(data, work, a, b))
            except Exception as e:
                notes.append(f"kitchen {a}->{b}: skipped ({type(e).__name__}: {e})")
    else:
        notes.append("redkitchen rows skipped: shared data not found")
    if synthetic:
        for n in (300, 1000):
            try:
                mem_seqs.append(synthetic_site(work, n))
            except Exception as e:
                notes.append(f"synthetic site {n} f: skipped ({type(e).__name__}: {e})")
    records: list[dict] = []
    for s in mem_seqs:
        records += bench_sequence(s, mem_sys, work / "memory", seeds=1, isolate=True, timeout_s=timeout_s)
    mt = memory_table(records)
    mt.notes += notes
    mt.notes.append("TSDF volume = allocated 16^3-voxel blocks at 2 cm (0.033 m^3 each): the scanned volume. The "
                    "kitchen played forward and back scans the same volume as its first 300 frames.")
    return mt, records


def run(args) -> list[Table]:
    from ..data import shared_data_dir

    quick = bool(getattr(args, "quick", False))
    seeds = args.seeds if getattr(args, "seeds", None) else (2 if quick else 5)
    out = Path(getattr(args, "out", None) or "bench_results")
    data = shared_data_dir(getattr(args, "data", None))
    if quick:
        return run_suite(out / "pipeline_work", data, frames=150, synth_frames=150, levels=("dim-to-dark",),
                         lit=True, use_euroc=True, seeds=seeds, memory_check=False, quick=True, timeout_s=1800)
    return run_suite(out / "pipeline_work", data, frames=500, synth_frames=300, levels=("dim", "dark", "dim-to-dark"),
                     lit=True, use_euroc=True, seeds=seeds, memory_check=True, memory_synthetic=True)


def speed_parts(recording: str | Path, run_dir: str | Path, frames: int = 60, recipe: str = "synthetic_site") -> Table:
    """CPU milliseconds per frame of the per-frame operations the speed work of issue 9 replaced, old beside new.

    ``run_dir``: a finished run of ``recording`` (its 10_enhance/frames and 30_refine/trajectory.tum).
    Every figure is the process's CPU time over ``frames`` frames, single-threaded (set
    ``OMP_NUM_THREADS=1``), so that a loaded machine distorts it least.
    """
    import cv2

    from ..config import load_recipe
    from ..enhance.api import get_enhancer
    from ..fuse.clean import triangle_components
    from ..fuse.tsdf import TSDFVolume, filter_depth, filter_depth_u16
    from ..geometry import Trajectory
    from ..fuse.stage import match_poses
    from ..io.framestore import FrameStore
    from ..io.open import open_sequence

    rec = load_recipe(recipe)
    seq = open_sequence(recording, rec)
    run_dir = Path(run_dir)
    n = min(frames, len(seq))
    t = Table(f"CPU ms per frame of the replaced operations ({n} frames of {Path(recording).name})",
              ["operation", "before", "ms/f before", "now", "ms/f now"])

    def cpu(fn, count=n):
        c0 = time.process_time()
        fn()
        return 1000.0 * (time.process_time() - c0) / max(count, 1)

    def drain(it):
        for _ in it:
            pass

    if hasattr(seq, "_iter_playback"):
        def playback():
            for f in seq._iter_playback():
                if f.index >= n - 1:
                    break
        t.add("read colour + depth", "pyrealsense2 playback", cpu(playback), "rosbags, one pass",
              cpu(lambda: drain(seq.iter_frames(range(n)))))
        t.add("read for track (depth)", "playback (all streams)", t.rows[-1][2], "depth only",
              cpu(lambda: drain(seq.iter_frames(range(n), color=False))))
    fr = [seq[i] for i in range(n)]
    enh = get_enhancer(rec.enhance)
    outs = []
    for b in range(0, n, 8):
        outs += enh.enhance_batch([f.grey_u8 for f in fr[b:b + 8]], [f.color_u8 for f in fr[b:b + 8]])
    t.add("enhance (uvle fast path)", "grey + colour output", cpu(lambda: [enh.enhance_batch(
        [f.grey_u8 for f in fr[b:b + 8]], [f.color_u8 for f in fr[b:b + 8]]) for b in range(0, n, 8)]),
          "grey only", cpu(lambda: [enh.enhance_grey_batch([f.grey_u8 for f in fr[b:b + 8]]) for b in range(0, n, 8)]))
    import dataclasses

    bf = get_enhancer(dataclasses.replace(rec.enhance, precision="bf16"))
    if bf.bf16:
        t.add("enhance network + gain", "fp32", t.rows[-1][4], "precision bf16 (opt-in)",
              cpu(lambda: [bf.enhance_grey_batch([f.grey_u8 for f in fr[b:b + 8]]) for b in range(0, n, 8)]))
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        def v1_write():
            for f, (g, c) in zip(fr, outs):
                cv2.imwrite(str(tmp / f"{f.index:06d}.grey.png"), g, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                cv2.imwrite(str(tmp / f"{f.index:06d}.color.jpg"), cv2.cvtColor(c, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 95])

        def v2_write():
            with FrameStore(tmp / "v2", color="derived") as fs:
                for f, (g, _c) in zip(fr, outs):
                    fs.write(f.index, f.timestamp, g)

        t.add("write enhanced frame", "PNG-1 grey + JPEG-95 colour", cpu(v1_write), "raw grey, colour derived",
              cpu(v2_write))
        fs = FrameStore(tmp / "v2")
        t.add("read grey (track, refine)", "PNG decode",
              cpu(lambda: [cv2.imread(str(tmp / f"{f.index:06d}.grey.png"), cv2.IMREAD_GRAYSCALE) for f in fr]),
              "memory map", cpu(lambda: [fs.grey(f.index) for f in fr]))
        t.add("enhanced colour (fuse)", "JPEG decode",
              cpu(lambda: [cv2.imread(str(tmp / f"{f.index:06d}.color.jpg")) for f in fr]), "derived on read",
              cpu(lambda: [fs.color(f.index, f.color_u8, f.grey_u8) for f in fr]))
    d16 = [f for f in seq.iter_frames(range(n), depth_as_u16=True)]
    t.add("depth filter (fuse)", "float metres", cpu(lambda: [filter_depth(f.meta["depth_u16"].astype(np.float32) *
                                                                          np.float32(f.meta["depth_scale"]), 0.15, 4.0,
                                                                          0.1) for f in d16]),
          "uint16 units", cpu(lambda: [filter_depth_u16(f.meta["depth_u16"], f.meta["depth_scale"], 0.15, 4.0, 0.1)
                                       for f in d16]))
    traj_file = run_dir / "30_refine" / "trajectory.tum"
    if traj_file.is_file():
        idx, poses = match_poses(seq.timestamps, Trajectory.read_tum(traj_file), 0.005)
        pose = {int(i): p for i, p in zip(idx, poses)}
        use = [f for f in d16 if f.index in pose]
        K = seq.intrinsics.K

        def integ(res, u16):
            vol = TSDFVolume(0.02, 4.0, 0.15, 4.0, res, 2000 * (16 // res) ** 3, 0.1, True, "cpu")
            for f in use:
                d = f.meta["depth_u16"]
                if u16:
                    vol.integrate(d, K, pose[f.index], f.color_u8, depth_scale=f.meta["depth_scale"])
                else:
                    vol.integrate(d.astype(np.float32) * np.float32(f.meta["depth_scale"]), K, pose[f.index], f.color_u8)
            integ.vol = vol

        before = cpu(lambda: integ(16, False), len(use))
        now = cpu(lambda: integ(8, True), len(use))
        t.add("TSDF integrate (with colour)", "16^3 blocks, float depth + colour", before,
              "8^3 blocks, uint16 depth + uint8 colour", now)
        mesh = integ.vol.extract_mesh(3.0)
        F = np.asarray(mesh.triangles)
        t.add("mesh pieces (cleaning), per mesh", "Open3D cluster_connected_triangles",
              cpu(lambda: mesh.cluster_connected_triangles(), 1), "scipy connected_components",
              cpu(lambda: triangle_components(F, len(mesh.vertices)), 1))
        t.add("point cloud, per mesh", "VoxelBlockGrid.extract_point_cloud", cpu(lambda: integ.vol.extract_point_cloud(3.0), 1),
              "mesh vertices", 0.0)
    seq.close()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    t.notes.append(f"CPU time of this process (OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}); "
                   f"load average {load:.1f} on {os.cpu_count()} cores. 'per mesh' rows: seconds x 1000 for one mesh "
                   f"of the first {n} frames.")
    return t


if __name__ == "__main__":  # the child process of run_system: one JSON line on stdout
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    if len(sys.argv) > 1 and sys.argv[1] == "--parts":  # python -m lowlight_mapper.bench.pipeline --parts BAG RUN [N]
        from .common import write_tables

        tab = speed_parts(sys.argv[2], sys.argv[3], int(sys.argv[4]) if len(sys.argv) > 4 else 60)
        print(tab.markdown())
        if len(sys.argv) > 5:
            write_tables([tab], sys.argv[5], "speed_parts", " ".join(["python -m lowlight_mapper.bench.pipeline"] + sys.argv[1:]))
        sys.exit(0)
    print(json.dumps(child_main(json.loads(sys.argv[1])), default=float))
