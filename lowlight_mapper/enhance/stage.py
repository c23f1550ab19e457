"""The enhance stage: every frame of a recording through one enhancer into a :class:`FrameStore`.

Writes ``out_dir/frames/`` (a FrameStore, version 2: the enhanced grey frames as one raw uint8
array; for colour recordings ``color: derived``, i.e. the enhanced colour of a frame is computed
on read from the recording's colour and the stored grey, see :mod:`lowlight_mapper.io.framestore`)
and ``out_dir/brightness.csv`` (``index,timestamp,raw_mean,enhanced_mean,ms``).

Speed: the recording is decoded in a background thread (colour only: no depth), frames are
enhanced in batches of ``cfg.batch_size`` and only grey is computed and written. The enhancer is
reset at the start (temporal smoothing never crosses recordings).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .config import EnhanceConfig

log = logging.getLogger(__name__)

#: bump when the stage's output changes for the same config and input
VERSION = 3  # 2: FrameStore v2 (raw grey, derived colour), grey-only enhancement; 3: enhance.denoise auto default


def __getattr__(name: str):
    """``STAGE_VERSION`` (read by the pipeline's cache key): the code version plus a digest of the
    shipped weights, so that new shipped weights re-run the stage. Computed lazily (PEP 562)."""
    if name == "STAGE_VERSION":
        import hashlib

        p = Path(__file__).resolve().parent.parent / "weights" / "uvle_net.pt"  # no torch import here
        digest = hashlib.sha256(p.read_bytes()).hexdigest()[:12] if p.is_file() else "noweights"
        return f"{VERSION}-{digest}"
    raise AttributeError(name)


def _batches(frames: Iterable, size: int) -> Iterator[list]:
    buf = []
    for f in frames:
        buf.append(f)
        if len(buf) >= size:
            yield buf
            buf = []
    if buf:
        yield buf


def enhance_frames(enhancer, frames: Iterable, batch_size: int = 8) -> Iterator[tuple]:
    """Yield ``(frame, enhanced_grey_u8, enhanced_color_u8 | None, ms_per_frame)`` in order."""
    for batch in _batches(frames, max(1, batch_size)):
        greys = [f.grey_u8 for f in batch]
        colors = [f.color_u8 for f in batch]
        t0 = time.perf_counter()
        outs = enhancer.enhance_batch(greys, colors)
        ms = (time.perf_counter() - t0) * 1000.0 / len(batch)
        for f, (g, c) in zip(batch, outs):
            yield f, g, c, ms


def enhance_grey_frames(enhancer, frames: Iterable, batch_size: int = 8) -> Iterator[tuple]:
    """Yield ``(frame, enhanced_grey_u8, ms_per_frame)`` in order (no colour output)."""
    for batch in _batches(frames, max(1, batch_size)):
        t0 = time.perf_counter()
        outs = enhancer.enhance_grey_batch([f.grey_u8 for f in batch],
                                           [f.color_u8 for f in batch] if enhancer.uses_color else None)
        ms = (time.perf_counter() - t0) * 1000.0 / len(batch)
        for f, g in zip(batch, outs):
            yield f, g, ms


def enhance_stage(cfg: EnhanceConfig, seq, out_dir: str | Path, live=None) -> dict:
    """Enhance every frame of ``seq`` (a :class:`~lowlight_mapper.io.base.Sequence`).

    ``live``: a :class:`~lowlight_mapper.io.framestore.LiveFrameStore` told of every frame as it is
    written (the pipeline's track stage reads them concurrently); the caller finishes/fails it.

    Returns a dict: ``method``, ``frames``, ``raw_mean``, ``enhanced_mean`` (mean grey, 0..255),
    ``ms_per_frame`` (the enhancer alone), ``frames_per_s`` (the whole stage), ``store_mib`` and
    the output file names.
    """
    from ..io.framestore import FrameStore, disk_bytes
    from ..io.stream import prefetch, read_frames
    from ..progress import progress
    from .api import get_enhancer

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    n = len(seq)
    # the reader starts first: decoding overlaps loading the network (and torch)
    src = prefetch(read_frames(seq, color=True, depth=False), depth=2 * max(1, cfg.batch_size), name="enhance-read")
    enh = get_enhancer(cfg)
    enh.reset()
    store = None  # opened at the first frame: colour is derived when the frames have colour
    rows = []
    try:
        with open(out_dir / "brightness.csv.tmp", "w") as fh:
            fh.write("index,timestamp,raw_mean,enhanced_mean,ms\n")
            for f, g, ms in progress(enhance_grey_frames(enh, src, cfg.batch_size), total=n,
                                     desc=f"enhance ({cfg.method})"):
                if store is None:
                    store = FrameStore(out_dir / "frames", color="derived" if f.color_u8 is not None else "none",
                                       live=live)
                store.write(f.index, f.timestamp, g)
                raw, enh_mean = float(f.grey_u8.mean()), float(g.mean())
                fh.write(f"{f.index},{f.timestamp:.9f},{raw:.3f},{enh_mean:.3f},{ms:.3f}\n")
                rows.append((raw, enh_mean, ms))
    finally:
        if store is not None:
            store.close()
    (out_dir / "brightness.csv.tmp").replace(out_dir / "brightness.csv")
    wall = time.perf_counter() - t_start
    a = np.array(rows) if rows else np.zeros((0, 3))
    res = {
        "method": cfg.method,
        "frames": len(rows),
        "raw_mean": float(a[:, 0].mean()) if len(a) else float("nan"),
        "enhanced_mean": float(a[:, 1].mean()) if len(a) else float("nan"),
        "ms_per_frame": float(a[:, 2].mean()) if len(a) else float("nan"),
        "frames_per_s": float(len(rows) / wall) if wall > 0 and rows else float("nan"),
        "wall_s": round(wall, 3),
        "store_mib": round(disk_bytes(out_dir / "frames") / 2**20, 1) if rows else 0.0,
        "color": store.meta.get("color") if store is not None else None,
        "files": ["frames/", "brightness.csv"],
    }
    log.info("enhanced %d frames with %s: mean grey %.1f -> %.1f, %.1f ms/frame (enhancer), %.1f frames/s (stage)",
             res["frames"], cfg.method, res["raw_mean"], res["enhanced_mean"], res["ms_per_frame"],
             res["frames_per_s"])
    return res
