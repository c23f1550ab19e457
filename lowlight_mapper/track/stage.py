"""The track stage: run the KLT VO over a recording and write the files of ``20_track/``.

``track_stage(cfg, seq, frames, out_dir)`` reads grey images from the enhanced FrameStore when
one is given (else from the recording), depth and intrinsics from the recording, and writes
(see docs/ARCHITECTURE.md): ``trajectory.tum``, ``frames.csv``, ``keyframes.txt``,
``tracks.npz``, ``intrinsics.json`` and ``stats.png``. Every file is written under a temporary
name and renamed into place.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..errors import InputError, StageError
from ..geometry import Intrinsics, Trajectory
from ..progress import progress
from .config import TrackConfig
from .vo import FrameResult, TrackerBase

log = logging.getLogger(__name__)

VERSION = 1  # output unchanged by the I/O changes of issue 9
FRAMES_CSV_COLUMNS = ("index", "timestamp", "status", "segment", "keyframe", "corners", "tracked", "inliers",
                      "parallax_px", "ms")


def resolve_mode(cfg: TrackConfig, has_depth: bool) -> str:
    if cfg.mode == "auto":
        return "rgbd" if has_depth else "mono"
    if cfg.mode == "rgbd" and not has_depth:
        raise InputError(None, "track.mode is rgbd but the recording has no depth stream (use mode: mono)")
    return cfg.mode


def make_tracker(cfg: TrackConfig, intrinsics: Intrinsics, mode: str) -> TrackerBase:
    if mode == "rgbd":
        from .rgbd import RGBDTracker

        return RGBDTracker(cfg, intrinsics)
    from .mono import MonoTracker

    return MonoTracker(cfg, intrinsics)


def run_tracker(tracker: TrackerBase, frames: Iterable[tuple[int, float, np.ndarray, np.ndarray | None]],
                total: int | None = None, desc: str = "track") -> list[FrameResult]:
    """Feed ``(index, timestamp, grey_u8, depth_m or None)`` tuples to ``tracker``; returns per-frame results."""
    out = []
    for index, ts, grey, depth in progress(frames, total=total, desc=desc):
        if grey is None or grey.ndim != 2:
            raise InputError(None, f"frame {index}: tracking needs a grey (H, W) image")
        out.append(tracker.process(int(index), float(ts), grey, depth))
    out = getattr(tracker, "finalise", lambda r: r)(out)
    return out


def enhanced_frames(seq, enhancer, use_depth: bool = True, batch_size: int = 8):
    """Grey enhanced on the fly by ``enhancer`` (``enhance.api.Enhancer``), depth from the recording."""
    from ..enhance.stage import enhance_grey_frames

    enhancer.reset()
    for fr, grey, _ms in enhance_grey_frames(enhancer, (f for f in seq), batch_size):
        yield fr.index, fr.timestamp, grey, (fr.depth_m if use_depth else None)


def sequence_frames(seq, frames=None, use_depth: bool = True) -> Iterator[tuple[int, float, np.ndarray, np.ndarray | None]]:
    """Grey from ``frames`` (a FrameStore) when it holds the frame, else from the recording; depth from the recording.

    With a FrameStore only the depth stream of the recording is decoded (where the reader can
    skip colour); everything is read in a background thread, ahead of the tracker.
    """
    from ..io.stream import prefetch, read_frames

    k = seq.intrinsics
    src = read_frames(seq, color=frames is None, depth=use_depth)

    def items():
        for fr in src:
            grey = fr.grey_u8
            if frames is not None:
                if fr.index not in frames:
                    raise InputError(frames.root, f"enhanced frame {fr.index} missing from the frame store")
                grey = frames.grey(fr.index)
                shape = fr.grey_u8.shape if fr.grey_u8 is not None else (k.height, k.width)
                if grey.shape != shape:
                    raise InputError(frames.root, f"frame {fr.index}: enhanced image {grey.shape} differs from the recording's {shape}")
            yield fr.index, fr.timestamp, grey, (fr.depth_m if use_depth else None)

    yield from prefetch(items(), depth=8, name="track-read")


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def trajectory_of(results: list[FrameResult]) -> Trajectory:
    rows = [r for r in results if r.world_from_cam is not None]
    if not rows:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    return Trajectory(np.array([r.timestamp for r in rows]), np.stack([r.world_from_cam for r in rows]))


def write_frames_csv(results: list[FrameResult], path: Path) -> None:
    lines = [",".join(FRAMES_CSV_COLUMNS)]
    for r in results:
        lines.append(f"{r.index},{r.timestamp:.9f},{r.status},{r.segment},{int(r.keyframe)},{r.corners},{r.tracked},"
                     f"{r.inliers},{r.parallax_px:.3f},{r.ms:.3f}")
    tmp = _tmp(path)
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


def read_frames_csv(path: str | Path) -> list[dict]:
    """Rows of a ``frames.csv`` as dicts (numbers converted)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "frames.csv not found")
    lines = path.read_text().strip().splitlines()
    head = lines[0].split(",")
    if tuple(head) != FRAMES_CSV_COLUMNS:
        raise InputError(path, f"unexpected header {lines[0]!r}")
    out = []
    for ln in lines[1:]:
        v = ln.split(",")
        out.append({"index": int(v[0]), "timestamp": float(v[1]), "status": v[2], "segment": int(v[3]),
                    "keyframe": bool(int(v[4])), "corners": int(v[5]), "tracked": int(v[6]), "inliers": int(v[7]),
                    "parallax_px": float(v[8]), "ms": float(v[9])})
    return out


