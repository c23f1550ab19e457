"""Monocular image folders and video files; intrinsics come from the recipe's ``camera`` section.

Image folders: every ``.png/.jpg/.jpeg/.bmp/.tif/.tiff`` file, sorted. When every file name is a
number (``1403715273262142976.png``, ``1305031102.175304.png``) it is the timestamp: integers
above 1e15 are nanoseconds, other values above 1e6 seconds; otherwise (``000012.png``,
``frame_3.jpg``) the frame time is ``index / reader.rate_hz`` (default 30 Hz). Numeric names sort
numerically. Videos: any container OpenCV reads; times are ``index / fps`` (``reader.rate_hz``
overrides), streamed in order (no random access).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from .base import Frame, Sequence
from .common import Undistorter, camera_intrinsics, check_increasing, read_image, select_indices

log = logging.getLogger(__name__)

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv"}
_NUM_RE = re.compile(r"^\d+(\.\d+)?$")


def list_images(folder: Path) -> list[Path]:
    return [p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS]


def timestamps_from_names(paths: list[Path], rate_hz: float) -> tuple[list[Path], np.ndarray, str]:
    """Sort image paths and give their times: ('ns' | 's' | 'index', see the module doc)."""
    stems = [p.stem for p in paths]
    if stems and all(_NUM_RE.match(s) for s in stems):
        vals = np.array([float(s) for s in stems])
        order = np.argsort(vals, kind="stable")
        paths = [paths[i] for i in order]
        stems = [stems[i] for i in order]
        if all("." not in s for s in stems) and vals.min() > 1e15:
            return paths, np.array([int(s) for s in stems], dtype=np.int64) / 1e9, "ns"
        if vals.min() > 1e6:
            return paths, vals[order], "s"
        return paths, np.arange(len(paths)) / rate_hz, "index"
    paths = sorted(paths, key=lambda p: _natural_key(p.name))
    return paths, np.arange(len(paths)) / rate_hz, "index"


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


class ImageFolderSequence(Sequence):
    format = "images"
    sensor = "mono"

    def __init__(self, path: str | Path, recipe=None):
        root = Path(path)
        reader = recipe.reader if recipe is not None else None
        camera = recipe.camera if recipe is not None else None
        rate = float(reader.rate_hz) if reader is not None and reader.rate_hz else 30.0
        paths = list_images(root)
        if not paths:
            raise InputError(root, "no images (png/jpg/bmp/tif) in the folder")
        paths, t_all, kind = timestamps_from_names(paths, rate)
        check_increasing(t_all, root, "timestamps from file names")
        sel = select_indices(len(paths), reader)
        if len(sel) == 0:
            raise InputError(root, "no frames selected (check reader.start/stop/stride)")
        self._files = [paths[i] for i in sel]
        self._source_index = sel
        first = read_image(self._files[0], "grey")
        h, w = first.shape
        intr = camera_intrinsics(None, camera, w, h, root, "image folder")
        self._undistorter = None
        if intr.has_distortion and (reader.undistort if reader is not None else True):
            self._undistorter = Undistorter(intr)
            intr = intr.undistorted()
        import cv2

        probe = cv2.imread(str(self._files[0]), cv2.IMREAD_UNCHANGED)
        self._is_color = probe is not None and probe.ndim == 3
        super().__init__(root, intr, t_all[sel], ("color",) if self._is_color else ("grey",))
        self.extra = {"timestamps_from": kind}

    def _load(self, index: int) -> Frame:
        p = self._files[index]
        k = self.intrinsics
        if self._is_color:
            img = read_image(p, "color")
            shape = img.shape[:2]
            frame = Frame(index, float(self.timestamps[index]), k, color_u8=img)
        else:
            img = read_image(p, "grey")
            shape = img.shape
            frame = Frame(index, float(self.timestamps[index]), k, grey_u8=img)
        if shape != (k.height, k.width):
            raise InputError(p, f"image is {shape[1]}x{shape[0]}, the first image is {k.width}x{k.height}")
        if self._undistorter is not None:
            frame = Frame(index, frame.timestamp, k, color_u8=None if frame.color_u8 is None else self._undistorter.image(frame.color_u8),
                          grey_u8=None if frame.color_u8 is not None else self._undistorter.image(frame.grey_u8))
        frame.meta = {"source_index": int(self._source_index[index]), "file": p.name}
        return frame


class VideoSequence(Sequence):
    format = "video"
    sensor = "mono"
    random_access = False

    def __init__(self, path: str | Path, recipe=None):
        import cv2

        p = Path(path)
        if not p.is_file():
            raise InputError(p, "video file not found")
        reader = recipe.reader if recipe is not None else None
        camera = recipe.camera if recipe is not None else None
        cap = cv2.VideoCapture(str(p))
        if not cap.isOpened():
            raise InputError(p, "OpenCV cannot open this video (corrupt file or unsupported codec)")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        ok, first = cap.read()
        cap.release()
        if not ok or first is None:
            raise InputError(p, "no decodable frame in the video")
        h, w = first.shape[:2]
        if n <= 0:
            raise InputError(p, "video reports no frame count (stream without index); re-mux it, e.g. ffmpeg -i IN -c copy OUT.mp4")
        rate = float(reader.rate_hz) if reader is not None and reader.rate_hz else (fps if fps > 0 else 30.0)
        self._rate = rate
        sel = select_indices(n, reader)
        if len(sel) == 0:
            raise InputError(p, "no frames selected (check reader.start/stop/stride)")
        self._sel = sel
        intr = camera_intrinsics(None, camera, w, h, p, "video")
        self._undistorter = None
        if intr.has_distortion and (reader.undistort if reader is not None else True):
            self._undistorter = Undistorter(intr)
            intr = intr.undistorted()
        super().__init__(p, intr, sel / rate, ("color",))
        self.extra = {"container_fps": fps, "container_frames": n}

    def _load(self, index: int) -> Frame:  # pragma: no cover - streaming only
        raise TypeError("video sequences stream only; iterate instead of indexing")

    def __iter__(self):
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(self.path, "OpenCV cannot open this video")
        try:
            want = {int(s): i for i, s in enumerate(self._sel)}
            last = int(self._sel[-1])
            src = int(self._sel[0])
            if src > 0:
                cap.set(cv2.CAP_PROP_POS_FRAMES, src)
                pos = int(cap.get(cv2.CAP_PROP_POS_FRAMES))
                if pos != src:  # inexact seek: decode from the start
                    cap.release()
                    cap = cv2.VideoCapture(str(self.path))
                    src = 0
            k = self.intrinsics
            n_out = 0
            while src <= last:
                ok = cap.grab()
                if not ok:
                    break
                if src in want:
                    ok, bgr = cap.retrieve()
                    if not ok or bgr is None:
                        raise InputError(self.path, f"frame {src}: cannot decode")
                    if bgr.shape[:2] != (k.height, k.width):
                        raise InputError(self.path, f"frame {src} is {bgr.shape[1]}x{bgr.shape[0]}, expected {k.width}x{k.height}")
                    i = want[src]
                    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                    if self._undistorter is not None:
                        rgb = self._undistorter.image(rgb)
                    yield Frame(i, float(self.timestamps[i]), k, color_u8=rgb,
                                meta={"source_index": src})
                    n_out += 1
                src += 1
            if n_out < len(self):
                log.warning("%s: container said %d frames, decoded only %d of the %d selected", self.path,
                            self.extra["container_frames"], n_out, len(self))
        finally:
            cap.release()
