"""Enhance files on disk: one photo, a folder of photos, or a whole recording (``lowlight-mapper enhance``).

Outputs are written under a temporary name and renamed into place, so an interrupted run leaves
no half-written output; the input is only read.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from .config import EnhanceConfig

log = logging.getLogger(__name__)

PHOTO_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def _read_photo(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import cv2

    from ..io.common import JPEG_EXTS, check_jpeg_complete

    if Path(path).suffix.lower() in JPEG_EXTS:
        check_jpeg_complete(path)  # OpenCV fills a cut-short JPEG's missing rows with grey and says nothing
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "not a readable image")
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(1.0, float(img.max())))
    if img.ndim == 2:
        return img, None
    if img.shape[2] == 4:
        img = img[:, :, :3]
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), rgb


def _write_photo(path: Path, grey: np.ndarray, color: np.ndarray | None) -> None:
    import cv2

    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    img = grey if color is None else cv2.cvtColor(color, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(tmp), img):
        raise InputError(path, "could not write the image (unknown extension?)")
    tmp.replace(path)


def _check_out(src: Path, dst: Path, force: bool) -> None:
    s, d = src.resolve(), dst.resolve()
    if d == s or s in d.parents:
        raise InputError(dst, "output must not be the input or inside it")
    if dst.exists() and not force:
        raise InputError(dst, "exists already (use --force to replace it)")


def _is_photo_folder(path: Path) -> bool:
    if not path.is_dir():
        return False
    try:
        from ..io.open import detect_format

        fmt = detect_format(path)
    except Exception:  # noqa: BLE001 - not a recording the readers know
        fmt = None
    if fmt not in (None, "images"):
        return False
    return any(p.suffix.lower() in PHOTO_EXTS for p in path.iterdir() if p.is_file())


def enhance_path(cfg: EnhanceConfig, src: str | Path, dst: str | Path, recipe=None, fmt: str | None = None,
                 force: bool = False) -> dict:
    """Enhance ``src`` (photo, photo folder or recording) into ``dst``; returns a summary dict."""
    from ..progress import progress
    from .api import get_enhancer

    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    _check_out(src, dst, force)
    enh = get_enhancer(cfg)
    stats = {"raw": [], "enh": [], "ms": []}

    def one(grey, color):
        t0 = time.perf_counter()
        g, c = enh.enhance(grey, color)
        stats["ms"].append((time.perf_counter() - t0) * 1000)
        stats["raw"].append(float(grey.mean()))
        stats["enh"].append(float(g.mean()))
        return g, c

    if src.is_file() and src.suffix.lower() in PHOTO_EXTS:
        if dst.is_dir():
            dst = dst / src.name
        grey, color = _read_photo(src)
        g, c = one(grey, color)
        _write_photo(dst, g, c)
        kind = "photo"
    elif _is_photo_folder(src):
        tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        photos = sorted(p for p in src.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_EXTS)
        try:
            for p in progress(photos, total=len(photos), desc=f"enhance ({cfg.method})", unit="photo"):
                enh.reset()  # unrelated photos: no temporal smoothing across them
                grey, color = _read_photo(p)
                g, c = one(grey, color)
                _write_photo(tmp / p.name, g, c)
            if dst.exists():
                shutil.rmtree(dst) if dst.is_dir() else dst.unlink()
            tmp.replace(dst)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        kind = "photo folder"
    else:
        dst = _enhance_recording(cfg, enh, src, dst, recipe, fmt, stats, force)
        kind = "recording"
    n = len(stats["ms"])
    return {"kind": kind, "output": str(dst), "frames": n,
            "raw_mean": float(np.mean(stats["raw"])) if n else float("nan"),
            "enhanced_mean": float(np.mean(stats["enh"])) if n else float("nan"),
            "ms_per_frame": float(np.mean(stats["ms"])) if n else float("nan")}


def _enhance_recording(cfg, enh, src: Path, dst: Path, recipe, fmt, stats, force: bool = False) -> Path:
    from ..io.base import Frame
    from ..io.open import open_sequence
    from ..io.write import write_sequence
    from ..progress import progress
    from .stage import enhance_frames

    seq = open_sequence(src, recipe)
    fmt = fmt or seq.format
    enh.reset()

    def frames():
        for f, g, c, ms in enhance_frames(enh, iter(seq), cfg.batch_size):
            stats["raw"].append(float(f.grey_u8.mean()))
            stats["enh"].append(float(g.mean()))
            stats["ms"].append(ms)
            meta = dict(f.meta)
            meta["enhanced"] = cfg.method
            if c is not None:
                yield Frame(f.index, f.timestamp, f.intrinsics, color_u8=c, grey_u8=g, depth_m=f.depth_m,
                            world_from_cam_gt=f.world_from_cam_gt, meta=meta)
            else:
                yield Frame(f.index, f.timestamp, f.intrinsics, grey_u8=g, depth_m=f.depth_m,
                            world_from_cam_gt=f.world_from_cam_gt, meta=meta)

    # write_sequence is atomic itself (temporary name, renamed when complete)
    with seq:
        write_sequence(progress(frames(), total=len(seq), desc=f"enhance ({cfg.method})"), dst, fmt,
                       intrinsics=seq.intrinsics, rate_hz=seq.rate or 30.0, depth_scale=seq.depth_scale or 0.001,
                       groundtruth=seq.groundtruth, gt_mesh=seq.gt_mesh_path, n_frames=len(seq), overwrite=force)
    return dst
