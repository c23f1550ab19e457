"""``lowlight-mapper bench track``: the KLT VO against its peers, under every enhancer.

Sequences:
* ``redkitchen-dark``: the 500 redkitchen frames of the shared data darkened with the project's
  low-light camera model (``synth.darken``, schedule ``dim-to-dark``: dim for the first 20 %, a
  log ramp to very dark until 60 %, very dark after), colour camera fx = 525 with depth
  registered into it (the reader's registration, ``camera.depth_fx = 585``, 2.5 cm baseline);
* ``redkitchen-lit``: the same frames as recorded;
* the synthetic dark site, when ``synth`` provides one (a line says when it is skipped);
* the EuRoC excerpt (monocular), for speed only (the drone stands still there).

Methods: ours (KLT + keyframe local map + PnP + ICP fallback) under every enhancer; the ORB front
end (ORB-SLAM2-like descriptor matching) and KLT with a lowered Shi-Tomasi quality (``klt-lowq``)
in the same code path; Open3D's RGB-D odometry (``compute_rgbd_odometry``, hybrid term, chained
frame to frame); a simple frame-to-frame KLT + PnP tracker. RANSAC makes runs random: each
seeded method runs ``--seeds`` times and the table gives the median ATE and its spread (min-max).
ATE is the RMSE after Sim(3) alignment (KinectFusion ground truth; trackers show scale ~1.1
against it) with SE(3) beside it; RPE is the RMSE of the translation error over 1 s (30 frames).
ms/frame is the tracker's own time (enhancement excluded), measured on a loaded shared machine.
"""

from __future__ import annotations

import os

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..geometry import Intrinsics, Trajectory, invert_pose, umeyama
from .common import Table

log = logging.getLogger(__name__)

KITCHEN = "redkitchen_0000_0499"
ENHANCERS = ("none", "gamma", "auto-gamma", "clahe", "msrcr", "lime", "zero-dce", "zero-dce-pp", "uvle")
LAST_SUMMARY: dict = {}  # (sequence, method, enhancer) -> median, spread, per-seed ATEs of the last run_suite
KITCHEN_CAMERA = ["camera.fx=525", "camera.fy=525", "camera.cx=320", "camera.cy=240", "camera.depth_fx=585",
                  "camera.depth_fy=585", "camera.depth_cx=320", "camera.depth_cy=240", "camera.depth_to_color_x_m=0.025"]


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------


def kitchen_sequence(data_dir: Path, n: int | None = None, registered: bool = True):
    """The redkitchen frames as a Sequence (colour fx=525 with registered depth, or the file's K=585)."""
    from ..config import load_recipe

    over = list(KITCHEN_CAMERA) if registered else []
    if n is not None:
        over.append(f"reader.stop={n}")
    rec = load_recipe(None, over)
    try:
        from ..io.open import open_sequence

        return open_sequence(data_dir / KITCHEN, rec)
    except Exception:  # readers still landing: the 7-Scenes reader directly
        from ..io.sevenscenes import SevenScenesSequence

        return SevenScenesSequence(data_dir / KITCHEN, rec)


def load_frames(seq, darken=None) -> list[dict]:
    """Frames as dicts (index, timestamp, grey, depth, gt) with grey darkened by ``darken`` (DarkenParams)."""
    from ..io.base import rgb_to_grey

    frames = []
    it = iter(seq)
    if darken is not None:
        from ..synth.darken import darken_frames, exposure_schedule

        exp = exposure_schedule(len(seq), darken, seq.timestamps)
        it = darken_frames(it, exp, darken)
    for fr in it:
        grey = fr.grey_u8 if fr.color_u8 is None else rgb_to_grey(fr.color_u8)
        frames.append({"index": fr.index, "timestamp": fr.timestamp, "grey": grey, "depth": fr.depth_m,
                       "gt": fr.world_from_cam_gt})
    return frames


