"""A folder of frames written by one stage and read by the next (e.g. the enhanced frames).

Layout of ``DIR`` (store version 2)::

    DIR/store.json       {"format": "lowlight_mapper.framestore", "version": 2, "width", "height",
                          "color": "stored" | "derived" | "none", ...}
    DIR/index.csv        index,timestamp: one row per stored frame (frame index of the recording);
                         row k of the index is row k of the arrays below
    DIR/grey.u8          (N, H, W) uint8, raw, C order: the grey frames, lossless (tracking input)
    DIR/color.u8         (N, H, W, 3) uint8 RGB, raw (only with ``color: stored``)

Why raw arrays and not one PNG/JPEG per frame (store version 1): encoding a 640x480 grey PNG
(level 1) costs ~7 ms of CPU and decoding it ~3.5 ms, a JPEG (quality 95) 1.5 + 2 ms, per frame
and per stage that reads it; appending raw bytes and reading them back with positional reads costs
~0.1 ms (not through a memory map: its pages would count in the reader's resident memory). The
price is disk: 0.3 MB per 640x480 grey frame instead of ~0.2 MB as PNG.

``color: derived`` (what the enhance stage writes for colour recordings): no colour is stored. The
enhancers map grey to grey and colour gets the grey gain ``(E + 2) / (G + 2)`` (E, G: enhanced and
raw grey, 0..255; i.e. ``(e + eps) / (g + eps)`` with eps = 2/255) applied to its RGB channels
(:func:`derived_color`), so the enhanced colour of a frame is a pure function of the recording's
colour and the stored grey. It is computed on read, only for the frames a stage needs (fusion
colours the frames it integrates): :meth:`FrameStore.color` takes the recording's colour of the
frame, or reads it from ``source`` (a :class:`~lowlight_mapper.io.base.Sequence` with random access).

Version-1 folders (``NNNNNN.grey.png`` + ``NNNNNN.color.jpg``) are still read.

Frames are written one at a time (streaming): data is appended before the index row that names
it, so an interrupted writer never leaves an index row without its data.

:class:`LiveFrameStore` reads a store while another thread of the same process writes it (the
pipeline runs the enhance and track stages concurrently): the writer (``FrameStore(..., live=L)``)
announces every frame after its bytes are flushed, the reader waits for the frame it asks for and
reads it from the file the writer appends to (an open descriptor: the writer's folder may be
renamed into place meanwhile). A writer that fails makes every waiting read raise.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np

from ..errors import InputError

FORMAT = "lowlight_mapper.framestore"
VERSION = 2
COLOR_MODES = ("stored", "derived", "none")


def derived_color(raw_color_u8: np.ndarray, raw_grey_u8: np.ndarray, enhanced_grey_u8: np.ndarray,
                  compiled: bool = True) -> np.ndarray:
    """Enhanced colour from the recording's colour: RGB x ``(E + 2) / (G + 2)``, rounded, saturated.

    Args:
        raw_color_u8: ``(H, W, 3)`` uint8 RGB of the recording. raw_grey_u8: ``(H, W)`` uint8 its grey
        (BT.601). enhanced_grey_u8: ``(H, W)`` uint8 the enhanced grey.
        compiled: one pass of the numba kernel (:func:`.kernels.derived_color`, the same bytes, ~2x
            less CPU); False (or without numba): OpenCV's divide + multiply.
    """
    if compiled:
        try:
            from .kernels import derived_color as kernel
        except ImportError:  # numba is a dependency; OpenCV still works without it
            pass
        else:
            return kernel(np.ascontiguousarray(raw_color_u8), np.ascontiguousarray(raw_grey_u8),
                          np.ascontiguousarray(enhanced_grey_u8))
    import cv2

    e = enhanced_grey_u8.astype(np.float32)
    e += 2.0
    g = raw_grey_u8.astype(np.float32)
    g += 2.0
    gain = cv2.divide(e, g)
    return cv2.multiply(raw_color_u8, cv2.merge((gain, gain, gain)), dtype=cv2.CV_8U)


class FrameStore:
    """Write or read a folder of grey (+ colour) frames keyed by recording frame index.

    Args:
        root: the folder.
        color: writing only: ``"stored"`` (colour passed to :meth:`write` is stored), ``"derived"``
            (none is stored; :meth:`color` derives it from the recording, see the module doc) or
            ``"none"``. Default: ``"stored"`` when the first written frame has colour, else ``"none"``.
        source: reading only: the recording (a random-access Sequence) that ``derived`` colour is
            computed from when :meth:`color` is not handed the frame's raw colour.
    """

    def __init__(self, root: str | Path, color: str | None = None, source=None, live: "LiveFrameStore | None" = None):
        if color is not None and color not in COLOR_MODES:
            raise ValueError(f"color must be one of {COLOR_MODES}, got {color!r}")
        self.root = Path(root)
        self.source = source
        self.live = live  # writing only: announce every written frame to this reader (another thread)
        self._row0 = 0
        self._color_mode_w = color
        self._index: dict[int, float] | None = None
        self._rows: dict[int, int] | None = None
        self._meta: dict | None = None
        self._fds: dict[str, tuple[int, int]] = {}  # file name -> (read descriptor, rows it was checked for)
        self._fh = None
        self._grey_fh = None
        self._color_fh = None
        self._shape: tuple[int, int] | None = None
        self._nrows = 0
        self._n_written = 0

    # ---- writing -----------------------------------------------------------------------------
    def _open_for_writing(self, grey_u8: np.ndarray, color_u8: np.ndarray | None) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        h, w = grey_u8.shape
        self._shape = (h, w)
        if (self.root / "index.csv").exists():  # append to an existing store (rows written later win)
            m = self.meta
            if m["version"] != VERSION or (int(m["height"]), int(m["width"])) != (h, w) or (
                    self._color_mode_w is not None and self._color_mode_w != m["color"]):
                raise InputError(self.root, f"cannot append {w}x{h} frames to this frame store ({m})")
            rows = sum(1 for _ in open(self.root / "index.csv")) - 1
            self._row0 = rows
            for name, ch in (("grey.u8", 1), ("color.u8", 3)):
                if name == "grey.u8" or m["color"] == "stored":
                    fh = open(self.root / name, "ab")
                    fh.truncate(rows * h * w * ch)  # data of an interrupted write that has no index row
                    setattr(self, "_grey_fh" if ch == 1 else "_color_fh", fh)
            self._fh = open(self.root / "index.csv", "a")
            if self.live is not None:
                self.live.attach(self.root / "grey.u8", (h, w))
            return
        mode = self._color_mode_w or ("stored" if color_u8 is not None else "none")
        meta = {"format": FORMAT, "version": VERSION, "width": int(w), "height": int(h), "color": mode,
                "grey": "grey.u8", **({"color_file": "color.u8"} if mode == "stored" else {})}
        if mode == "derived":
            meta["color_from"] = "recording colour x (enhanced grey + 2) / (raw grey + 2)"
        (self.root / "store.json").write_text(json.dumps(meta, indent=2) + "\n")
        self._grey_fh = open(self.root / "grey.u8", "wb")
        if mode == "stored":
            self._color_fh = open(self.root / "color.u8", "wb")
        self._fh = open(self.root / "index.csv", "w")
        self._fh.write("index,timestamp\n")
        self._meta = meta
        if self.live is not None:
            self.live.attach(self.root / "grey.u8", (h, w))

    def write(self, index: int, timestamp: float, grey_u8: np.ndarray, color_u8: np.ndarray | None = None) -> None:
        """Append one frame: ``grey_u8`` (H, W) uint8; ``color_u8`` (H, W, 3) RGB uint8 (stored mode)."""
        if grey_u8.ndim != 2 or grey_u8.dtype != np.uint8:
            raise ValueError(f"grey frames must be (H, W) uint8, got {grey_u8.shape} {grey_u8.dtype}")
        if self._grey_fh is None:
            self._open_for_writing(grey_u8, color_u8)
        if grey_u8.shape != self._shape:
            raise ValueError(f"frame {index}: {grey_u8.shape} differs from the store's {self._shape}")
        self._grey_fh.write(np.ascontiguousarray(grey_u8).data)
        if self._color_fh is not None:
            if color_u8 is None:
                c = np.repeat(grey_u8[:, :, None], 3, axis=2)
            else:
                c = color_u8
                if c.shape != self._shape + (3,) or c.dtype != np.uint8:
                    raise ValueError(f"frame {index}: colour {c.shape} {c.dtype}, expected {self._shape + (3,)} uint8")
            self._color_fh.write(np.ascontiguousarray(c).data)
        self._fh.write(f"{int(index)},{timestamp:.9f}\n")
        self._n_written += 1
        self._index = self._rows = None
        if self.live is not None:
            self._grey_fh.flush()  # the reader reads the bytes from the file
            self.live.publish(int(index), float(timestamp), self._row0 + self._n_written - 1)

    def close(self) -> None:
        for name in ("_grey_fh", "_color_fh", "_fh"):
            fh = getattr(self, name)
            if fh is not None:
                fh.close()
                setattr(self, name, None)
        for fd, _ in self._fds.values():
            os.close(fd)
        self._fds = {}

    def __enter__(self) -> "FrameStore":
        return self

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_fds"] = {}  # descriptors are this process's: a copy (another process, a pickle) opens its own
        return state

    def __del__(self):
        try:
            for fd, _ in getattr(self, "_fds", {}).values():  # read descriptors only (writers close explicitly)
                os.close(fd)
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- reading -----------------------------------------------------------------------------
    @property
    def meta(self) -> dict:
        """``store.json`` (version 1 folders: ``{"version": 1, "color": "stored"}``)."""
        if self._meta is None:
            f = self.root / "store.json"
            if f.is_file():
                try:
                    m = json.loads(f.read_text())
                except ValueError:
                    raise InputError(f, "unreadable store.json") from None
                if m.get("format") != FORMAT or int(m.get("version", 0)) > VERSION:
                    raise InputError(f, f"not a frame store this version reads ({m.get('format')} v{m.get('version')})")
                self._meta = m
            else:
                self._meta = {"version": 1, "color": "stored"}
        return self._meta

    @property
    def color_mode(self) -> str:
        return str(self.meta.get("color", "stored"))

    @property
    def index(self) -> dict[int, float]:
        """frame index -> timestamp of every stored frame."""
        if self._index is None:
            f = self.root / "index.csv"
            if not f.is_file():
                raise InputError(self.root, "not a frame store (no index.csv)")
            if self._fh is not None:
                self._fh.flush()
            a = np.loadtxt(f, delimiter=",", skiprows=1, ndmin=2)
            self._index = {int(i): float(t) for i, t in a} if len(a) else {}
            self._rows = {int(i): k for k, (i, _t) in enumerate(a)} if len(a) else {}
            self._nrows = len(a)
        return self._index

    def __len__(self) -> int:
        return len(self.index)

    def __contains__(self, index: int) -> bool:
        return index in self.index

    def _read_row(self, name: str, channels: int, row: int) -> np.ndarray:
        """Row ``row`` of ``name`` as a new array, read with ``pread`` from a descriptor kept open.

        Not a memory map: the pages of a mapped file count in the process's resident memory as they are
        touched, so a stage reading every frame of a long recording once grew by the whole file (3000
        frames: +0.9 GiB of RSS in the track stage); a positional read leaves them in the page cache only.
        """
        self.index
        n = self._nrows
        got = self._fds.get(name)
        m = self.meta
        h, w = int(m["height"]), int(m["width"])
        frame_bytes = h * w * channels
        if got is None or got[1] != n:  # first read, or rows appended since: check the size again
            p = self.root / name
            if self._grey_fh is not None:
                self._grey_fh.flush()
                if self._color_fh is not None:
                    self._color_fh.flush()
            if not p.is_file() or p.stat().st_size < n * frame_bytes:
                raise InputError(p, f"missing or truncated: {n} frames of {w}x{h}x{channels} expected")
            got = self._fds[name] = (os.open(p, os.O_RDONLY) if got is None else got[0], n)
        buf = bytearray(frame_bytes)
        done = os.preadv(got[0], [buf], row * frame_bytes)
        if done != frame_bytes:
            raise InputError(self.root / name, f"row {row}: {done} of {frame_bytes} bytes in the file")
        shape = (h, w) if channels == 1 else (h, w, channels)
        return np.frombuffer(buf, np.uint8).reshape(shape)

    def _row(self, index: int, where: Path) -> int:
        self.index
        row = self._rows.get(int(index))
        if row is None:
            raise InputError(where, f"frame {index} is not in the frame store")
        return row

    def grey(self, index: int) -> np.ndarray:
        """The stored grey frame ``(H, W) uint8`` (a copy)."""
        if self.meta["version"] == 1:
            return self._read_v1_grey(index)
        return self._read_row("grey.u8", 1, self._row(index, self.root / "grey.u8"))

    def color(self, index: int, raw_color_u8: np.ndarray | None = None,
              raw_grey_u8: np.ndarray | None = None) -> np.ndarray | None:
        """Enhanced colour ``(H, W, 3)`` RGB uint8 of frame ``index``, or None when the store has none.

        ``color: derived`` stores: computed from ``raw_color_u8`` (the recording's colour of this
        frame) or, when not given, from ``source[index]``; None when neither is at hand.
        ``raw_grey_u8``: the recording's grey of the frame when the caller has it (saves a conversion).
        """
        mode = self.color_mode
        if self.meta["version"] == 1:
            return self._read_v1_color(index)
        if mode == "stored":
            return self._read_row("color.u8", 3, self._row(index, self.root / "color.u8"))
        if mode == "derived":
            if raw_color_u8 is None and self.source is not None and getattr(self.source, "random_access", False):
                raw_color_u8 = self.source[int(index)].color_u8
            if raw_color_u8 is None or raw_color_u8.ndim != 3:
                return None
            import cv2

            enh = self.grey(index)
            if raw_color_u8.shape[:2] != enh.shape:
                raise InputError(self.root, f"frame {index}: recording colour {raw_color_u8.shape[:2]} differs "
                                            f"from the stored grey {enh.shape}")
            if raw_grey_u8 is None or raw_grey_u8.shape != enh.shape:
                raw_grey_u8 = cv2.cvtColor(raw_color_u8, cv2.COLOR_RGB2GRAY)
            return derived_color(raw_color_u8, raw_grey_u8, enh)
        return None

    # ---- version 1 (one PNG / JPEG per frame) -------------------------------------------------
    def _read_v1_grey(self, index: int) -> np.ndarray:
        import cv2

        p = self.root / f"{index:06d}.grey.png"
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(p, "missing or unreadable frame")
        return img

    def _read_v1_color(self, index: int) -> np.ndarray | None:
        import cv2

        p = self.root / f"{index:06d}.color.jpg"
        if not p.is_file():
            return None
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(p, "unreadable frame")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class LiveFrameStore:
    """The grey frames of a :class:`FrameStore` that another thread of this process is writing.

    The reader side has what the track stage uses of a FrameStore: ``root``, ``index in store``,
    :meth:`grey`; each call waits until the writer has written that frame, has moved past it
    (frames are written in ascending index order) or has finished. The writer side is driven by
    ``FrameStore(..., live=store)`` (:meth:`attach`, :meth:`publish`) and by whoever runs the writer
    (:meth:`finish` once it returned, :meth:`fail` when it raised). :meth:`cancel` (the reader gave
    up) makes the writer's next frame raise, so that it stops too.

    Memory: nothing but the index is kept; frames are read from the file (an open descriptor, so
    the writer's folder may be renamed into place while the reader is still on it).

    Args:
        root: the folder being written (error messages name it).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._cond = threading.Condition()
        self._rows: dict[int, int] = {}
        self._ts: dict[int, float] = {}
        self._last = -1  # highest index written so far
        self._done = False
        self._error: BaseException | None = None
        self._cancelled: str | None = None
        self._fd: int | None = None
        self._shape: tuple[int, int] | None = None
        self.waits = 0  # reads that had to wait for the writer (how often the reader caught up)
        self.wait_s = 0.0

    # ---- writer side ---------------------------------------------------------------------------
    def attach(self, grey_path: str | Path, shape: tuple[int, int]) -> None:
        """The file the grey frames go to (opened now, before the folder can be renamed)."""
        with self._cond:
            if self._fd is None:
                self._fd = os.open(grey_path, os.O_RDONLY)
                self._shape = (int(shape[0]), int(shape[1]))

    def publish(self, index: int, timestamp: float, row: int) -> None:
        """Frame ``index`` is in the file at ``row`` (its bytes flushed)."""
        from ..errors import StageError

        with self._cond:
            if self._cancelled is not None:
                raise StageError(f"stopped: {self._cancelled}")
            self._rows[index] = row
            self._ts[index] = timestamp
            self._last = max(self._last, index)
            self._cond.notify_all()

    def finish(self) -> None:
        """The writer returned: every frame it will write is there."""
        with self._cond:
            self._done = True
            self._cond.notify_all()

    def fail(self, exc: BaseException) -> None:
        """The writer raised ``exc``: waiting and later reads raise a StageError naming it."""
        with self._cond:
            self._error = exc
            self._done = True
            self._cond.notify_all()

    # ---- reader side ---------------------------------------------------------------------------
    def cancel(self, reason: str) -> None:
        """The reader stops: the writer's next :meth:`publish` raises StageError(``reason``)."""
        with self._cond:
            self._cancelled = reason
            self._cond.notify_all()

    @property
    def cancelled(self) -> bool:
        return self._cancelled is not None

    def _wait(self, ready) -> None:
        import time

        from ..errors import StageError

        with self._cond:
            if not ready() and not self._done:
                self.waits += 1
                t0 = time.perf_counter()
                while not ready() and not self._done:
                    self._cond.wait(timeout=1.0)
                self.wait_s += time.perf_counter() - t0
            if self._error is not None:
                e = self._error
                raise StageError(f"{self.root}: the stage writing these frames failed "
                                 f"({type(e).__name__}: {e})") from e

    def __contains__(self, index: int) -> bool:
        index = int(index)
        self._wait(lambda: index in self._rows or self._last > index)
        return index in self._rows

    @property
    def index(self) -> dict[int, float]:
        """frame index -> timestamp of every frame (waits until the writer finished)."""
        self._wait(lambda: False)
        return dict(self._ts)

    def __len__(self) -> int:
        """Frames in the store (waits until the writer finished)."""
        return len(self.index)

    def __bool__(self) -> bool:
        return True  # never waits (``len`` would)

    def grey(self, index: int) -> np.ndarray:
        """The grey frame ``(H, W) uint8`` (waits for it); InputError when the writer skipped it."""
        if index not in self:
            raise InputError(self.root, f"frame {index} is not in the frame store")
        h, w = self._shape
        buf = bytearray(h * w)
        got = os.preadv(self._fd, [buf], self._rows[int(index)] * h * w)
        if got != h * w:
            raise InputError(self.root, f"frame {index}: {got} of {h * w} bytes in the file")
        return np.frombuffer(buf, np.uint8).reshape(h, w)

    def color(self, index: int, raw_color_u8=None, raw_grey_u8=None):
        raise NotImplementedError("a live frame store serves grey frames only (read colour once it is complete)")

    def close(self) -> None:
        with self._cond:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def disk_bytes(root: str | Path) -> int:
    """Bytes the store's files take on disk."""
    return sum(os.path.getsize(p) for p in Path(root).iterdir() if p.is_file())
