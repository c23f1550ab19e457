"""The one data model every reader produces: :class:`Frame` and the streaming :class:`Sequence`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ..geometry import Intrinsics, Trajectory


def rgb_to_grey(color_u8: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB uint8 -> (H, W) uint8 luma (ITU-R BT.601, as OpenCV)."""
    import cv2

    return cv2.cvtColor(color_u8, cv2.COLOR_RGB2GRAY)


@dataclass
class Frame:
    """One time step of a recording.

    Attributes:
        index: position in the sequence, 0-based.
        timestamp: seconds, float64.
        color_u8: (H, W, 3) RGB uint8, or None for grey-only sensors.
        grey_u8: (H, W) uint8; computed from ``color_u8`` when the sensor is colour.
        depth_m: (H, W) float32 metres, 0 = invalid, registered to the colour/grey image
            (same size and intrinsics), or None.
        intrinsics: of the image (and of ``depth_m``, which is registered to it).
        world_from_cam_gt: ground-truth 4x4 pose of this frame's camera, or None.
    """

    index: int
    timestamp: float
    intrinsics: Intrinsics
    color_u8: np.ndarray | None = None
    grey_u8: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    world_from_cam_gt: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.grey_u8 is None and self.color_u8 is not None:
            self.grey_u8 = rgb_to_grey(self.color_u8)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        img = self.grey_u8
        return int(img.shape[1]), int(img.shape[0])


class Sequence(ABC):
    """A recording that streams :class:`Frame` objects; never holds the whole recording in memory.

    Subclasses set the attributes in ``__init__`` (cheap: they read indexes and metadata, not
    images) and implement :meth:`_load`. Random access (``seq[i]``) works where
    ``random_access`` is True; iteration always works.
    """

    #: short name of the format, e.g. ``"euroc"``, ``"tum"``, ``"7scenes"``, ``"bag"``, ``"images"``, ``"video"``
    format: str = "?"
    #: ``"rgbd"`` (colour + depth) or ``"mono"``
    sensor: str = "mono"
    random_access: bool = True
    #: ``iter_frames([i], color=False, ...)`` reads one frame's depth cheaply (no colour decode, no
    #: re-opening of the file): the refine stage's keyframe depth reads use it when set
    partial_random_access: bool = False

    def __init__(self, path: Path, intrinsics: Intrinsics, timestamps: np.ndarray, streams: tuple[str, ...]):
        self.path = Path(path)
        self.intrinsics = intrinsics
        self.timestamps = np.asarray(timestamps, dtype=np.float64)
        self.streams = tuple(streams)
        self.depth_scale: float | None = None  # metres per depth unit in the file, if any
        self.groundtruth: Trajectory | None = None  # world_from_cam at frame times (aligned with frames)
        self.gt_mesh_path: Path | None = None
        self.extra: dict = {}

    # ---- abstract ------------------------------------------------------------------------
    @abstractmethod
    def _load(self, index: int) -> Frame:
        """Load frame ``index`` (0-based)."""

    # ---- common --------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, index: int) -> Frame:
        if not self.random_access:
            raise TypeError(f"{self.format} sequences stream only; iterate instead of indexing")
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range (0..{n - 1})")
        return self._load(index)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self._load(i)

    def iter_range(self, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[Frame]:
        stop = len(self) if stop is None else min(stop, len(self))
        if self.random_access:
            for i in range(start, stop, step):
                yield self._load(i)
        else:
            for f in self:
                if f.index >= stop:
                    break
                if f.index >= start and (f.index - start) % step == 0:
                    yield f

    @property
    def duration(self) -> float:
        return float(self.timestamps[-1] - self.timestamps[0]) if len(self) > 1 else 0.0

    @property
    def rate(self) -> float:
        """Frames per second (median of timestamp differences)."""
        if len(self) < 2:
            return 0.0
        dt = float(np.median(np.diff(self.timestamps)))
        return 1.0 / dt if dt > 0 else 0.0

    @property
    def has_depth(self) -> bool:
        return "depth" in self.streams

    def close(self) -> None:
        """Release file handles (playback pipelines, video captures)."""

    def __enter__(self) -> "Sequence":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def info(self) -> dict:
        """What the recording holds, as plain types (printed by ``lowlight-mapper info``)."""
        k = self.intrinsics
        return {
            "path": str(self.path),
            "format": self.format,
            "sensor": self.sensor,
            "streams": list(self.streams),
            "frames": len(self),
            "duration_s": round(self.duration, 3),
            "rate_hz": round(self.rate, 3),
            "resolution": [k.width, k.height],
            "intrinsics": k.to_dict(),
            "depth_scale": self.depth_scale,
            "groundtruth": self.groundtruth is not None,
            "groundtruth_poses": 0 if self.groundtruth is None else len(self.groundtruth),
            "gt_mesh": None if self.gt_mesh_path is None else str(self.gt_mesh_path),
            **({"extra": self.extra} if self.extra else {}),
        }
