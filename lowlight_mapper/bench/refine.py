"""``lowlight-mapper bench refine``: our tracking + refinement beside COLMAP (pycolmap SIFT + sequential
matching + incremental mapping on every 3rd frame).

Sequences:

* ``room-loop``: the synthetic textured room of :mod:`lowlight_mapper.refine.synthetic` (RGB-D,
  known truth, the walk revisits its start); ours = the synthetic VO with drift + refinement,
  COLMAP on the rendered keyframes.
* ``redkitchen lit``: 7-Scenes redkitchen (``shared/data/redkitchen_0000_0499``), the KLT VO of the
  track stage + refinement; COLMAP on every 3rd colour frame (grey).
* ``redkitchen dark``: the same frames darkened by the project's low-light camera model
  (:mod:`lowlight_mapper.synth.darken`, level ``dark``), enhanced (recipe's enhancer) and tracked;
  COLMAP on the dark frames as a camera would give them.
* ``redkitchen dim-to-dark``: the same with the ``dim-to-dark`` exposure schedule (a lit area into
  a dark one, as ``lowlight-mapper darken --schedule dim-to-dark``).

Our refine rows name the safeguard's decision (``accepted``; ``loops_rejected``; ``vo_kept``:
the refinement fitted held-out tracks worse than the VO, so the VO poses were kept; ``camera_rejected``: the
focal-length self-calibration says the camera model is off, the VO poses were kept) and the depth step's
(``refine.depth_graph``: ``depth accepted`` / ``depth rejected``); the kitchens also show the refinement without
the depth step (``depth_graph: never``) beside the default.

Per row: frames, share of frames (COLMAP: mapped images) with a pose, ATE after Sim(3) and SE(3)
alignment (cm), the Sim(3) scale, seconds per frame and in total. Times are wall-clock on this
machine; the stamp says which machine and how loaded it may have been.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import numpy as np

from ..geometry import Trajectory
from .common import Table

log = logging.getLogger(__name__)

COLUMNS = ["sequence", "method", "frames", "with pose %", "ATE sim3 cm", "ATE se3 cm", "scale", "RPE 20 cm", "s/frame",
           "total s"]


def _ate(est: Trajectory, gt: Trajectory):
    from ..evaluate.ate import ate

    a = ate(est, gt, align="sim3", max_dt=0.005)
    b = ate(est, gt, align="se3", max_dt=0.005)
    return 100 * a.rmse, 100 * b.rmse, a.scale, a.n_matched, _rpe_cm(est, gt, a.scale)


def _rpe_cm(est: Trajectory, gt: Trajectory, scale: float, step: int = 20) -> float | None:
    """RMS translation error of the motion over ``step`` poses (cm, est scaled by the Sim(3) scale)."""
    from ..geometry import invert_pose

    common, ia, ib = np.intersect1d(np.round(est.timestamps, 3), np.round(gt.timestamps, 3), return_indices=True)
    if len(common) <= step:
        return None
    A, B = est.world_from_cam[ia], gt.world_from_cam[ib]
    ra = np.einsum("nij,njk->nik", invert_pose(A[:-step]), A[step:])
    rb = np.einsum("nij,njk->nik", invert_pose(B[:-step]), B[step:])
    e = scale * ra[:, :3, 3] - rb[:, :3, 3]
    return float(100 * np.sqrt((e ** 2).sum(1).mean()))


def _decision(refine_dir: Path) -> str:
    import json

    try:
        st = json.loads((refine_dir / "stats.json").read_text())
    except (OSError, ValueError):
        return ""
    g = st.get("safeguard", {}).get("decision")
    d = st.get("depth_graph", {}).get("decision")
    tags = ([g] if g else []) + ([f"depth {d}"] if d else [])
    return f" [{', '.join(tags)}]" if tags else ""


def colmap_peer(frames: list[tuple[int, float, np.ndarray]], intr, work: Path, step: int = 3) -> tuple[Trajectory, dict]:
    """pycolmap SIFT + sequential matching + incremental mapping on every ``step``-th frame.

    Returns the largest model's trajectory (``world_from_cam`` at the frame times, COLMAP's
    arbitrary gauge) and numbers (images, registered, seconds).
    """
    import cv2
    import pycolmap

    from ..refine.incremental import colmap_log_quiet

    if work.exists():
        shutil.rmtree(work)
    img_dir = work / "images"
    img_dir.mkdir(parents=True)
    use = frames[::step]
    t_of = {}
    for idx, ts, grey in use:
        name = f"{idx:06d}.png"
        cv2.imwrite(str(img_dir / name), grey)
        t_of[name] = ts
    t0 = time.perf_counter()
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{intr.fx},{intr.fy},{intr.cx},{intr.cy}"
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_extra_params = False
    (work / "sparse").mkdir()
    with colmap_log_quiet():  # COLMAP's per-image log lines only at -vv
        pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  device=pycolmap.Device.cpu)
        pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
        recs = pycolmap.incremental_mapping(db, img_dir, work / "sparse", opts)
    secs = time.perf_counter() - t0
    if not recs:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4))), {"images": len(use), "registered": 0, "seconds": secs}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    rows = []
    for iid in rec.reg_image_ids():
        img = rec.image(iid)
        T = np.eye(4)
        T[:3, :4] = img.cam_from_world().matrix()
        rows.append((t_of[img.name], np.linalg.inv(T)))
    rows.sort(key=lambda r: r[0])
    traj = Trajectory(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]))
    return traj, {"images": len(use), "registered": len(rows), "seconds": secs}


def _ours(seq, recipe, frames, work: Path) -> tuple[Trajectory, Trajectory, dict]:
    """Track stage + refine stage; (VO trajectory, refined trajectory, timings)."""
    from ..io.framestore import FrameStore
    from ..refine.stage import refine_stage
    from ..track.stage import track_stage

    track_dir, refine_dir = work / "20_track", work / "30_refine"
    t0, c0 = time.perf_counter(), time.process_time()
    track_stage(recipe.track, seq, frames, track_dir)
    t1, c1 = time.perf_counter(), time.process_time()
    loop_frames = frames
    if loop_frames is None:  # loop closure looks at the keyframes' grey images
        z = np.load(track_dir / "tracks.npz")
        with FrameStore(work / "kf_frames") as fs:
            for f in z["kf_frames"]:
                fr = seq[int(f)]
                fs.write(int(f), fr.timestamp, fr.grey_u8)
        loop_frames = FrameStore(work / "kf_frames")
    t2, c2 = time.perf_counter(), time.process_time()
    refine_stage(recipe.refine, seq, loop_frames, track_dir, refine_dir)
    t3, c3 = time.perf_counter(), time.process_time()
    info = {"track_s": t1 - t0, "refine_s": t3 - t2, "track_cpu": c1 - c0, "refine_cpu": c3 - c2,
            "decision": _decision(refine_dir)}
    if recipe.refine.depth_graph != "never":  # the same refinement without the depth step, beside it
        from dataclasses import replace

        plain = work / "30_refine_no_depth"
        t4, c4 = time.perf_counter(), time.process_time()
        refine_stage(replace(recipe.refine, depth_graph="never"), seq, loop_frames, track_dir, plain)
        info.update(plain_traj=Trajectory.read_tum(plain / "trajectory.tum"), plain_s=time.perf_counter() - t4,
                    plain_cpu=time.process_time() - c4, plain_decision=_decision(plain))
    return Trajectory.read_tum(track_dir / "trajectory.tum"), Trajectory.read_tum(refine_dir / "trajectory.tum"), info


def _room(table: Table, work: Path, quick: bool) -> None:
    from ..io.framestore import FrameStore
    from ..refine.config import RefineConfig
    from ..refine.stage import refine_stage
    from ..refine.synthetic import make_synthetic_track

    n = 150 if quick else 240
    syn = make_synthetic_track(n_frames=n, mode="rgbd", seed=0)
    track = syn.write(work / "room" / "20_track", work / "room" / "frames")
    t = time.perf_counter()
    refine_stage(RefineConfig(), None, FrameStore(work / "room" / "frames"), track, work / "room" / "30_refine")
    dt = time.perf_counter() - t
    gt = syn.groundtruth
    a = _ate(syn.data.trajectory, gt)
    table.add("room-loop (synthetic)", "VO with drift (synthetic)", n, 100.0, a[0], a[1], a[2], a[4], None, None)
    r = _ate(Trajectory.read_tum(work / "room" / "30_refine" / "trajectory.tum"), gt)
    table.add("room-loop (synthetic)", "ours: refine" + _decision(work / "room" / "30_refine"), n, 100.0, r[0], r[1],
              r[2], r[4], dt / n, dt)
    # with the rendered depth as the recording: loops get measured depth; depth step forced on (``always``: the
    # camera passes its check here, so ``auto`` would not run it; judged by the held-out colour tracks)
    from ..refine.synthetic import RenderedRGBD

    for label, dg in (("ours: refine, rendered depth", "auto"),
                      ("ours: refine + depth step (always), rendered depth", "always")):
        od = work / "room" / f"30_refine_depth_{dg}"
        t = time.perf_counter()
        refine_stage(RefineConfig(depth_graph=dg), RenderedRGBD(syn), FrameStore(work / "room" / "frames"), track, od)
        dt = time.perf_counter() - t
        r = _ate(Trajectory.read_tum(od / "trajectory.tum"), gt)
        table.add("room-loop (synthetic)", label + _decision(od), n, 100.0, r[0], r[1], r[2], r[4], dt / n, dt)
    fs = FrameStore(work / "room" / "frames")
    frames = [(f, fs.index[f], fs.grey(f)) for f in sorted(fs.index)]
    traj, info = colmap_peer(frames, syn.data.intrinsics, work / "room" / "colmap", step=1)
    if len(traj) >= 3:
        c = _ate(traj, gt)
        table.add("room-loop (synthetic)", "COLMAP (keyframes)", len(frames), 100 * info["registered"] / info["images"],
                  c[0], c[1], c[2], None, info["seconds"] / len(frames), info["seconds"])


def _speed(table: Table, work: Path) -> None:
    """Issue 6's size target: 300 keyframes x 200 tracks (synthetic, no loops), default settings, one thread."""
    from ..refine.config import RefineConfig
    from ..refine.stage import refine_stage
    from ..refine.synthetic import make_synthetic_track

    syn = make_synthetic_track(n_frames=900, kf_every=3, laps=0.9, mode="rgbd", seed=9, n_points=15000)
    track = syn.write(work / "speed" / "20_track")
    t, c = time.perf_counter(), time.process_time()
    refine_stage(RefineConfig(loop_closure=False), None, None, track, work / "speed" / "30_refine")
    dt, dc = time.perf_counter() - t, time.process_time() - c
    gt = syn.groundtruth
    a = _ate(syn.data.trajectory, gt)
    r = _ate(Trajectory.read_tum(work / "speed" / "30_refine" / "trajectory.tum"), gt)
    label = "300 kf x 200 tracks (synthetic)"
    table.add(label, "VO with drift (synthetic)", len(gt), 100.0, a[0], a[1], a[2], a[4], None, None)
    table.add(label, f"ours: refine, no loops ({dc:.1f} s CPU)" + _decision(work / "speed" / "30_refine"), len(gt),
              100.0, r[0], r[1], r[2], r[4], dt / len(gt), dt)