def enhance_frames(frames: list[dict], method: str) -> tuple[list[np.ndarray], float]:
    """Grey images enhanced by ``method`` and the enhancer's mean ms per frame."""
    if method == "none":
        return [f["grey"] for f in frames], 0.0
    from ..enhance.api import get_enhancer
    from ..enhance.config import EnhanceConfig

    enh = get_enhancer(EnhanceConfig(method=method))
    enh.reset()
    out, t0 = [], time.perf_counter()
    for f in frames:
        out.append(enh.enhance(f["grey"])[0])
    return out, (time.perf_counter() - t0) * 1000.0 / max(1, len(frames))


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------


def ate_rmse(est_xyz: np.ndarray, gt_xyz: np.ndarray, with_scale: bool) -> tuple[float, float]:
    """(ATE RMSE m, scale) after Umeyama alignment (Sim(3) or SE(3))."""
    if len(est_xyz) < 3:
        return float("nan"), float("nan")
    try:
        from ..evaluate.ate import ate as _ate  # the evaluate package's implementation when present

        est = Trajectory(np.arange(len(est_xyz), dtype=float), _poses(est_xyz))
        gt = Trajectory(np.arange(len(gt_xyz), dtype=float), _poses(gt_xyz))
        r = _ate(est, gt, align="sim3" if with_scale else "se3")
        rm = getattr(r, "rmse", None)
        if rm is None and isinstance(r, dict):
            rm = r.get("rmse")
        sc = getattr(r, "scale", None) if not isinstance(r, dict) else r.get("scale")
        if rm is not None:
            return float(rm), float(sc if sc is not None else 1.0)
    except Exception:  # not there yet, or a different result type: Umeyama here
        pass
    S = umeyama(est_xyz, gt_xyz, with_scale=with_scale)
    e = np.linalg.norm(S.apply_points(est_xyz) - gt_xyz, axis=1)
    return float(np.sqrt(np.mean(e ** 2))), float(S.s)


def _poses(xyz: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, 3] = xyz
    return T


def rpe_rmse(est: dict[int, np.ndarray], gt: dict[int, np.ndarray], delta: int = 30) -> float:
    """RMSE of the relative translation error over ``delta`` frames (frames with both poses)."""
    errs = []
    for i in est:
        j = i + delta
        if j in est and i in gt and j in gt:
            de = invert_pose(est[i]) @ est[j]
            dg = invert_pose(gt[i]) @ gt[j]
            errs.append(np.linalg.norm((invert_pose(dg) @ de)[:3, 3]))
    return float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")


#: phases of the ``dim-to-dark`` schedule (fractions of the sequence): dim, the ramp, very dark
PHASES = ((0.0, 0.2), (0.2, 0.6), (0.6, 1.0))


def phase_rmse(poses: dict[int, np.ndarray], ref: dict[int, np.ndarray], n: int) -> list[float]:
    """Position RMSE per phase of the schedule after ONE Sim(3) alignment of the whole run to ``ref``."""
    idx = [i for i in sorted(poses) if i in ref]
    if len(idx) < 3:
        return [float("nan")] * len(PHASES)
    E = np.stack([poses[i][:3, 3] for i in idx])
    G = np.stack([ref[i][:3, 3] for i in idx])
    S = umeyama(E, G, with_scale=True)
    e = np.linalg.norm(S.apply_points(E) - G, axis=1)
    ia = np.asarray(idx)
    out = []
    for a, b in PHASES:
        m = (ia >= a * n) & (ia < b * n)
        out.append(float(np.sqrt(np.mean(e[m] ** 2))) if m.any() else float("nan"))
    return out


