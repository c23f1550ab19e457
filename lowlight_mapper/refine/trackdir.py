"""Read (and, for synthetic tests, write) the track stage's folder ``20_track/``.

The contract is in ``docs/ARCHITECTURE.md``: ``trajectory.tum``, ``frames.csv``, ``keyframes.txt``,
``tracks.npz`` and ``intrinsics.json``. :func:`load_track_dir` validates everything it reads and
raises :class:`~lowlight_mapper.errors.InputError` naming the file and the problem.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import Intrinsics, Trajectory

FRAMES_COLUMNS = ("index", "timestamp", "status", "segment", "keyframe", "corners", "tracked", "inliers",
                  "parallax_px", "ms")


@dataclass
class TrackData:
    """Everything the refine stage reads from a track folder.

    Attributes:
        intrinsics: of the tracked (undistorted) images.
        mode: ``"rgbd"`` (metric) or ``"mono"`` (scale arbitrary).
        kf_frames (K,) int64: frame index of each keyframe; kf_segment (K,) int64;
        kf_world_from_cam (K, 4, 4): VO poses of the keyframes.
        obs_kf, obs_track (M,) int64; obs_uv (M, 2) float64 pixels; obs_depth_m (M,) (0 = none).
        trajectory: VO poses of every frame with a pose (``trajectory.tum``).
        frame_index, frame_timestamp, frame_segment (F,): rows of ``frames.csv`` (all frames, lost ones too);
        frame_status (F,) str.
    """

    intrinsics: Intrinsics
    mode: str
    kf_frames: np.ndarray
    kf_segment: np.ndarray
    kf_world_from_cam: np.ndarray
    obs_kf: np.ndarray
    obs_track: np.ndarray
    obs_uv: np.ndarray
    obs_depth_m: np.ndarray
    trajectory: Trajectory
    frame_index: np.ndarray
    frame_timestamp: np.ndarray
    frame_segment: np.ndarray
    frame_status: np.ndarray
    path: Path | None = None
    extra: dict = field(default_factory=dict)

    @property
    def num_keyframes(self) -> int:
        return len(self.kf_frames)

    @property
    def kf_timestamps(self) -> np.ndarray:
        lut = dict(zip(self.frame_index.tolist(), self.frame_timestamp.tolist()))
        return np.array([lut.get(int(f), np.nan) for f in self.kf_frames])

    @property
    def segments(self) -> np.ndarray:
        return np.unique(self.kf_segment)

    def subset_keyframes(self, keep: np.ndarray) -> "TrackData":
        """The same track folder with only the keyframes where ``keep`` (K,) bool is true and their observations;
        frames and the VO trajectory are untouched. ``extra["kf_index"]``: the kept keyframes' indices here."""
        keep = np.asarray(keep, bool)
        if keep.shape != (self.num_keyframes,):
            raise ValueError(f"keep must have one entry per keyframe ({self.num_keyframes}), got {keep.shape}")
        idx = np.nonzero(keep)[0]
        remap = np.full(self.num_keyframes, -1, np.int64)
        remap[idx] = np.arange(len(idx))
        base = self.extra.get("kf_index")
        sub = self.subset_observations(keep[self.obs_kf])
        return replace(sub, kf_frames=self.kf_frames[idx], kf_segment=self.kf_segment[idx],
                       kf_world_from_cam=self.kf_world_from_cam[idx], obs_kf=remap[sub.obs_kf],
                       extra=dict(self.extra, kf_index=idx if base is None else np.asarray(base)[idx]))

    def subset_observations(self, keep: np.ndarray) -> "TrackData":
        """The same track folder with only the observations where ``keep`` (M,) bool is true."""
        return replace(self, obs_kf=self.obs_kf[keep], obs_track=self.obs_track[keep], obs_uv=self.obs_uv[keep],
                       obs_depth_m=self.obs_depth_m[keep])

    def frame_pose_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(frame indices, timestamps, VO poses) of the frames that have a pose, matched via timestamps."""
        t2i = {round(float(t), 6): int(i) for i, t in zip(self.frame_index, self.frame_timestamp)}
        idx = np.array([t2i.get(round(float(t), 6), -1) for t in self.trajectory.timestamps], dtype=np.int64)
        if np.any(idx < 0):
            # trajectory rows without a frames.csv row: fall back to nearest timestamps
            order = np.argsort(self.frame_timestamp)
            ts = self.frame_timestamp[order]
            for k in np.nonzero(idx < 0)[0]:
                j = int(np.clip(np.searchsorted(ts, self.trajectory.timestamps[k]), 0, len(ts) - 1))
                if j > 0 and abs(ts[j - 1] - self.trajectory.timestamps[k]) < abs(ts[j] - self.trajectory.timestamps[k]):
                    j -= 1
                idx[k] = int(self.frame_index[order[j]])
        return idx, self.trajectory.timestamps.copy(), self.trajectory.world_from_cam.copy()


def _read_frames_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import csv

    if not path.is_file():
        raise InputError(path, "frames.csv not found")
    idx, ts, seg, status = [], [], [], []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in ("index", "timestamp", "status", "segment") if c not in (reader.fieldnames or [])]
        if missing:
            raise InputError(path, f"missing columns {missing}")
        for lineno, row in enumerate(reader, 2):
            try:
                idx.append(int(row["index"]))
                ts.append(float(row["timestamp"]))
                seg.append(int(row["segment"]) if row["segment"] not in ("", None) else -1)
            except (TypeError, ValueError):
                raise InputError(path, f"line {lineno}: bad number") from None
            status.append(row["status"])
    return np.array(idx, np.int64), np.array(ts), np.array(seg, np.int64), np.array(status, dtype=str)


def load_track_dir(track_dir: str | Path) -> TrackData:
    """Load and check a track folder (``20_track/``)."""
    d = Path(track_dir)
    if not d.is_dir():
        raise InputError(d, "track folder not found")
    ipath = d / "intrinsics.json"
    if not ipath.is_file():
        raise InputError(ipath, "intrinsics.json not found")
    try:
        intr = Intrinsics.from_dict(json.loads(ipath.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise InputError(ipath, f"not valid intrinsics ({e})") from None
    npz_path = d / "tracks.npz"
    if not npz_path.is_file():
        raise InputError(npz_path, "tracks.npz not found")
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError) as e:
        raise InputError(npz_path, f"unreadable ({e})") from None
    need = ["kf_frames", "kf_segment", "kf_world_from_cam", "obs_kf", "obs_track", "obs_uv"]
    missing = [k for k in need if k not in arrays]
    if missing:
        raise InputError(npz_path, f"missing arrays {missing}")
    K = len(arrays["kf_frames"])
    M = len(arrays["obs_kf"])
    kf_pose = np.asarray(arrays["kf_world_from_cam"], np.float64)
    if kf_pose.shape != (K, 4, 4) or len(arrays["kf_segment"]) != K:
        raise InputError(npz_path, f"keyframe arrays disagree: {K} frames, poses {kf_pose.shape}, "
                                   f"{len(arrays['kf_segment'])} segments")
    obs_uv = np.asarray(arrays["obs_uv"], np.float64).reshape(-1, 2) if M else np.zeros((0, 2))
    obs_depth = np.asarray(arrays.get("obs_depth_m", np.zeros(M)), np.float64).reshape(-1)
    if len(arrays["obs_track"]) != M or len(obs_uv) != M or len(obs_depth) != M:
        raise InputError(npz_path, "observation arrays have different lengths")
    obs_kf = np.asarray(arrays["obs_kf"], np.int64)
    if M and (obs_kf.min() < 0 or obs_kf.max() >= K):
        raise InputError(npz_path, f"obs_kf out of range 0..{K - 1}")
    if not np.all(np.isfinite(kf_pose)) or not np.all(np.isfinite(obs_uv)):
        raise InputError(npz_path, "non-finite poses or pixel positions")
    mode = str(arrays["mode"]) if "mode" in arrays else ("rgbd" if np.any(obs_depth > 0) else "mono")
    if mode not in ("rgbd", "mono"):
        raise InputError(npz_path, f"mode must be 'rgbd' or 'mono', got {mode!r}")
    if K < 2:
        raise InputError(npz_path, f"only {K} keyframe(s): nothing to refine")
    traj = Trajectory.read_tum(d / "trajectory.tum")
    fidx, fts, fseg, fstatus = _read_frames_csv(d / "frames.csv")
    obs_depth = np.where(np.isfinite(obs_depth), obs_depth, 0.0)
    return TrackData(intr, mode, np.asarray(arrays["kf_frames"], np.int64), np.asarray(arrays["kf_segment"], np.int64),
                     kf_pose, obs_kf, np.asarray(arrays["obs_track"], np.int64), obs_uv, obs_depth, traj,
                     fidx, fts, fseg, fstatus, path=d)


def write_track_dir(data: TrackData, out_dir: str | Path) -> Path:
    """Write a :class:`TrackData` as a track folder (used by the synthetic generator and tests)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "intrinsics.json").write_text(json.dumps(data.intrinsics.to_dict(), indent=2))
    np.savez(out / "tracks.npz", kf_frames=data.kf_frames, kf_segment=data.kf_segment,
             kf_world_from_cam=data.kf_world_from_cam, obs_kf=data.obs_kf, obs_track=data.obs_track,
             obs_uv=data.obs_uv, obs_depth_m=data.obs_depth_m, mode=np.array(data.mode))
    data.trajectory.write_tum(out / "trajectory.tum")
    kf_set = set(data.kf_frames.tolist())
    lines = [",".join(FRAMES_COLUMNS)]
    for i, t, s, st in zip(data.frame_index, data.frame_timestamp, data.frame_segment, data.frame_status):
        lines.append(f"{i},{t:.9f},{st},{s},{int(int(i) in kf_set)},0,0,0,0,0")
    (out / "frames.csv").write_text("\n".join(lines) + "\n")
    ts = dict(zip(data.frame_index.tolist(), data.frame_timestamp.tolist()))
    (out / "keyframes.txt").write_text("".join(f"{f} {ts.get(int(f), 0.0):.9f} {s}\n"
                                               for f, s in zip(data.kf_frames, data.kf_segment)))
    return out
