"""``lowlight-mapper bench synth``: speed of the synthetic site generator, what its frames look like
to a KLT front end (brightness, corners, track survival), its depth errors, and the darken model on
the real 7-Scenes kitchen.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from .common import Table

log = logging.getLogger(__name__)


def _klt_stats(greys: list[np.ndarray]) -> tuple[list[int], list[float]]:
    """Shi-Tomasi corners per frame and the fraction surviving a forward-backward KLT check to the next frame."""
    import cv2

    corners, survive = [], []
    for a, b in zip(greys[:-1], greys[1:]):
        pts = cv2.goodFeaturesToTrack(a, maxCorners=500, qualityLevel=0.01, minDistance=7, blockSize=7)
        n = 0 if pts is None else len(pts)
        corners.append(n)
        if n == 0:
            survive.append(0.0)
            continue
        lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, **lk)
        p0, st0, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, **lk)
        ok = (st1.ravel() == 1) & (st0.ravel() == 1) & (np.linalg.norm((p0 - pts).reshape(-1, 2), axis=1) < 1.0)
        survive.append(float(ok.mean()))
    return corners, survive


def _auto_exposed(linear: np.ndarray) -> np.ndarray:
    """Noise-free reference: the linear image scaled to mean grey ~110 and sRGB-encoded."""
    from ..synth.darken import encode

    m = float(linear.mean())
    g = 0.16 / m if m > 0 else 1.0
    img = encode(linear * g)
    return img.mean(axis=2).astype(np.uint8)


def run(args) -> list[Table]:
    from ..synth.generate import render_frames
    from ..synth.path import robot_poses
    from ..synth.render import Renderer, d435_intrinsics
    from ..synth.site import make_site

    quick = bool(getattr(args, "quick", False))
    tables: list[Table] = []
    load = os.getloadavg()[0]
    n_speed = 12 if quick else 60
    seeds = [0] if quick else [0, 1, 2]

    # ---- speed -------------------------------------------------------------------------------
    t0 = time.perf_counter()
    site = make_site(0)
    t_site = time.perf_counter() - t0
    t0 = time.perf_counter()
    r = Renderer(site, d435_intrinsics(640, 480))
    t_setup = time.perf_counter() - t0
    ts, T, speed = robot_poses(site.loop_xy, 300, seed=0)
    idx = np.linspace(0, 299, n_speed).astype(int)
    r.render(T[0], ts[0])  # warm up
    parts = {"ray cast (Open3D RaycastingScene)": 0.0, "texture + baked lamps/shadows": 0.0,
             "optics + sensor noise + response": 0.0, "depth errors (D435 model)": 0.0}
    import cv2

    cam = r.camera
    for i in idx:
        a = time.perf_counter()
        r.cast(T[i])
        b = time.perf_counter()
        rad, z, hit, cosi = r.radiance(T[i], ts[i])
        c = time.perf_counter()
        sig = (rad * (np.float32(cam.exposure) * r._falloff[:, None])).reshape(480, 640, 3)
        sig = cv2.GaussianBlur(sig, (0, 0), cam.blur_sigma_px)
        r._expose(sig, np.random.default_rng(int(i)))
        d = time.perf_counter()
        r.noisy_depth(z.reshape(480, 640), cosi.reshape(480, 640), np.random.default_rng(0))
        e = time.perf_counter()
        parts["ray cast (Open3D RaycastingScene)"] += b - a
        parts["texture + baked lamps/shadows"] += max((c - b) - (b - a), 0.0)
        parts["optics + sensor noise + response"] += d - c
        parts["depth errors (D435 model)"] += e - d
    cpu0 = time.process_time()
    for i in idx:
        r.render(T[i], ts[i], index=int(i))
    cpu_ms = 1000 * (time.process_time() - cpu0) / len(idx)
    tab = Table("synth: generation speed, 640x480 (ms per frame)", ["step", "ms/frame"],
                notes=[f"Load average {load:.1f} on {os.cpu_count()} cores while measuring (the machine is shared): "
                       "figures are upper bounds of an idle machine's.",
                       f"site {t_site:.2f} s, renderer setup (textures, light-map bake with shadow rays) "
                       f"{t_setup:.2f} s, "
                       f"{len(site.triangles)} triangles, {len(site.lamps)} lamps, {r._lm_n} light-map texels of "
                       f"{100 * r.lightmap_texel_m:.0f} cm.",
                       "CPU time per frame: process CPU time of the one-thread loop (all threads of the process), "
                       "less loaded than wall time; 2 cores / CPU time is the frame rate an idle 2-core machine "
                       "could reach with 2 workers."])
    for k, v in parts.items():
        tab.add(k, 1000 * v / len(idx))
    tab.add("total (one thread, wall)", 1000 * sum(parts.values()) / len(idx))
    tab.add("CPU time per frame (ms)", cpu_ms)
    tab.add("2 cores / CPU time: frames/s an idle 2-core machine could reach", 2000.0 / max(cpu_ms, 1e-9))
    for w in (1, 2):
        a = time.perf_counter()
        for _ in render_frames(r, ts[idx], T[idx], workers=w):
            pass
        dt = time.perf_counter() - a
        tab.add(f"render_frames, {w} worker(s): frames/s", len(idx) / dt)
    r_half = Renderer(site, d435_intrinsics(320, 240), atlas=r.atlas)
    a = time.perf_counter()
    for _ in render_frames(r_half, ts[idx], T[idx], workers=2):
        pass
    tab.add("render_frames 320x240, 2 workers: frames/s", len(idx) / (time.perf_counter() - a))
    tmp = Path(getattr(args, "out", "bench_results")) / ".synth_bench.bag"
    try:
        from ..synth.generate import generate

        for side in tmp.parent.glob(".synth_bench.*"):
            side.unlink()
        a = time.perf_counter()
        generate(tmp, frames=n_speed, seed=0, fmt="bag", overwrite=True)
        tab.add("generate() to a .bag incl. setup: frames/s", n_speed / (time.perf_counter() - a))
    finally:
        for side in tmp.parent.glob(".synth_bench.*"):
            side.unlink()
    tab.notes.append(f"load average {os.getloadavg()[0]:.1f} at the end of the speed runs.")
    tables.append(tab)

    # ---- what a KLT front end sees, depth errors ---------------------------------------------
    klt = Table("synth: frames along the 300-frame loop as a KLT tracker sees them",
                ["seed", "frames", "mean grey min", "mean grey median", "mean grey max", "frames grey<20",
                 "corners median (raw)", "KLT survival (raw)", "corners median (noise-free, auto-exposed)",
                 "KLT survival (noise-free)", "KLT survival raw, frames grey<20", "same frames noise-free"],
                notes=["Raw: the recorded 8-bit frames (fixed exposure, sensor noise). Noise-free auto-exposed: the "
                       "same views rendered without noise and scaled to mean grey ~110 — what enhancement could "
                       "recover at best. KLT survival: share of Shi-Tomasi corners tracked to the next frame "
                       "(21x21, 4 levels) with forward-backward error < 1 px. In the dark frames the raw corner "
                 "count includes corners on noise."])
    dep = Table("synth: depth errors against the exact depth (RealSense D435 model)",
                ["range", "valid share", "RMS error (mm)", "model RMS k*z^2 over the same pixels (mm)"])
    zbins = [(0.3, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 4.5), (4.5, 6.0), (6.0, 99.0)]
    zerr: dict = {b: [] for b in zbins}
    zval: dict = {b: [0, 0] for b in zbins}
    for seed in seeds:
        s = make_site(seed)
        rr = Renderer(s, d435_intrinsics(640, 480)) if seed else r
        ts, T, _ = robot_poses(s.loop_xy, 300, seed=seed)
        raw, ref, means = [], [], []
        sel = list(range(0, 300, 10 if quick else 5))
        pairs = sorted(set(sel + [i + 1 for i in sel if i + 1 < 300]))
        frames = {}
        for i in pairs:
            out = rr.render(T[i], ts[i], index=i)
            frames[i] = out
        for i in sel:
            if i + 1 not in frames:
                continue
            a, b = frames[i], frames[i + 1]
            means.append(float(a["color_u8"].mean()))
            raw.append((a["color_u8"].mean(axis=2).astype(np.uint8), b["color_u8"].mean(axis=2).astype(np.uint8)))
            ref.append((_auto_exposed(a["linear"]), _auto_exposed(b["linear"])))
            zt, zn = a["depth_true_m"], a["depth_m"]
            for lo, hi in zbins:
                m = (zt >= lo) & (zt < hi)
                zval[(lo, hi)][0] += int(m.sum())
                zval[(lo, hi)][1] += int((m & (zn > 0)).sum())
                mm = m & (zn > 0)
                if mm.any():
                    zerr[(lo, hi)].append(np.stack([(zn[mm] - zt[mm]).astype(np.float64),
                                                    rr.depth_noise.k_per_m * zt[mm].astype(np.float64) ** 2]))
        cr, sr, cf, sf = [], [], [], []
        for (a0, a1), (b0, b1) in zip(raw, ref):
            c, s_ = _klt_stats([a0, a1])
            cr += c
            sr += s_
            c, s_ = _klt_stats([b0, b1])
            cf += c
            sf += s_
        means_a = np.asarray(means)
        dark = means_a < 20
        sr_a, sf_a = np.asarray(sr), np.asarray(sf)
        klt.add(seed, len(means), means_a.min(), float(np.median(means_a)), means_a.max(), int(dark.sum()),
                float(np.median(cr)), float(np.mean(sr)), float(np.median(cf)), float(np.mean(sf)),
                float(sr_a[dark].mean()) if dark.any() else float("nan"),
                float(sf_a[dark].mean()) if dark.any() else float("nan"))
    for lo, hi in zbins:
        e = np.concatenate(zerr[(lo, hi)], axis=1) if zerr[(lo, hi)] else np.zeros((2, 0))
        tot, ok = zval[(lo, hi)]
        dep.add(f"{lo:g}-{hi:g} m" if hi < 99 else f">{lo:g} m", ok / tot if tot else float("nan"),
                1000 * float(np.sqrt(np.mean(e[0] ** 2))) if e.size else float("nan"),
                1000 * float(np.sqrt(np.mean(e[1] ** 2))) if e.size else float("nan"))
    tables += [klt, dep]

    # ---- darken on the real kitchen ------------------------------------------------------------
    from ..data import shared_data_dir

    data = shared_data_dir(getattr(args, "data", None))
    kitchen = None if data is None else data / "redkitchen_0000_0499"
    dk = Table("darken: named levels on the 7-Scenes kitchen (real frames)",
               ["level", "exposure", "mean grey", "corners median", "KLT survival", "ms/frame (Poisson)"],
               notes=["Frames 0-40 step 4 of redkitchen_0000_0499; KLT as above on consecutive frames (i, i+1)."])
    if kitchen is None or not kitchen.is_dir():
        dk.notes.append("shared data not found: skipped")
    else:
        import cv2

        from ..synth.darken import LEVELS, DarkenParams, darken_frame

        ids = list(range(0, 40 if quick else 100, 4))
        imgs = {}
        for i in ids + [i + 1 for i in ids]:
            im = cv2.imread(str(kitchen / f"frame-{i:06d}.color.jpg"), cv2.IMREAD_COLOR)
            imgs[i] = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
        p = DarkenParams()
        for level in ("lit", "dim", "dark", "very_dark"):
            e = LEVELS[level]
            means, cs, ss, ms = [], [], [], []
            for i in ids:
                a_ = time.perf_counter()
                d0 = darken_frame(imgs[i], e, np.random.default_rng([0, i]), p, focal_px=525.0)
                ms.append(time.perf_counter() - a_)
                d1 = darken_frame(imgs[i + 1], e, np.random.default_rng([0, i + 1]), p, focal_px=525.0)
                g0 = cv2.cvtColor(d0, cv2.COLOR_RGB2GRAY)
                g1 = cv2.cvtColor(d1, cv2.COLOR_RGB2GRAY)
                means.append(g0.mean())
                c, s_ = _klt_stats([g0, g1])
                cs += c
                ss += s_
            dk.add(level, e, float(np.mean(means)), float(np.median(cs)), float(np.mean(ss)), 1000 * float(np.mean(ms)))
    tables.append(dk)
    return tables