def evaluate(poses: dict[int, np.ndarray], frames: list[dict], ref: dict[int, np.ndarray] | None = None) -> dict:
    """ATE (Sim(3), SE(3)), scale, RPE 1 s, ATE per schedule phase; ``vs_ref``: Sim(3) RMSE against
    ``ref`` (the same method's run on the lit frames), i.e. what the darkness costs with the
    ground truth's own error taken out."""
    gt = {f["index"]: f["gt"] for f in frames if f["gt"] is not None}
    idx = [i for i in sorted(poses) if i in gt]
    nan = float("nan")
    if len(idx) < 3:
        return {"ate_sim3": nan, "ate_se3": nan, "scale": nan, "rpe": nan, "phases": [nan] * len(PHASES), "vs_ref": nan}
    E = np.stack([poses[i][:3, 3] for i in idx])
    G = np.stack([gt[i][:3, 3] for i in idx])
    a3, s = ate_rmse(E, G, True)
    a6, _ = ate_rmse(E, G, False)
    n = max(f["index"] for f in frames) + 1
    vs = nan
    if ref is not None:
        common = [i for i in idx if i in ref]
        if len(common) >= 3:
            vs, _ = ate_rmse(np.stack([poses[i][:3, 3] for i in common]), np.stack([ref[i][:3, 3] for i in common]), True)
    return {"ate_sim3": a3, "ate_se3": a6, "scale": s, "rpe": rpe_rmse(poses, gt), "phases": phase_rmse(poses, gt, n),
            "vs_ref": vs}


# --------------------------------------------------------------------------------------------
# methods
# --------------------------------------------------------------------------------------------


def run_ours(frames: list[dict], greys: list[np.ndarray], intr: Intrinsics, cfg, mode: str = "rgbd") -> dict:
    from ..track.stage import make_tracker, run_tracker

    tr = make_tracker(cfg, intr, mode)
    res = run_tracker(tr, ((f["index"], f["timestamp"], g, f["depth"] if mode == "rgbd" else None)
                           for f, g in zip(frames, greys)))
    poses = {r.index: r.world_from_cam for r in res if r.world_from_cam is not None}
    st = [r.status for r in res]
    n = len(res)
    inl = np.array([r.inliers if r.source in ("pnp", "reloc-pnp") else 0 for r in res], float)
    trk = np.array([r.tracked for r in res], float)
    by_phase = lambda a: [float(a[int(x * n):max(int(x * n) + 1, int(y * n))].mean()) for x, y in PHASES]  # noqa: E731
    return {"poses": poses, "ms": float(np.mean([r.ms for r in res])), "share": len(poses) / max(1, len(res)),
            "inliers": by_phase(inl), "tracked": by_phase(trk), "keyframes": sum(r.keyframe for r in res),
            "segments": len({r.segment for r in res if r.segment >= 0}), "lost": st.count("lost"),
            "relocalised": st.count("relocalised"), "depth_carried": sum(r.source in ("icp", "reloc-icp") for r in res)}


def run_frame_to_frame(frames: list[dict], greys: list[np.ndarray], intr: Intrinsics, cfg) -> dict:
    """The simple baseline: KLT tracks, 3-D points from the previous frame's depth, PnP, chained."""
    from ..track.klt import KLTFrontEnd
    from ..track.rgbd import sample_depth
    from ..track.vo import seed_rng, solve_pnp

    if cfg.rgbd_ransac_threshold_px > 0:  # the same PnP threshold as our RGB-D tracker
        cfg = replace(cfg, ransac_threshold_px=cfg.rgbd_ransac_threshold_px)
    fe = KLTFrontEnd(cfg)
    poses, pose = {}, np.eye(4)
    prev = None
    ms, fails = [], 0
    for f, g in zip(frames, greys):
        t0 = time.perf_counter()
        seed_rng(cfg.seed * 1000003 + f["index"])
        tr = fe.track(g)
        if prev is not None:
            pid, puv, pdepth = prev
            common, ia, ib = np.intersect1d(tr.ids, pid, return_indices=True)
            d = sample_depth(pdepth, puv[ib], cfg.depth_min_m, cfg.depth_max_m)
            ok = d > 0
            obj = intr.backproject(puv[ib][ok], d[ok])  # in the previous camera
            rel, inl = solve_pnp(intr.K, obj, tr.uv[ia][ok].astype(np.float64), cfg, None) if ok.sum() >= 6 else (None, None)
            if rel is not None:
                pose = pose @ rel  # prev_from_cur chained
            else:
                fails += 1
        poses[f["index"]] = pose.copy()
        prev = (tr.ids, tr.uv.astype(np.float64), f["depth"])
        ms.append((time.perf_counter() - t0) * 1000.0)
    return {"poses": poses, "ms": float(np.mean(ms)), "share": 1.0 - fails / max(1, len(frames)), "segments": 1,
            "lost": fails, "relocalised": 0, "depth_carried": 0}


