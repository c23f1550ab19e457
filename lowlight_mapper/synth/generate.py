"""Generate a synthetic dark-site recording with its ground truth (``lowlight-mapper synth``)."""

from __future__ import annotations

import json
import logging
import os
import time
from collections import deque
from dataclasses import asdict, replace
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import ConfigError, InputError
from ..geometry import Trajectory
from .path import PathConfig, robot_poses
from .render import CameraModel, DepthNoise, Renderer, d435_intrinsics, default_lightmap_cache
from .site import SiteConfig, make_site

log = logging.getLogger(__name__)


def render_frames(renderer: Renderer, timestamps: np.ndarray, poses: np.ndarray, workers: int = 2,
                  start: int = 0) -> Iterator:
    """Yield :class:`~lowlight_mapper.io.base.Frame` objects in order, rendering ``workers`` frames at once.

    Each frame draws its noise from ``default_rng([seed, 11, index])``, so the output does not
    depend on the number of workers.
    """
    from ..io.base import Frame

    K = renderer.K
    seed = renderer.site.config.seed

    def one(i: int):
        out = renderer.render(poses[i], float(timestamps[i]), np.random.default_rng([seed, 11, i]), index=i)
        return Frame(start + i, float(timestamps[i]), K, color_u8=out["color_u8"], depth_m=out["depth_m"],
                     world_from_cam_gt=poses[i].copy())

    n = len(timestamps)
    if workers <= 1:
        for i in range(n):
            yield one(i)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as ex:
        pending: deque = deque()
        nxt = 0
        while nxt < n and len(pending) < 2 * workers:
            pending.append(ex.submit(one, nxt))
            nxt += 1
        while pending:
            fr = pending.popleft().result()
            if nxt < n:
                pending.append(ex.submit(one, nxt))
                nxt += 1
            yield fr


def generate(out_path: str | Path, frames: int = 300, seed: int = 0, fmt: str = "bag", width: int = 640,
             height: int = 480, moved_wall_offset_m: float = 0.0, site: SiteConfig | None = None,
             path: PathConfig | None = None, camera: CameraModel | None = None, depth_noise: DepthNoise | None = None,
             overwrite: bool = False, workers: int | None = None, shadow_size: int = 512,
             lightmap_cache: bool = True) -> Path:
    """Render a recording of the synthetic site and write it with its ground truth.

    Writes ``out_path`` (``.bag`` for ``fmt="bag"``, a folder for ``tum``) via
    :func:`~lowlight_mapper.io.write.write_sequence`, with the ground-truth trajectory and mesh
    beside it (``NAME.groundtruth.tum`` / ``NAME.gt_mesh.ply``, or ``groundtruth.txt`` /
    ``gt_mesh.ply`` in a folder) and the generator's settings in ``NAME.synth.json`` (folder:
    ``synth.json``).

    Args:
        out_path: the recording to write (must not exist unless ``overwrite``).
        frames: number of frames at 30 Hz.
        seed: site layout, textures, path sway and noise.
        fmt: ``bag`` or ``tum`` (``7scenes`` also works).
        width, height: image size; intrinsics scale from the D435's 615 px at 640x480.
        moved_wall_offset_m: the "second visit": one east-bay wall moved along +y.
        site, path, camera, depth_noise: full parameter sets (defaults otherwise).
        workers: frames rendered at once (default: CPU threads, at most 4).
        shadow_size: light-map resolution: texels of 20.48 m / shadow_size (512: 4 cm) for the baked
            lamp light and shadows (0 = no shadows, lamps unshadowed at 128: 16 cm texels).
        lightmap_cache: keep the baked light maps in :func:`~.render.default_lightmap_cache` (a
            second recording of the same site skips the bake; ``LOWLIGHT_MAPPER_CACHE=off`` or
            False disables it).

    Returns:
        The path written.
    """
    from ..io.write import WRITE_FORMATS, write_sequence

    out = Path(out_path)
    if fmt not in WRITE_FORMATS:
        raise ConfigError(f"synth: format must be one of {', '.join(WRITE_FORMATS)}, got {fmt!r}")
    if frames < 1:
        raise ConfigError(f"synth: frames must be >= 1, got {frames}")
    if not (32 <= width <= 4096 and 32 <= height <= 4096):
        raise ConfigError(f"synth: image size {width}x{height} out of range (32-4096)")
    if out.exists() and not overwrite:
        raise InputError(out, "output exists (use --overwrite to replace it)")
    site_cfg = site or SiteConfig()
    try:
        s = make_site(seed, moved_wall_offset_m, config=site_cfg)
    except ValueError as e:
        raise ConfigError(f"synth: {e}") from None
    pcfg = path or PathConfig()
    K = d435_intrinsics(width, height)
    t0 = time.perf_counter()
    renderer = Renderer(s, K, camera, depth_noise, shadows=shadow_size > 0, shadow_size=shadow_size or 128,
                        lightmap_cache=default_lightmap_cache() if lightmap_cache else None)
    ts, poses, speed = robot_poses(s.loop_xy, frames, pcfg, seed=seed)
    t_setup = time.perf_counter() - t0
    log.info("site seed %d: %d triangles, %d lamps; path %.1f m at %.2f m/s; setup %.1f s (%s renderer)", seed,
             len(s.triangles), len(s.lamps), speed * frames / pcfg.rate_hz, speed, t_setup, renderer.backend)
    if workers is None:
        workers = int(os.environ.get("LOWLIGHT_MAPPER_THREADS", 0)) or min(os.cpu_count() or 1, 4)
    out.parent.mkdir(parents=True, exist_ok=True)
    mesh_tmp = out.with_name(f".{out.name}.gt_mesh-{os.getpid()}.ply")
    try:
        s.write_mesh(mesh_tmp)
        gt = Trajectory(ts, poses)
        stream = render_frames(renderer, ts, poses, workers=workers)
        t1 = time.perf_counter()
        written = write_sequence(stream, out, fmt, K, rate_hz=pcfg.rate_hz, depth_scale=0.001, groundtruth=gt,
                                 gt_mesh=mesh_tmp, n_frames=frames, overwrite=overwrite)
        dt = time.perf_counter() - t1
    finally:
        if mesh_tmp.exists():
            mesh_tmp.unlink()
    meta = {
        "generator": "lowlight_mapper.synth", "seed": seed, "frames": frames, "format": fmt,
        "intrinsics": K.to_dict(), "speed_mps": speed, "site": _plain(asdict(replace(site_cfg, seed=seed,
                                                                                       moved_wall_offset_m=moved_wall_offset_m))),
        "path": _plain(asdict(pcfg)), "camera": _plain(asdict(renderer.camera)), "depth_noise": _plain(asdict(renderer.depth_noise)),
        "lamps": [_plain(asdict(lp)) for lp in s.lamps], "moved_wall_box": s.moved_wall_box,
        "renderer": {"backend": renderer.backend, "workers": workers, "setup_s": round(t_setup, 2)},
        "seconds": round(dt, 2), "frames_per_s": round(frames / dt, 2) if dt > 0 else None,
    }
    side = (written / "synth.json") if written.is_dir() else written.with_name(written.stem + ".synth.json")
    tmp = side.with_name(side.name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    tmp.replace(side)
    log.info("rendered and wrote %d frames in %.1f s (%.1f frames/s)", frames, dt, frames / dt if dt else 0)
    return written


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x