TIME_COLUMNS = ["sequence", "frames", "ours refine s/frame", "ours total s/frame", "COLMAP s/frame of sequence",
                "COLMAP s/mapped image", "ratio COLMAP seq / ours refine", "ratio COLMAP seq / ours total",
                "ratio COLMAP mapped / ours total", "ours refine CPU s", "ours total CPU s", "COLMAP CPU s"]


def _kitchen(table: Table, data: Path, work: Path, quick: bool, dark: bool, schedule: str | None = None,
             times: Table | None = None) -> None:
    from ..config import load_recipe
    from ..io.framestore import FrameStore
    from ..io.open import open_sequence

    n = 150 if quick else 500
    recipe = load_recipe("sevenscenes", [f"reader.stop={n}"])
    seq = open_sequence(data / "redkitchen_0000_0499", recipe)
    tag = ("dark" if schedule is None else schedule) if dark else "lit"
    name = "redkitchen " + tag
    sub = work / ("kitchen_" + tag.replace("-", "_"))
    frames = None
    if dark:
        from ..synth.darken import darken_sequence, params_for_level

        dpath = work / (sub.name + "_rec")
        if not dpath.exists():
            from dataclasses import replace

            params = params_for_level("dark")
            darken_sequence(seq, dpath, params if schedule is None else replace(params, schedule=schedule))
        # the darkened folder holds depth already registered into colour (fx 525) and colour-camera truth:
        # reading it with the recipe's registration would register (and shift the truth) a second time
        seq = open_sequence(dpath, load_recipe("sevenscenes", [f"reader.stop={n}", "reader.register_depth=false"]))
        from ..enhance.stage import enhance_stage

        t, c = time.perf_counter(), time.process_time()
        enhance_stage(recipe.enhance, seq, sub / "10_enhance")
        enh_s, enh_cpu = time.perf_counter() - t, time.process_time() - c
        frames = FrameStore(sub / "10_enhance" / "frames")
    gt = seq.groundtruth
    vo, ref, tm = _ours(seq, recipe, frames, sub)
    nf = len(seq)
    a = _ate(vo, gt)
    table.add(name, "ours: KLT VO" + (" (enhanced)" if dark else ""), nf, 100 * a[3] / nf, a[0], a[1], a[2], a[4],
              tm["track_s"] / nf, tm["track_s"])
    r = _ate(ref, gt)
    tot = tm["track_s"] + tm["refine_s"] + (enh_s if dark else 0.0)
    if "plain_traj" in tm:
        p = _ate(tm["plain_traj"], gt)
        table.add(name, f"ours: VO + refine without the depth step ({tm['plain_cpu']:.1f} s CPU)" + tm["plain_decision"],
                  nf, 100 * p[3] / nf, p[0], p[1], p[2], p[4], tm["plain_s"] / nf, tm["plain_s"])
    table.add(name, "ours: " + ("enhance + " if dark else "") + f"VO + refine ({tm['refine_cpu']:.1f} s CPU)"
              + tm["decision"], nf, 100 * r[3] / nf, r[0], r[1], r[2], r[4], tot / nf, tot)
    grey = [(fr.index, fr.timestamp, fr.grey_u8) for fr in seq]
    c = time.process_time()
    traj, info = colmap_peer(grey, seq.intrinsics, sub / "colmap", step=3)
    colmap_cpu = time.process_time() - c
    if len(traj) >= 3:
        c = _ate(traj, gt)
        c_ate = (c[0], c[1], c[2], None)  # COLMAP's poses are every 3rd frame: no 20-frame RPE beside ours
    else:
        c_ate = (None, None, None, None)
    table.add(name, "COLMAP (every 3rd frame" + (", dark" if dark else "") + ")", info["images"],
              100 * info["registered"] / max(info["images"], 1), *c_ate, info["seconds"] / max(info["images"], 1),
              info["seconds"])
    if times is not None:
        ref_f, tot_f = tm["refine_s"] / nf, tot / nf
        col_f = info["seconds"] / nf
        col_m = info["seconds"] / info["registered"] if info["registered"] else None
        cpu_tot = tm["track_cpu"] + tm["refine_cpu"] + (enh_cpu if dark else 0.0)
        times.add(name, nf, ref_f, tot_f, col_f, col_m, col_f / ref_f, col_f / tot_f,
                  (col_m / tot_f) if col_m else None, tm["refine_cpu"], cpu_tot, colmap_cpu)
    seq.close()


