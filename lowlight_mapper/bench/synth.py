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


def _cpu(fn):
    """(result, CPU seconds of this process) of ``fn()``."""
    c = time.process_time()
    out = fn()
    return out, time.process_time() - c


def _command_speed(args, frames: int = 300, runs: int = 2) -> Table:
    """Wall and CPU time of the whole ``lowlight-mapper synth --out X.bag --frames N`` command (a child process)."""
    import resource
    import subprocess
    import sys
    import tempfile

    out_root = Path(getattr(args, "out", "bench_results"))
    out_root.mkdir(parents=True, exist_ok=True)
    cmd_txt = f"lowlight-mapper synth --out X.bag --frames {frames}"
    tab = Table(f"synth: the whole command `{cmd_txt}` at 640x480 (render + write the bag)",
                ["run", "wall s", "frames/s (wall)", "CPU s (user + sys)", "CPU ms/frame (incl. set-up)",
                 "set-up s (wall)", "load average before", "load average after"],
                notes=[f"{os.cpu_count()} cores. The child process runs the CLI exactly as a user would "
                       "(`python -c 'from lowlight_mapper.cli import main; main()' synth ...`), writing a 300-frame "
                       "RealSense bag (~460 MB) with its ground truth to a temporary folder beside --out. Run 1 "
                       "includes compiling the kernels if the numba cache (lowlight_mapper/synth/__pycache__) is "
                       "cold. Wall time depends on the machine's load (shown); CPU time much less: on an idle "
                       "machine the wall time approaches set-up + (CPU - set-up CPU) / cores."])
    with tempfile.TemporaryDirectory(dir=out_root, prefix=".synth_cmd_") as tmp:
        bag = Path(tmp) / "site.bag"
        for run_i in range(1, runs + 1):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            load0 = os.getloadavg()[0]
            a = time.perf_counter()
            res = subprocess.run([sys.executable, "-c", "import sys; from lowlight_mapper.cli import main; "
                                  "sys.exit(main(sys.argv[1:]))", "--quiet", "synth", "--out", str(bag), "--frames",
                                  str(frames), "--overwrite"], capture_output=True, text=True)
            wall = time.perf_counter() - a
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            if res.returncode != 0:
                log.warning("bench synth: the synth command failed: %s", res.stderr.strip()[-500:])
                tab.notes.append(f"run {run_i} failed (exit {res.returncode})")
                continue
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            setup = float("nan")
            try:
                import json

                meta = json.loads(bag.with_name(bag.stem + ".synth.json").read_text())
                setup = wall - float(meta["seconds"])
            except (OSError, ValueError, KeyError):
                pass
            tab.add(run_i, wall, frames / wall, cpu, 1000 * cpu / frames, setup, load0, os.getloadavg()[0])
    return tab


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
    tables.append(_command_speed(args, frames=300, runs=1 if quick else 2))
    t0 = time.perf_counter()
    site = make_site(0)
    t_site = time.perf_counter() - t0
    t0 = time.perf_counter()
    r = Renderer(site, d435_intrinsics(640, 480))
    t_setup = time.perf_counter() - t0
    ref = Renderer(site, d435_intrinsics(640, 480), backend="numpy", atlas=r.atlas)
    ts, T, speed = robot_poses(site.loop_xy, 300, seed=0)
    idx = np.linspace(0, 299, n_speed).astype(int)
    tab = Table("synth: renderer steps, 640x480 (CPU ms per frame, one thread)",
                ["step", f"compiled ({r.backend})", "numpy reference"],
                notes=[f"Load average {load:.1f} on {os.cpu_count()} cores at the start (the machine may be shared): "
                       "CPU time per step (time.process_time) is the steadier figure; wall time grows with the load.",
                       f"{len(idx)} views along the 300-frame loop, each step timed alone. Visibility: compiled = "
                       "z-buffer rasteriser, reference = Open3D RaycastingScene (Embree). Shading = per-triangle "
                       "table, mip-mapped texture, baked light maps. Sensor = Gaussian shot + read noise and sRGB "
                       "response; depth = D435 error model.",
                       f"site {t_site:.2f} s, renderer set-up (textures, light-map bake with shadow rays, kernel "
                       f"load) {t_setup:.2f} s wall; {len(site.triangles)} triangles, {len(site.lamps)} lamps, "
                       f"{r._lm_n} light-map texels of {100 * r.lightmap_texel_m:.0f} cm."])
    steps = {name: [0.0, 0.0] for name in ("visibility", "visibility + shading", "optical blur", "sensor + response",
                                           "depth errors", "render() total")}
    for col, rr in enumerate((r, ref)):
        rr.render(T[0], ts[0])  # warm up (kernels loaded, light maps combined)
        for i in idx:
            rng = np.random.default_rng([0, 11, int(i)])
            steps["visibility"][col] += _cpu(lambda: rr.visible(T[i]))[1]
            (rad, z, _, cosi), c = _cpu(lambda: rr.radiance(T[i], ts[i]))
            steps["visibility + shading"][col] += c
            sig = (rad * (np.float32(rr.camera.exposure) * rr._falloff[:, None])).reshape(480, 640, 3)
            import cv2

            sig, c = _cpu(lambda: cv2.GaussianBlur(sig, (0, 0), rr.camera.blur_sigma_px))
            steps["optical blur"][col] += c
            steps["sensor + response"][col] += _cpu(lambda: rr._expose(sig, rng))[1]
            steps["depth errors"][col] += _cpu(lambda: rr.noisy_depth(z.reshape(480, 640), cosi.reshape(480, 640),
                                                                      rng))[1]
            steps["render() total"][col] += _cpu(lambda: rr.render(T[i], ts[i], rng))[1]
    for name, (a_, b_) in steps.items():
        tab.add(name, 1000 * a_ / len(idx), 1000 * b_ / len(idx))
    tab.add("2 cores / render() CPU time: frames/s (render only, no writing)",
            2.0 * len(idx) / max(steps["render() total"][0], 1e-9), 2.0 * len(idx) / max(steps["render() total"][1], 1e-9))
    for w in (1, 2):
        a = time.perf_counter()
        for _ in render_frames(r, ts[idx], T[idx], workers=w):
            pass
        tab.add(f"render_frames, {w} worker(s): frames/s (wall)", len(idx) / (time.perf_counter() - a), None)
    tab.notes.append(f"load average {os.getloadavg()[0]:.1f} at the end of the step timings.")
    tables.append(tab)
    del ref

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