def open3d_odometry_chain(items, intr: Intrinsics, depth_trunc: float = 4.0):
    """Open3D's RGB-D odometry (hybrid photometric + depth term), chained frame to frame.

    The previous motion is the initial guess of the next. ``items``: an iterable of
    ``(key, grey_u8, depth_m)``, consumed one at a time (a streamed recording stays streamed).
    Yields ``(key, world_from_cam, ok, seconds)``: the chained pose (the first frame is the
    origin), whether Open3D converged for this frame, and the seconds spent on it (building the
    RGBD image and the odometry; producing the item is not counted).
    """
    import open3d as o3d

    pin = o3d.camera.PinholeCameraIntrinsic(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    opt = o3d.pipelines.odometry.OdometryOption()
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
    pose, prev, vel = np.eye(4), None, np.eye(4)
    for key, grey, depth in items:
        t0 = time.perf_counter()
        c = o3d.geometry.Image(np.ascontiguousarray(np.repeat(grey[..., None], 3, axis=2)))
        d = o3d.geometry.Image(np.ascontiguousarray(depth.astype(np.float32)))
        cur = o3d.geometry.RGBDImage.create_from_color_and_depth(c, d, depth_scale=1.0, depth_trunc=depth_trunc,
                                                                 convert_rgb_to_intensity=True)
        ok = True
        if prev is not None:
            ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(cur, prev, pin, vel, jac, opt)
            if ok:
                vel = np.asarray(T)
            pose = pose @ vel  # world_from_prev @ prev_from_cur
        prev = cur
        yield key, pose.copy(), bool(ok), time.perf_counter() - t0


def run_open3d_odometry(frames: list[dict], greys: list[np.ndarray], intr: Intrinsics, stride: int = 1) -> dict:
    """Open3D's RGB-D odometry (:func:`open3d_odometry_chain`) over the bench's decoded frames."""
    items = ((f["index"], g, f["depth"]) for f, g in list(zip(frames, greys))[::stride])
    poses, ms, fails = {}, [], 0
    for key, pose, ok, secs in open3d_odometry_chain(items, intr):
        poses[key] = pose
        ms.append(secs * 1000.0)
        fails += not ok
    return {"poses": poses, "ms": float(np.mean(ms)), "share": 1.0 - fails / max(1, len(poses)), "segments": 1,
            "lost": fails, "relocalised": 0, "depth_carried": 0}


# --------------------------------------------------------------------------------------------
# the suite
# --------------------------------------------------------------------------------------------

COLUMNS = ["sequence", "method", "enhancer", "runs", "ATE Sim3 median (m)", "ATE Sim3 min-max (m)", "ATE SE3 (m)",
           "scale", "RPE 1 s (m)", "ATE by phase dim / ramp / very dark (m)", "vs own lit run (m)",
           "PnP inliers dim / ramp / very dark", "with pose", "segments", "lost", "depth-carried", "ms/frame"]


def _row(table: Table, seq_name: str, method: str, enh: str, runs: list[dict], frames: list[dict],
         ref: dict | None = None, self_ref: bool = False) -> dict:
    """One table row (median over the runs). ``self_ref``: the lit runs, whose "vs own lit run" column
    is the seed-to-seed floor (runs 2.. against run 1)."""
    if self_ref and len(runs) > 1:
        ref = runs[0]["poses"]
    ev = [evaluate(r["poses"], frames, ref) for r in runs]
    if self_ref and len(runs) > 1:
        ev[0]["vs_ref"] = float("nan")
    a3 = np.array([e["ate_sim3"] for e in ev])
    med = lambda k: float(np.nanmedian([e[k] for e in ev]))  # noqa: E731
    mm = lambda k: float(np.median([r[k] for r in runs]))  # noqa: E731
    spread = f"{np.nanmin(a3):.4f}-{np.nanmax(a3):.4f}" if len(a3) > 1 else "–"
    ph = np.median(np.array([e["phases"] for e in ev]), axis=0)
    phases = " / ".join(f"{v:.4f}" for v in ph)
    inl = (" / ".join(f"{v:.0f}" for v in np.median(np.array([r["inliers"] for r in runs]), axis=0))
           if all("inliers" in r for r in runs) else "–")
    table.add(seq_name, method, enh, len(runs), float(np.median(a3)), spread, med("ate_se3"), med("scale"), med("rpe"),
              phases, med("vs_ref") if ref is not None and len(ev) > int(self_ref) else None, inl,
              f"{100 * mm('share'):.1f} %", int(mm("segments")), int(mm("lost")), int(mm("depth_carried")), mm("ms"))
    return {"ate_sim3": float(np.median(a3)), "spread": spread, "runs": [float(x) for x in a3]}


def run_suite(data_dir: Path, n_frames: int | None = None, seeds: int = 5, enhancers=ENHANCERS,
              peers=("klt-lowq", "orb", "frame-to-frame", "open3d"), peer_enhancers=None,
              sequences=("redkitchen-lit", "redkitchen-dark"), o3d_stride: int = 1, peer_seeds: int | None = None,
              o3d_enhancers=None, speed: bool = True, track_overrides: dict | None = None, ours: bool = True) -> list[Table]:
    """The comparison (see the module docstring). ``peer_enhancers`` / ``o3d_enhancers`` reduce the
    enhancers the peers run under (default: all); the table notes say which were run."""
    from ..synth.darken import DarkenParams
    from ..track.config import TrackConfig

    tables = []
    acc = Table("Tracking accuracy (redkitchen; ATE after Sim(3) alignment, SE(3) beside it)", COLUMNS)
    acc.notes.append(f"Seeded methods: median over {seeds} seeds (peers: {peer_seeds or seeds}), spread min-max. Open3D odometry is deterministic "
                     "(one run). ms/frame: tracker only, enhancement excluded; load average at the start: "
                     f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other jobs inflate the times).")
    acc.notes.append("ATE by phase: the run aligned once (Sim(3)) to the ground truth, RMSE over the frames of each phase "
                     "of the schedule (first 20 % dim, ramp to 60 %, very dark after). vs own lit run: Sim(3) RMSE "
                     "against the same method's first run on the lit frames (what the darkness costs, with the "
                     "KinectFusion ground truth's own error of a few cm taken out); on the lit rows: the other seeds "
                     "against the first (the floor set by RANSAC alone). PnP inliers: mean per frame by phase.")
    espeed = Table("Enhancer cost on the dark kitchen (ms/frame, 640x480 grey)", ["enhancer", "ms/frame"])
    peer_enhancers = tuple(enhancers) if peer_enhancers is None else tuple(peer_enhancers)
    o3d_enhancers = peer_enhancers if o3d_enhancers is None else tuple(o3d_enhancers)
    pseeds = seeds if peer_seeds is None else peer_seeds
    acc.notes.append(f"Enhancers: ours under {', '.join(enhancers)}; klt-lowq / orb / frame-to-frame peers under "
                     f"{', '.join(peer_enhancers)}; Open3D odometry under {', '.join(o3d_enhancers)}"
                     f"{' (every %dth frame)' % o3d_stride if o3d_stride > 1 else ''}.")
    seq = kitchen_sequence(data_dir, n_frames, registered=True)
    intr = seq.intrinsics
    base = replace(TrackConfig(), **(track_overrides or {}))
    if track_overrides:
        acc.notes.append(f"Tracker settings changed from the defaults: {track_overrides}.")
    lit_ref: dict[str, dict] = {}  # method -> poses of its first run on the lit frames
    summary: dict[tuple[str, str, str], dict] = {}
    yield_partial = getattr(run_suite, "partial", None)

    def row(seq_name, method, enh, runs, frames, lit):
        if lit:
            lit_ref[method] = runs[0]["poses"]
        summary[(seq_name, method, enh)] = _row(acc, seq_name, method, enh, runs, frames,
                                                None if lit else lit_ref.get(method), self_ref=lit)

    for seq_name in sequences:
        dark = seq_name.endswith("dark")
        params = DarkenParams(schedule="dim-to-dark", seed=0) if dark else None
        t0 = time.perf_counter()
        frames = load_frames(seq, params)
        log.info("%s: %d frames loaded in %.1f s", seq_name, len(frames), time.perf_counter() - t0)
        mean = float(np.mean([f["grey"].mean() for f in frames[-len(frames) // 3:]]))
        acc.notes.append(f"{seq_name}: {len(frames)} frames, mean grey of the last third {mean:.1f}/255.")
        for enh in (enhancers if dark else ("none",)):
            try:
                greys, ems = enhance_frames(frames, enh)
            except Exception as e:  # an enhancer without weights in this build: say so, go on
                acc.notes.append(f"{seq_name}: enhancer {enh} skipped ({type(e).__name__}: {e})")
                log.warning("enhancer %s skipped: %s", enh, e)
                continue
            if dark:
                espeed.add(enh, ems)
            if ours:
                runs = [run_ours(frames, greys, intr, replace(base, seed=s)) for s in range(seeds)]
                row(seq_name, "ours (klt)", enh, runs, frames, not dark)
            for p in (peers if (enh in peer_enhancers or not dark) else ()):
                if p in ("klt-lowq", "orb"):
                    runs = [run_ours(frames, greys, intr, replace(base, frontend=p, seed=s)) for s in range(pseeds)]
                    row(seq_name, f"ours ({p} front end)", enh, runs, frames, not dark)
                elif p == "frame-to-frame":
                    runs = [run_frame_to_frame(frames, greys, intr, replace(base, seed=s)) for s in range(pseeds)]
                    row(seq_name, "frame-to-frame KLT+PnP", enh, runs, frames, not dark)
            if "open3d" in peers and (enh in o3d_enhancers or not dark):
                sub = frames[::o3d_stride]
                runs = [run_open3d_odometry(sub, greys[::o3d_stride], intr)]
                row(seq_name, "Open3D RGB-D odometry" + (f" (every {o3d_stride}th)" if o3d_stride > 1 else ""),
                    enh, runs, sub, not dark)
            log.info("%s / %s done", seq_name, enh)
            if yield_partial is not None:
                yield_partial([acc])
    tables.append(acc)
    global LAST_SUMMARY
    LAST_SUMMARY = summary
    if "redkitchen-dark" in sequences:
        tables.append(ranking_table(summary))
    if espeed.rows:
        tables.append(espeed)
    if speed:
        tables.append(speed_table(seq, intr))
        e = euroc_speed(data_dir)
        if e is not None:
            tables.append(e)
    acc.notes.append("synthetic dark site: measured through the whole pipeline in `lowlight-mapper bench pipeline` "
                     "(tracker ATE before refinement is its `vo_ate` column).")
    return tables


def ranking_table(summary: dict) -> Table:
    """The issue's target in one table: our tracker with UVLE-Net against every other dark run."""
    t = Table("Target check: ours (klt) + uvle against every other run on the dark kitchen",
              ["other run", "its ATE median (m)", "ours + uvle ATE median (m)", "difference (m)",
               "seeds where ours + uvle is lower"])
    me = summary.get(("redkitchen-dark", "ours (klt)", "uvle"))
    if me is None:
        t.add("ours (klt) + uvle was not run", None, None, None, None)
        return t
    for (sq, method, enh), v in summary.items():
        if sq != "redkitchen-dark" or (method == "ours (klt)" and enh == "uvle"):
            continue
        others = v["runs"]
        wins = sum(a < b for a, b in zip(me["runs"], others)) if len(others) == len(me["runs"]) else \
            sum(a < float(np.median(others)) for a in me["runs"])
        t.add(f"{method} + {enh}", v["ate_sim3"], me["ate_sim3"], me["ate_sim3"] - v["ate_sim3"],
              f"{wins}/{len(me['runs'])}")
    t.notes.append("Seed by seed when both runs have the same seeds (the same RANSAC seeds, different images), "
                   "else each of ours against the other's median. Negative difference = ours + uvle lower.")
    return t


def speed_table(seq, intr: Intrinsics, n: int = 150) -> Table:
    """Front end alone and the whole RGB-D VO on lit 640x480 frames (200 corners)."""
    from ..track.config import TrackConfig
    from ..track.klt import make_frontend

    frames = load_frames(_Head(seq, n))
    t = Table("Speed (640x480, 200 corners)", ["part", "ms/frame", "frames/s"])
    for fe_name, mode in (("klt", None), ("klt", "rgbd"), ("klt-lowq", None), ("orb", None)):
        fe = make_frontend(TrackConfig(frontend=fe_name), mode)  # mode rgbd: LK on the ratio image (its default)
        t0 = time.perf_counter()
        for f in frames:
            fe.track(f["grey"])
        ms = (time.perf_counter() - t0) * 1000.0 / len(frames)
        t.add(f"front end {fe_name}" + (", ratio image (RGB-D default)" if mode else ""), ms, 1000.0 / ms)
    r = run_ours(frames, [f["grey"] for f in frames], intr, TrackConfig())
    t.add("RGB-D VO (klt, whole)", r["ms"], 1000.0 / r["ms"])
    return t


def euroc_speed(data_dir: Path) -> Table | None:
    """Monocular VO on the EuRoC excerpt (752x480 cam0, undistorted): speed only, the drone stands still."""
    src = data_dir / "euroc_v1_01_first50"
    if not src.is_dir():
        return None
    from ..io.open import open_sequence
    from ..track.config import TrackConfig
    from ..track.stage import make_tracker, run_tracker, sequence_frames

    seq = open_sequence(src)
    tr = make_tracker(TrackConfig(), seq.intrinsics, "mono")
    res = run_tracker(tr, sequence_frames(seq, None, use_depth=False))
    ms = float(np.mean([r.ms for r in res]))
    t = Table("Monocular VO on the EuRoC excerpt (speed only; 1.7 cm of motion, no two-view start expected)",
              ["frames", "ms/frame", "frames/s", "median tracked", "statuses"])
    st = [r.status for r in res]
    t.add(len(res), ms, 1000.0 / ms, float(np.median([r.tracked for r in res[1:]])),
          ", ".join(f"{k} {st.count(k)}" for k in ("tracked", "relocalised", "lost", "new_segment") if st.count(k)))
    return t


class _Head:
    """The first ``n`` frames of a sequence (iteration only)."""

    def __init__(self, seq, n):
        self.seq, self.n = seq, min(n, len(seq))
        self.timestamps = seq.timestamps[: self.n]

    def __len__(self):
        return self.n

    def __iter__(self):
        for i in range(self.n):
            yield self.seq[i]


def _names(v, default):
    if not v:
        return tuple(default)
    return tuple(x.strip() for x in str(v).split(",") if x.strip())


def run(args) -> list[Table]:
    """``bench track``: full = 500 frames, every enhancer, every peer, 5 seeds; ``--quick`` = 200 frames,
    none/clahe/uvle, 3 seeds. ``--frames``, ``--enhancers``, ``--peer-enhancers``, ``--o3d-enhancers`` reduce a
    run (the table notes record what ran)."""
    from ..data import shared_data_dir

    data = shared_data_dir(getattr(args, "data", None))
    if data is None or not (data / KITCHEN).is_dir():
        t = Table("bench track", ["note"])
        t.add(f"shared data with {KITCHEN} not found (--data or $LOWLIGHT_MAPPER_DATA): nothing measured")
        return [t]
    quick = bool(getattr(args, "quick", False))
    seeds = args.seeds if getattr(args, "seeds", None) else (3 if quick else 5)
    n = getattr(args, "frames", None) or (200 if quick else None)
    enh = _names(getattr(args, "enhancers", None), ("none", "clahe", "uvle") if quick else ENHANCERS)
    peer_enh = _names(getattr(args, "peer_enhancers", None), enh)
    o3d_enh = _names(getattr(args, "o3d_enhancers", None), peer_enh)
    return run_suite(data, n_frames=n, seeds=seeds, enhancers=enh, peer_enhancers=peer_enh, o3d_enhancers=o3d_enh)
