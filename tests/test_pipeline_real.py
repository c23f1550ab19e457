"""The real pipeline end to end on a small dark synthetic site: CLI, outputs, accuracy, resume after SIGKILL."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lowlight_mapper.cli import main
from lowlight_mapper.run import digest_path

FRAMES = 40


def _enhance_override() -> list[str]:
    """UVLE-Net when its shipped weights exist, else CLAHE (the run machinery is what is tested here).

    ``refine.threads=1``: multi-threaded Ceres gives run-to-run differences (measured: up to 2.5 cm
    between two runs on the same input), and these tests compare file digests between runs.
    """
    from lowlight_mapper import enhance

    w = Path(enhance.__file__).resolve().parent.parent / "weights" / "uvle_net.pt"
    det = ["--set", "refine.threads=1"]
    return det if w.is_file() else det + ["--set", "enhance.method=clahe"]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    from lowlight_mapper.synth.generate import generate

    d = tmp_path_factory.mktemp("site")
    return generate(d / "site.bag", frames=FRAMES, seed=0, fmt="bag", width=320, height=240)


def _inputs(bag: Path) -> dict:
    files = [bag, bag.with_name("site.groundtruth.tum"), bag.with_name("site.gt_mesh.ply")]
    return {str(p): (digest_path(p), p.stat().st_mtime_ns) for p in files}


def mesh_digest(path: Path) -> str:
    """Digest of a mesh as a set of triangles (vertex order is not part of it).

    Open3D's multi-threaded VoxelBlockGrid extracts the same vertices in a run-dependent order, so
    two runs give equal meshes with different bytes: canonicalise (sort vertices, remap and sort the
    triangles, each rotated to start at its smallest index, keeping its orientation), then hash.
    """
    import numpy as np
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(m.vertices)
    c = np.asarray(m.vertex_colors)
    order = np.lexsort(v.T[::-1])
    rank = np.empty(len(v), np.int64)
    rank[order] = np.arange(len(v))
    t = rank[np.asarray(m.triangles)]
    k = np.argmin(t, axis=1)
    t = np.stack([np.roll(row, -int(s)) for row, s in zip(t, k)]) if len(t) else t
    t = t[np.lexsort(t.T[::-1])]
    h = hashlib.sha256()
    for a in (v[order], c[order] if len(c) else c, t):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _digests(root: Path, names=("trajectory.tum", "mesh.ply", "sparse/images.bin")) -> dict:
    return {n: mesh_digest(root / n) if n.endswith(".ply") else hashlib.sha256((root / n).read_bytes()).hexdigest()
            for n in names}


@pytest.fixture(scope="module")
def full_run(site, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "full"
    before = _inputs(site)
    rc = main(["-q", "run", str(site), "--recipe", "synthetic_site", "--out", str(run), *_enhance_override()])
    assert rc == 0
    assert _inputs(site) == before, "the recording or its ground truth was modified"
    return run


def _check_model_images(run: Path) -> None:
    """Every real image the exported COLMAP model names is in 50_export/images, pixel-equal to the store."""
    import cv2
    import pycolmap

    from lowlight_mapper.io.framestore import FrameStore

    rec = pycolmap.Reconstruction(str(run / "50_export" / "sparse"))
    store = FrameStore(run / "10_enhance" / "frames")
    names = [im.name for im in rec.images.values() if im.name.endswith(".png")]
    assert len(names) >= 2
    for name in names:
        img = cv2.imread(str(run / "50_export" / "images" / name), cv2.IMREAD_UNCHANGED)
        assert img is not None, name
        np.testing.assert_array_equal(img, store.grey(int(name.split(".")[0])))


def test_full_run_outputs_and_accuracy(full_run, site):
    run = full_run
    for f in ("trajectory.tum", "mesh.ply", "mesh.glb", "sparse/cameras.bin", "sparse/images.bin",
              "sparse/points3D.bin", "report.html", "report.json", "recipe.yaml", "log.txt", "manifest.json",
              "00_read/info.json", "10_enhance/brightness.csv", "20_track/frames.csv", "30_refine/loops.txt",
              "40_fuse/mesh.ply", "50_export/plan.png", "60_evaluate/metrics.json"):
        assert (run / f).exists(), f
    _check_model_images(run)
    rep = json.loads((run / "report.json").read_text())
    assert rep["info"]["frames"] == FRAMES and rep["info"]["sensor"] == "rgbd"
    assert set(rep["stages"]) == {"00_read", "10_enhance", "20_track", "30_refine", "40_fuse", "50_export",
                                  "60_evaluate"}
    assert all(s["status"] == "ran" and s["seconds"] > 0 for s in rep["stages"].values())
    m = rep["metrics"]
    # a few centimetres on a 1.3-second, ~1 m path at 320x240; the fused mesh mostly on the true surface
    assert m["ate_rmse_m"] < 0.03, m["ate_rmse_m"]  # measured 0.007
    assert m["pose_coverage"] > 0.9
    assert m["precision"] > 0.75 and m["fscore"] > 0.6, (m["precision"], m["fscore"])  # measured 0.94, 0.83
    # the resolved recipe reloads to the same recipe; the log has every stage
    from lowlight_mapper.config import load_recipe

    assert load_recipe(run / "recipe.yaml").name == "synthetic_site"
    log = (run / "log.txt").read_text()
    assert all(f"stage {s}: done" in log for s in rep["stages"])
    html = (run / "report.html").read_text()
    assert html.count("<img ") >= 8 and "ATE RMSE" in html


def test_rerun_skips_and_parameter_change_reruns_downstream(full_run, site, tmp_path):
    import shutil

    run = tmp_path / "copy"  # a moved run directory resumes too (nothing in it depends on its path)
    shutil.copytree(full_run, run)
    before = _digests(run)
    t0 = time.perf_counter()
    assert main(["-q", "run", str(site), "--recipe", "synthetic_site", "--out", str(run), *_enhance_override()]) == 0
    rep = json.loads((run / "report.json").read_text())
    assert all(s["status"] == "cached" for s in rep["stages"].values())
    assert time.perf_counter() - t0 < 30
    assert _digests(run) == before
    # an export parameter: export and evaluate rerun; read ... fuse stay
    assert main(["-q", "run", str(site), "--recipe", "synthetic_site", "--out", str(run), *_enhance_override(),
                 "--set", "export.plan_px_per_m=50"]) == 0
    rep = json.loads((run / "report.json").read_text())
    st = {k: v["status"] for k, v in rep["stages"].items()}
    assert st == {"00_read": "cached", "10_enhance": "cached", "20_track": "cached", "30_refine": "cached",
                  "40_fuse": "cached", "50_export": "ran", "60_evaluate": "ran"}
    assert _digests(run) == before
    assert (run / "50_export" / "plan.png").read_bytes() != (full_run / "50_export" / "plan.png").read_bytes()


def test_bad_input_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "broken.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 100)
    rc = main(["-q", "run", str(bad), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and err[0].startswith("error:") and "broken.bag" in err[0]
    rc = main(["run", str(tmp_path / "nope.bag")])
    assert rc == 1 and "no such recording" in capsys.readouterr().err
    rc = main(["run", str(bad), "--recipe", "no_such_recipe"])
    assert rc == 1 and "no such recipe" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["20_track", "40_fuse"])
def test_sigkill_real_cli_mid_stage_then_resume(site, full_run, tmp_path, stage):
    """Kill `lowlight-mapper run` while a stage writes (the stages before it complete), rerun: same outputs as the
    uninterrupted run. Enhance and track run concurrently by default: track's temporary folder appears when enhance
    starts, so the kill waits for enhance's folder too (a kill while both run is tests/test_pipeline_overlap.py's)."""
    run = tmp_path / "killed"
    exe = Path(sys.executable).with_name("lowlight-mapper")
    cmd = [str(exe), "-q", "run", str(site), "--recipe", "synthetic_site", "--out", str(run), *_enhance_override()]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    before = [n for n in ("00_read", "10_enhance", "20_track", "30_refine") if n < stage]
    proc = subprocess.Popen(cmd, env=env)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (list(run.glob(f".{stage}.tmp-*"))
                                               and all((run / n).is_dir() for n in before)):
            assert proc.poll() is None, "the run ended before the stage started"
            time.sleep(0.01)
        time.sleep(0.2 if stage != "20_track" else 0.02)  # track, beside enhance, may have little left to do
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (run / stage).exists() and not (run / "mesh.ply").exists()
    subprocess.run(cmd, env=env, check=True, timeout=600)
    assert not list(run.glob(".*.tmp-*"))
    rep = json.loads((run / "report.json").read_text())
    names = list(rep["stages"])
    for n in names[:names.index(stage)]:
        assert rep["stages"][n]["status"] == "cached", n
    assert rep["stages"][stage]["status"] == "ran"
    assert _digests(run) == _digests(full_run)