def tracks_arrays(tracker: TrackerBase) -> dict[str, np.ndarray]:
    kfs = tracker.keyframes
    obs_kf, obs_track, obs_uv, obs_d = [], [], [], []
    for k, kf in enumerate(kfs):
        obs_kf.append(np.full(len(kf.ids), k, np.int64))
        obs_track.append(kf.ids.astype(np.int64))
        obs_uv.append(kf.uv.astype(np.float64).reshape(-1, 2))
        obs_d.append(np.asarray(kf.depth_m, np.float64).reshape(-1))
    cat = (lambda xs, shape, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt))
    return {
        "kf_frames": np.array([kf.frame_index for kf in kfs], np.int64),
        "kf_segment": np.array([kf.segment for kf in kfs], np.int64),
        "kf_world_from_cam": np.stack([kf.world_from_cam for kf in kfs]).astype(np.float64) if kfs
        else np.zeros((0, 4, 4)),
        "obs_kf": cat(obs_kf, (0,), np.int64),
        "obs_track": cat(obs_track, (0,), np.int64),
        "obs_uv": cat(obs_uv, (0, 2), np.float64),
        "obs_depth_m": cat(obs_d, (0,), np.float64),
        "mode": np.array(tracker.mode),
    }


def plot_stats(results: list[FrameResult], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = np.array([r.index for r in results])
    # fixed margins instead of tight_layout (which lays the figure out by drawing it once more: a third of
    # the plot's 0.25 s, inside the mapping time)
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True,
                             gridspec_kw=dict(left=0.12, right=0.98, top=0.95, bottom=0.07, hspace=0.12))
    ax = axes[0]
    ax.plot(idx, [r.corners for r in results], label="corners", lw=1)
    ax.plot(idx, [r.tracked for r in results], label="tracked", lw=1)
    ax.plot(idx, [r.inliers for r in results], label="inliers", lw=1)
    kf = [r.index for r in results if r.keyframe]
    ax.plot(kf, np.zeros(len(kf)), "|", color="k", label="keyframe")
    ax.set_ylabel("count")
    ax.legend(loc="upper right", fontsize=8, ncol=4)
    ax.set_title(title)
    ax = axes[1]
    ax.plot(idx, [r.ms for r in results], lw=1, color="tab:purple")
    ax.set_ylabel("ms / frame")
    ax = axes[2]
    codes = {"tracked": 0, "relocalised": 1, "new_segment": 2, "lost": 3}
    colours = {"tracked": "tab:green", "relocalised": "tab:orange", "new_segment": "tab:blue", "lost": "tab:red"}
    for s, c in codes.items():
        xs = [r.index for r in results if r.status == s]
        ax.scatter(xs, np.full(len(xs), c), s=6, color=colours[s], label=f"{s} ({len(xs)})")
    ax.set_yticks(list(codes.values()), list(codes.keys()))
    ax.set_xlabel("frame")
    ax.legend(loc="upper right", fontsize=8, ncol=4)
    tmp = _tmp(path).with_suffix(".png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def summarise(results: list[FrameResult], tracker: TrackerBase) -> dict:
    st = [r.status for r in results]
    ms = np.array([r.ms for r in results]) if results else np.zeros(1)
    n = max(len(results), 1)
    return {
        "mode": tracker.mode,
        "scale": tracker.scale_note,
        "frontend": tracker.cfg.frontend,
        "frames": len(results),
        "tracked": st.count("tracked"),
        "relocalised": st.count("relocalised"),
        "lost": st.count("lost"),
        "new_segment": st.count("new_segment"),
        "segments": len({r.segment for r in results if r.status != "lost" and r.segment >= 0}),
        "keyframes": len(tracker.keyframes),
        "with_pose": sum(r.world_from_cam is not None for r in results),
        "share_with_pose": round(sum(r.world_from_cam is not None for r in results) / n, 4),
        "depth_carried": sum(r.source in ("icp", "reloc-icp") for r in results),
        "ms_mean": round(float(ms.mean()), 3),
        "ms_median": round(float(np.median(ms)), 3),
        "fps": round(1000.0 / float(ms.mean()), 1) if ms.mean() > 0 else None,
    }


def write_outputs(tracker: TrackerBase, results: list[FrameResult], intrinsics: Intrinsics, out_dir: Path,
                  plot: bool = True) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    traj = trajectory_of(results)
    header = f"lowlight_mapper track ({tracker.mode}, frontend {tracker.cfg.frontend}); scale: {tracker.scale_note}"
    traj.write_tum(out_dir / "trajectory.tum", header=header)
    write_frames_csv(results, out_dir / "frames.csv")
    kf_lines = ["# frame_index timestamp segment"] + [f"{kf.frame_index} {kf.timestamp:.9f} {kf.segment}"
                                                      for kf in tracker.keyframes]
    tmp = _tmp(out_dir / "keyframes.txt")
    tmp.write_text("\n".join(kf_lines) + "\n")
    tmp.replace(out_dir / "keyframes.txt")
    tmp = _tmp(out_dir / "tracks.npz").with_suffix(".npz")
    np.savez(tmp, **tracks_arrays(tracker))  # uncompressed: 1.6 MB for 300 frames, and 0.16 s less than zlib
    os.replace(tmp, out_dir / "tracks.npz")
    tmp = _tmp(out_dir / "intrinsics.json")
    tmp.write_text(json.dumps(intrinsics.to_dict(), indent=2) + "\n")
    tmp.replace(out_dir / "intrinsics.json")
    summary = summarise(results, tracker)
    if plot and results:
        plot_stats(results, out_dir / "stats.png",
                   f"{tracker.mode} VO, {tracker.cfg.frontend}: {summary['tracked']} tracked, "
                   f"{summary['relocalised']} relocalised, {summary['lost']} lost, {summary['segments']} segment(s)")
    summary["files"] = ["trajectory.tum", "frames.csv", "keyframes.txt", "tracks.npz", "intrinsics.json"] + (
        ["stats.png"] if plot and results else [])
    return summary


def track_stage(cfg: TrackConfig, seq, frames=None, out_dir: str | Path = "20_track", enhancer=None,
                plot_default: bool = True) -> dict:
    """Track ``seq`` (grey from ``frames`` when given) and write the stage files into ``out_dir``.

    ``frames``: a FrameStore of enhanced frames (the enhance stage's output) or None (the
    recording's grey). ``enhancer``: alternatively an ``enhance.api.Enhancer`` applied on the fly
    (the ``track`` command's ``--enhance``). ``plot_default``: whether to write ``stats.png`` when
    ``cfg.stats_plot`` is null (the pipeline passes False: its report draws the same plot).
    """
    out_dir = Path(out_dir)
    if len(seq) == 0:
        raise InputError(getattr(seq, "path", None), "recording has no frames")
    mode = resolve_mode(cfg, seq.has_depth)
    intr = seq.intrinsics
    if intr.has_distortion:
        raise StageError(f"{seq.path}: images with lens distortion reach the tracker; enable reader.undistort")
    if mode == "mono":
        log.info("monocular tracking: the trajectory's scale is arbitrary (not metric)")
    tracker = make_tracker(cfg, intr, mode)
    t0 = time.perf_counter()
    use_depth = mode == "rgbd"
    src = (enhanced_frames(seq, enhancer, use_depth) if enhancer is not None and frames is None
           else sequence_frames(seq, frames, use_depth))
    results = run_tracker(tracker, src, total=len(seq), desc=f"track {mode}")
    wall = time.perf_counter() - t0
    summary = write_outputs(tracker, results, intr, out_dir,
                            plot=plot_default if cfg.stats_plot is None else bool(cfg.stats_plot))
    summary["wall_s"] = round(wall, 3)
    log.info("track: %d frames, %d tracked, %d relocalised, %d lost, %d segment(s), %d keyframes, %.1f ms/frame (VO)",
             summary["frames"], summary["tracked"], summary["relocalised"], summary["lost"], summary["segments"],
             summary["keyframes"], summary["ms_mean"])
    return summary
