"""Write any stream of frames as a recording: RealSense ``.bag``, TUM RGB-D folder or 7-Scenes folder.

Streaming (one frame in memory at a time) and atomic: the output is written under a temporary
name beside the target and renamed into place when complete, so a killed write never leaves
something that looks like a finished recording. Ground truth goes beside it as the readers
expect (``site.bag`` -> ``site.groundtruth.tum`` and ``site.gt_mesh.ply``; folders ->
``groundtruth.txt`` and ``gt_mesh.ply`` inside). When ``groundtruth`` is not given, the frames'
``world_from_cam_gt`` poses are collected and written instead.
"""

from __future__ import annotations

import itertools
import logging
import os
import shutil
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import InputError
from ..geometry import Intrinsics, Trajectory
from .base import Frame

log = logging.getLogger(__name__)

WRITE_FORMATS = ("bag", "tum", "7scenes")


class _GtCollector:
    """Pass frames through, remembering ``world_from_cam_gt`` and filling it from ``groundtruth``."""

    def __init__(self, frames: Iterable[Frame], groundtruth: Trajectory | None):
        self.frames = frames
        self.gt = groundtruth
        self.times: list[float] = []
        self.poses: list[np.ndarray] = []

    def __iter__(self):
        for f in self.frames:
            if f.world_from_cam_gt is None and self.gt is not None and len(self.gt):
                j = int(np.argmin(np.abs(self.gt.timestamps - f.timestamp)))
                if abs(self.gt.timestamps[j] - f.timestamp) < 1e-6:
                    f.world_from_cam_gt = self.gt.world_from_cam[j]
            if f.world_from_cam_gt is not None:
                self.times.append(float(f.timestamp))
                self.poses.append(np.asarray(f.world_from_cam_gt, dtype=np.float64))
            yield f

    def trajectory(self) -> Trajectory | None:
        if self.gt is not None:
            return self.gt
        if not self.poses:
            return None
        return Trajectory(np.asarray(self.times), np.stack(self.poses))


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.partial-{os.getpid()}")


def write_sequence(frames: Iterable[Frame], out_path: str | Path, fmt: str, intrinsics: Intrinsics,
                   rate_hz: float = 30.0, depth_scale: float = 0.001, groundtruth: Trajectory | None = None,
                   gt_mesh: str | Path | None = None, n_frames: int | None = None, overwrite: bool = False) -> Path:
    """Write ``frames`` as a recording of format ``fmt`` (``bag`` | ``tum`` | ``7scenes``) at ``out_path``.

    Args:
        frames: any iterable of :class:`Frame` (a ``Sequence``, a generator), timestamps increasing.
            Colour (or grey) images must match ``intrinsics``; ``depth_m`` registered to them.
        intrinsics: of the images (written into the bag / ``camera-intrinsics.txt`` / ``camera.yaml``).
        rate_hz: nominal frame rate (bag stream info).
        depth_scale: metres per depth unit in the bag (TUM always uses 1/5000, 7-Scenes 1/1000).
        groundtruth: ``world_from_cam`` at frame times; default: the frames' own ground truth.
        gt_mesh: a ground-truth mesh file copied beside / into the recording.
        n_frames: for the progress bar.
        overwrite: replace an existing ``out_path`` (default: refuse).

    Returns the path written. Colour and 16-bit depth read back bit-exact with
    :func:`~lowlight_mapper.io.open_sequence`.
    """
    out = Path(out_path)
    if fmt not in WRITE_FORMATS:
        raise InputError(out, f"cannot write format {fmt!r} (one of {', '.join(WRITE_FORMATS)})")
    for name, v in (("rate_hz", rate_hz), ("depth_scale", depth_scale)):
        if not (np.isfinite(v) and v > 0):
            raise InputError(out, f"{name} must be > 0, got {v!r}")
    if out.exists() and not overwrite:
        raise InputError(out, "output exists (use overwrite / --overwrite to replace it)")
    if gt_mesh is not None and not Path(gt_mesh).is_file():
        raise InputError(gt_mesh, "ground-truth mesh not found")
    if fmt == "bag" and out.suffix.lower() != ".bag":
        raise InputError(out, "a RealSense recording needs the .bag extension")
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise InputError(out, "no frames to write") from None
    stream = _GtCollector(itertools.chain([first], it), groundtruth)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out)
    tmp = _tmp_name(out)
    _remove(tmp)
    try:
        if fmt == "bag":
            from .bag import write_bag

            n = write_bag(stream, tmp, intrinsics, rate_hz, depth_scale, with_depth=first.depth_m is not None,
                          grey_only=first.color_u8 is None, n_frames=n_frames)
        elif fmt == "tum":
            from .tum import write_tum_folder

            tmp.mkdir()
            n = write_tum_folder(stream, tmp, intrinsics, n_frames=n_frames)
        else:
            from .sevenscenes import write_sevenscenes_folder

            tmp.mkdir()
            n = write_sevenscenes_folder(stream, tmp, intrinsics, n_frames=n_frames)
        gt = stream.trajectory()
        if fmt == "bag":
            stem = out.with_suffix("")
            gt_file = stem.with_name(stem.name + ".groundtruth.tum")
            mesh_file = stem.with_name(stem.name + ".gt_mesh.ply")
        else:
            gt_file, mesh_file = tmp / "groundtruth.txt", tmp / "gt_mesh.ply"
        if overwrite and out.exists():
            _remove(out)
        if fmt == "bag":
            for side in (gt_file, mesh_file):
                if side.exists():
                    side.unlink()
        if gt is not None:
            gt.write_tum(gt_file, header="ground truth, world_from_cam of the image camera (lowlight_mapper)")
        if gt_mesh is not None:
            _copy_atomic(Path(gt_mesh), mesh_file)
        tmp.replace(out)
    except BaseException:
        _remove(tmp)
        raise
    log.info("wrote %s (%s, %d frames%s)", out, fmt, n, ", with ground truth" if gt is not None else "")
    return out


def remove_stale_partials(out: Path, marker: str = "partial") -> list[Path]:
    """Remove ``.NAME.partial-PID`` beside ``out`` left by writes whose process is gone.

    A write killed outright (SIGKILL, power loss, or SIGTERM while pycolmap's signal handler is
    installed) cannot clean up after itself; its temporary recording (hundreds of MB for a bag)
    used to stay beside the output for good, since a later write only removes its own PID's.
    """
    from ..run import pid_alive

    gone = []
    for p in Path(out).parent.glob(f".{Path(out).name}.{marker}-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid == os.getpid() or pid_alive(pid):
            continue
        log.info("removing %s, left half-written by an interrupted write (process %d)", p, pid)
        _remove(p)
        gone.append(p)
    return gone


def _copy_atomic(src: Path, dst: Path) -> None:
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists():
        p.unlink()
