"""A folder of frames written by one stage and read by the next (e.g. enhanced frames).

Layout of ``DIR``::

    DIR/index.csv              index,timestamp (one row per stored frame, frame index of the recording)
    DIR/NNNNNN.grey.png        (H, W) uint8, lossless (tracking input)
    DIR/NNNNNN.color.jpg       (H, W, 3) RGB stored as JPEG quality 95 (mesh colour), optional

Frames are written one at a time (streaming); ``index.csv`` is appended as frames land, so a
reader never needs the whole recording in memory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


class FrameStore:
    """Write or read a folder of grey (+ optional colour) frames keyed by recording frame index."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._index: dict[int, float] | None = None
        self._fh = None

    # ---- writing -----------------------------------------------------------------------------
    def write(self, index: int, timestamp: float, grey_u8: np.ndarray, color_u8: np.ndarray | None = None) -> None:
        import cv2

        if self._fh is None:
            self.root.mkdir(parents=True, exist_ok=True)
            new = not (self.root / "index.csv").exists()
            self._fh = open(self.root / "index.csv", "a")
            if new:
                self._fh.write("index,timestamp\n")
        if not cv2.imwrite(str(self.root / f"{index:06d}.grey.png"), grey_u8, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"could not write {self.root / f'{index:06d}.grey.png'}")
        if color_u8 is not None:
            cv2.imwrite(str(self.root / f"{index:06d}.color.jpg"), cv2.cvtColor(color_u8, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
        self._fh.write(f"{index},{timestamp:.9f}\n")
        self._index = None

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> "FrameStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- reading -----------------------------------------------------------------------------
    @property
    def index(self) -> dict[int, float]:
        """frame index -> timestamp of every stored frame."""
        if self._index is None:
            f = self.root / "index.csv"
            if not f.is_file():
                raise InputError(self.root, "not a frame store (no index.csv)")
            a = np.loadtxt(f, delimiter=",", skiprows=1, ndmin=2)
            self._index = {int(i): float(t) for i, t in a} if len(a) else {}
        return self._index

    def __len__(self) -> int:
        return len(self.index)

    def __contains__(self, index: int) -> bool:
        return index in self.index

    def grey(self, index: int) -> np.ndarray:
        import cv2

        p = self.root / f"{index:06d}.grey.png"
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(p, "missing or unreadable frame")
        return img

    def color(self, index: int) -> np.ndarray | None:
        import cv2

        p = self.root / f"{index:06d}.color.jpg"
        if not p.is_file():
            return None
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(p, "unreadable frame")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
