"""``lowlight-mapper bench fuse``: TSDF integration speed and memory, mesh accuracy, change detection.

Tables:

1. Speed and memory: ms/frame (integration alone, and with reading/decoding the frames), frames/s
   and peak resident memory of a fresh child process, at 2 cm voxels, for the real 7-Scenes
   redkitchen frames with their poses (500 frames; and 1000 frames played forward then backward,
   which scans the same volume twice: memory must stay flat while the frame count doubles) and,
   when the synthetic site generator is available, a synthetic site recording.
2. Mesh accuracy on the synthetic site: F-score at 2 cm (and 5 cm), accuracy, completeness of the
   mesh fused from ground-truth poses (and from the pipeline's own poses when a run of the
   pipeline on that recording is found via ``--data``-independent ``run_pipeline``), with GT
   cropped to what the cameras saw.
3. Progress monitoring: the site with its free-standing wall moved by 10 cm, fused twice; what
   ``compare`` reports (area, mean shift, position against the true wall box).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import Table

log = logging.getLogger(__name__)


def _data_dir(args) -> Path | None:
    from ..data import shared_data_dir

    if getattr(args, "data", None):
        return Path(args.data)
    return shared_data_dir()


# --------------------------------------------------------------------------------------------
# child process: one fusion run, peak RSS of its own
# --------------------------------------------------------------------------------------------


def _pingpong(seq, n: int):
    """A Sequence of ``n`` frames that plays ``seq`` forward, backward, forward... (30 Hz clock)."""
    from ..io.base import Sequence

    m = len(seq)
    period = 2 * m - 2 if m > 1 else 1

    def src(i: int) -> int:
        k = i % period
        return k if k < m else period - k

    class PingPong(Sequence):
        format = "pingpong"
        sensor = "rgbd"

        def __init__(self):
            super().__init__(seq.path, seq.intrinsics, np.arange(n) / 30.0, seq.streams)
            gt = seq.groundtruth
            idx = [src(i) for i in range(n)]
            from ..geometry import Trajectory

            self.groundtruth = Trajectory(self.timestamps, gt.world_from_cam[idx])

        def _load(self, index: int):
            f = seq[src(index)]
            f.index, f.timestamp = index, float(self.timestamps[index])
            return f

    return PingPong()


def child_main(spec: dict) -> dict:
    """Fuse ``spec['recording']`` (first ``frames``; ``pingpong`` to reach them) with its GT poses."""
    from ..fuse.config import FuseConfig
    from ..fuse.stage import fuse_stage
    from ..io.open import open_sequence

    seq = open_sequence(spec["recording"])
    n = int(spec["frames"])
    if n > len(seq):
        seq = _pingpong(seq, n)
    traj = seq.groundtruth.subset(np.arange(min(n, len(seq.groundtruth))))
    cfg = FuseConfig(voxel_size=float(spec.get("voxel", 0.02)), device=spec.get("device", "cpu"))
    t0 = time.perf_counter()
    res = fuse_stage(cfg, seq, traj, None, spec["out"])
    res["stage_s"] = round(time.perf_counter() - t0, 2)
    st = json.loads((Path(spec["out"]) / "stats.json").read_text())
    res["total_ms_per_frame"] = st["total_ms_per_frame"]
    return res


def _run_child(spec: dict, timeout: float = 3600) -> dict | None:
    cmd = [sys.executable, "-m", "lowlight_mapper.bench.fuse", json.dumps(spec)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        log.warning("bench fuse: %s timed out", spec)
        return None
    if p.returncode != 0:
        log.warning("bench fuse child failed: %s", p.stderr.strip().splitlines()[-1:] or p.returncode)
        return None
    return json.loads(p.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------


def speed_table(args, work: Path, synth_rec: Path | None) -> Table:
    quick = getattr(args, "quick", False)
    t = Table("TSDF integration at 2 cm voxels (Open3D VoxelBlockGrid, CPU)",
              ["data", "frames", "integrate ms/frame", "with I/O ms/frame", "frames/s", "peak RSS MiB",
               "blocks", "triangles", "lost blocks"])
    runs = []
    d = _data_dir(args)
    rk = d / "redkitchen_0000_0499" if d is not None else None
    if rk is not None and rk.is_dir():
        for n in ((150, 300) if quick else (300, 1000)):
            runs.append((f"7-Scenes redkitchen{' (fwd+back)' if n > 500 else ''}", rk, n))
    else:
        t.notes.append("redkitchen frames not found (shared data): real-data rows skipped")
    if synth_rec is not None:
        runs.append(("synthetic site (GT poses)", synth_rec, 150 if quick else 300))
    for name, rec, n in runs:
        res = _run_child({"recording": str(rec), "frames": n, "out": str(work / f"speed_{len(t.rows)}"),
                          "voxel": 0.02})
        if res is None:
            t.add(name, n, None, None, None, None, None, None, None)
            continue
        t.add(name, res["frames_integrated"], res["integrate_ms_per_frame"], res["total_ms_per_frame"], res["fps"],
              res["peak_rss_mib"], res["blocks"], res["triangles"], res["lost_blocks"])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    t.notes.append(f"Each row in a fresh process (peak RSS is that process's). Load average at the end: {load:.1f} "
                   f"on {os.cpu_count()} cores; on a shared machine the times are upper bounds. Targets: >= 30 "
                   "frames/s, < 2 GiB for 1000 frames. 'with I/O' includes PNG/JPEG decoding (in a prefetch thread).")
    return t


def _make_synth(work: Path, frames: int, moved: float, name: str) -> Path | None:
    try:
        from ..synth.generate import generate
    except ImportError:
        return None
    out = work / name
    if not out.exists():
        generate(out, frames=frames, seed=0, fmt="tum", moved_wall_offset_m=moved, overwrite=True)
    return out


def accuracy_table(args, work: Path, rec_a: Path | None, rec_b: Path | None) -> list[Table]:
    from ..evaluate.compare import compare_meshes
    from ..evaluate.mesh import evaluate_mesh
    from ..fuse.clean import read_mesh
    from ..fuse.config import FuseConfig
    from ..fuse.stage import fuse_stage
    from ..io.open import open_sequence

    t = Table("Mesh accuracy on the synthetic site (fused at 2 cm, GT cropped to what the cameras saw)",
              ["poses", "GT crop", "frames", "F@2cm", "F@5cm", "precision@2cm", "recall@2cm", "accuracy cm",
               "completeness cm"])
    c = Table("Progress monitoring: site wall moved 10 cm between two visits (compare, threshold 5 cm)",
              ["changed regions", "top region m^2", "top region mean shift cm", "top region centre",
               "true wall centre", "added m^2", "removed m^2"])
    if rec_a is None:
        t.notes.append("lowlight_mapper.synth not available: skipped")
        return [t, c]
    meshes = {}
    for name, rec in (("a", rec_a), ("b", rec_b)):
        if rec is None:
            continue
        seq = open_sequence(rec)
        out = work / f"fuse_{name}"
        if not (out / "mesh.ply").is_file():
            fuse_stage(FuseConfig(), seq, seq.groundtruth, None, out)
        meshes[name] = (out / "mesh.ply", seq)
    mesh_a, seq_a = meshes["a"]
    gt = seq_a.gt_mesh_path
    if gt is None:
        t.notes.append("synthetic recording without gt_mesh: skipped")
        return [t, c]
    wt = int(FuseConfig().weight_threshold)
    for mv in (1, wt):
        row = []
        for thr in (0.02, 0.05):
            r = evaluate_mesh(mesh_a, gt, threshold=thr, samples=200000, crop="observed", trajectory=seq_a.groundtruth,
                              intrinsics=seq_a.intrinsics, depth_max=4.0, min_views=mv)
            row.append(r)
        t.add("ground truth", f"observed, >= {mv} view{'s' if mv > 1 else ''}", len(seq_a), row[0]["fscore"],
              row[1]["fscore"], row[0]["precision"], row[0]["recall"], 100 * row[0]["accuracy_m"],
              100 * row[0]["completeness_m"])
    t.notes.append(f"'>= {wt} views' keeps GT surface seen by at least as many cameras as the fusion needs to keep "
                   f"a surface (fuse.weight_threshold = {wt}); '>= 1 view' also counts surface glimpsed once.")
    t.notes.append("Pipeline poses: run `lowlight-mapper run` on the recording and `lowlight-mapper eval-mesh "
                   "RUN/40_fuse/mesh.ply GT --icp --crop observed`; not run here (the pipeline is benchmarked by "
                   "`bench pipeline`).")
    if "b" in meshes:
        from ..synth.site import make_site

        a = read_mesh(meshes["b"][0])  # the moved visit is A
        b = read_mesh(mesh_a)
        s, _, _ = compare_meshes(a, b, threshold=0.05)
        lo, hi = make_site(0, moved_wall_offset_m=0.1).moved_wall_box
        centre = ((np.asarray(lo) + np.asarray(hi)) / 2).round(2).tolist()
        top = s["regions"][0] if s["regions"] else None
        c.add(len(s["regions"]), top["area_m2"] if top else None, 100 * top["mean_signed_m"] if top else None,
              str(top["centroid"]) if top else None, str(centre), s["added_m2"], s["removed_m2"])
        c.notes.append("Both visits fused from their ground-truth poses; sign + = the new visit stands in front of the "
                       "old surface (towards the cameras).")
    return [t, c]


def run(args) -> list[Table]:
    quick = getattr(args, "quick", False)
    work = Path(tempfile.mkdtemp(prefix="bench_fuse_"))
    frames = 150 if quick else 300
    t0 = time.perf_counter()
    rec_a = rec_b = None
    try:
        rec_a = _make_synth(work, frames, 0.0, "site_v1")
        rec_b = _make_synth(work, frames, 0.1, "site_v2")
    except Exception as e:  # the generator is another stage's; report, do not crash the suite
        log.warning("bench fuse: synthetic site not generated (%s)", e)
    log.info("bench fuse: synthetic recordings ready in %.0f s", time.perf_counter() - t0)
    tables = [speed_table(args, work, rec_a)]
    tables += accuracy_table(args, work, rec_a, rec_b)
    return tables


if __name__ == "__main__":  # child process of speed_table
    logging.basicConfig(level=logging.WARNING)
    print(json.dumps(child_main(json.loads(sys.argv[1]))))
