"""A monocular recording (an image folder, no depth) has no mesh, but the run still exports what it has: the
COLMAP model with the keyframe images it names and the trajectory (before, export did not apply without depth)."""

import json

import cv2
import numpy as np

from lowlight_mapper.cli import main
from lowlight_mapper.track.synthetic import render_sequence


def test_monocular_run_exports_model_images_and_trajectory(tmp_path):
    import pycolmap

    intr, frames = render_sequence(50, step_m=0.015, yaw_deg_per_frame=0.4, seed=0, supersample=1)
    rec_dir = tmp_path / "images"
    rec_dir.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(rec_dir / f"{i:04d}.png"), f.grey_u8)
    out = tmp_path / "run"
    rc = main(["-q", "run", str(rec_dir), "--out", str(out), "--set", f"camera.fx={intr.fx}",
               "--set", f"camera.fy={intr.fy}", "--set", "enhance.method=none"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["stages"]["40_fuse"]["status"] == "not applicable"
    assert rep["stages"]["50_export"]["status"] == "ran"
    exp = out / "50_export"
    assert not (exp / "mesh.ply").exists() and not (exp / "plan.png").exists()
    model = pycolmap.Reconstruction(str(exp / "sparse"))
    names = sorted(img.name for img in model.images.values())
    assert len(names) >= 2
    for name in names:  # every image the model names, as the tracker saw it
        img = cv2.imread(str(exp / "images" / name), cv2.IMREAD_UNCHANGED)
        assert img is not None and np.array_equal(img, frames[int(name.split(".")[0])].grey_u8)
    poses = [ln for ln in (exp / "trajectory.tum").read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(poses) == len(frames)  # the frames before the two-view start are filled in
    assert (out / "trajectory.tum").is_file() and (out / "sparse").is_dir()