def run(args) -> list[Table]:
    from ..data import shared_data_dir

    quick = bool(getattr(args, "quick", False))
    work = Path(getattr(args, "out", "bench_results")) / "refine_work"
    work.mkdir(parents=True, exist_ok=True)
    table = Table("Refinement vs COLMAP: trajectory accuracy and time", COLUMNS)
    times = Table("Time per frame, like for like (same invocation): ours vs COLMAP", TIME_COLUMNS)
    _room(table, work, quick)
    if not quick:
        _speed(table, work)
    data = shared_data_dir(getattr(args, "data", None))
    if data is not None and (data / "redkitchen_0000_0499").is_dir():
        _kitchen(table, data, work, quick, dark=False, times=times)
        try:
            import importlib

            importlib.import_module("lowlight_mapper.synth.darken")
            _kitchen(table, data, work, quick, dark=True, times=times)
            _kitchen(table, data, work, quick, dark=True, schedule="dim-to-dark", times=times)
        except ImportError as e:
            table.notes.append(f"redkitchen dark skipped: {e}")
    else:
        table.notes.append("redkitchen skipped: shared data not found")
    table.notes.append("ATE in cm after Sim(3) / SE(3) alignment to the ground truth; 7-Scenes truth is KinectFusion's "
                       "(a few cm accurate). s/frame: wall time over all frames of the sequence (COLMAP: over the "
                       "images it was given). Ours includes tracking (and enhancement for dark). RPE 20: RMS error "
                       "of the 20-frame motion (cm, Sim(3) scale applied): local accuracy, which the truth's own "
                       "errors affect less than ATE. [decision]: the refine safeguard's verdict (camera_rejected: "
                       "the focal-length self-calibration did not confirm the camera to 1 % (focal off, or its two "
                       "halves of the walk disagree), the VO poses are kept; depth accepted / rejected: the depth step (refine.depth_graph, each keyframe's "
                       "depth registered to its neighbours') and its held-out verdict). The 300 kf x 200 tracks case "
                       "has no depth images: no depth step there.")
    times.notes.append("Wall seconds over all frames of the sequence (ours: refine only; total = enhancement (dark) + "
                       "tracking + refinement), COLMAP (SIFT + sequential matching + incremental mapping on every 3rd "
                       "frame) per frame of the sequence and per image it mapped; ratio > 1: ours is cheaper. CPU "
                       "seconds (this process) beside them: COLMAP's extraction and matching use several threads.")
    return [table, times] if times.rows else [table]
