"""The enhance stage: every frame of a recording through one enhancer into a :class:`FrameStore`.

Writes ``out_dir/frames/`` (enhanced grey PNG, enhanced colour JPEG for colour input) and
``out_dir/brightness.csv`` (``index,timestamp,raw_mean,enhanced_mean,ms``). Frames are streamed
in batches of ``cfg.batch_size``; the enhancer is reset at the start (temporal smoothing never
crosses recordings).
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
VERSION = 1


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


def enhance_stage(cfg: EnhanceConfig, seq, out_dir: str | Path) -> dict:
    """Enhance every frame of ``seq`` (a :class:`~lowlight_mapper.io.base.Sequence`).

    Returns a dict: ``method``, ``frames``, ``raw_mean``, ``enhanced_mean`` (mean grey, 0..255),
    ``ms_per_frame``, ``frames_per_s`` and the output file names.
    """
    from ..io.framestore import FrameStore
    from ..progress import progress
    from .api import get_enhancer

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    enh = get_enhancer(cfg)
    enh.reset()
    store = FrameStore(out_dir / "frames")
    rows = []
    t_start = time.perf_counter()
    n = len(seq)
    with store, open(out_dir / "brightness.csv.tmp", "w") as fh:
        fh.write("index,timestamp,raw_mean,enhanced_mean,ms\n")
        for f, g, c, ms in progress(enhance_frames(enh, iter(seq), cfg.batch_size), total=n,
                                    desc=f"enhance ({cfg.method})"):
            store.write(f.index, f.timestamp, g, c)
            raw, enh_mean = float(f.grey_u8.mean()), float(g.mean())
            fh.write(f"{f.index},{f.timestamp:.9f},{raw:.3f},{enh_mean:.3f},{ms:.3f}\n")
            rows.append((raw, enh_mean, ms))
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
        "files": ["frames/", "brightness.csv"],
    }
    log.info("enhanced %d frames with %s: mean grey %.1f -> %.1f, %.1f ms/frame", res["frames"], cfg.method,
             res["raw_mean"], res["enhanced_mean"], res["ms_per_frame"])
    return res
