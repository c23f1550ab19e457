"""Streaming helpers the stages share: read only the streams a stage needs, decode ahead in a thread.

* :func:`read_frames` yields the frames of a recording with only the streams asked for, through
  the reader's fast path where it has one (``BagSequence.iter_frames``: no pyrealsense2 playback,
  no colour decode for depth-only consumers, depth kept as uint16 for TSDF integration), else the
  ordinary iteration (every stream decoded).
* :func:`prefetch` runs an iterator in a background thread a few items ahead, so that decoding
  (numpy, OpenCV and file reads release the GIL) overlaps the consumer's work on the other core.
"""

from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator

import numpy as np


def read_frames(seq, indices: Iterable[int] | None = None, color: bool = True, depth: bool = True,
                depth_as_u16: bool = False) -> Iterator:
    """Frames of ``seq`` (all, or ``indices`` in ascending order) with the streams asked for.

    ``color=False`` and ``depth_as_u16`` are hints: readers without a fast path decode everything
    and give ``depth_m``; consumers must accept both (see :func:`depth_of`).
    """
    fast = getattr(seq, "iter_frames", None)
    if fast is not None:
        yield from fast(indices, color=color, depth=depth, depth_as_u16=depth_as_u16)
        return
    if indices is None:
        yield from seq
        return
    idx = sorted({int(i) for i in indices})
    if not idx:
        return
    if getattr(seq, "random_access", True):
        for i in idx:
            yield seq[i]
        return
    wanted = set(idx)
    for f in seq:
        if f.index > idx[-1]:
            break
        if f.index in wanted:
            yield f


def depth_of(frame) -> tuple[np.ndarray | None, float]:
    """``(depth, metres per unit)`` of a frame: the raw uint16 when the reader kept it, else ``depth_m``."""
    d16 = frame.meta.get("depth_u16") if frame.meta else None
    if d16 is not None:
        return d16, float(frame.meta["depth_scale"])
    return frame.depth_m, 1.0


_DONE = object()


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


def prefetch(items: Iterable, depth: int = 4, name: str = "prefetch") -> Iterator:
    """Iterate ``items`` in a background thread, up to ``depth`` items ahead of the consumer.

    The thread starts at once (work overlaps whatever the caller does before iterating). An
    exception in the producer is raised in the consumer; closing the returned generator early
    (``break``) or dropping it unstarted stops the producer.
    """
    import weakref

    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def worker():
        try:
            for item in items:
                if not put(item):
                    return
            put(_DONE)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            put(_Failure(e))

    t = threading.Thread(target=worker, name=name, daemon=True)
    t.start()

    def consume():
        try:
            while True:
                item = q.get()
                if item is _DONE:
                    return
                if isinstance(item, _Failure):
                    raise item.exc
                yield item
        finally:
            stop.set()
            t.join(timeout=10)

    gen = consume()
    weakref.finalize(gen, stop.set)  # an unstarted generator never runs its finally
    return gen
