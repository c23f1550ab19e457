"""report.html: self-contained, every section present, figures render in headless Chromium."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lowlight_mapper.export.report import flatten, read_loops, render_report, write_report
from lowlight_mapper.geometry import Trajectory, make_pose, so3_exp

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _circle(n: int, noise: float = 0.0, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    a = np.linspace(0, 2 * np.pi, n)
    poses = np.stack([make_pose(so3_exp([0, -ai, 0]), [2 * np.cos(ai), 0.0, 2 * np.sin(ai)]) for ai in a])
    poses[:, :3, 3] += rng.normal(0, noise, (n, 3))
    return Trajectory(t, poses)


def make_fake_run(root: Path, n: int = 60, with_gt: bool = True) -> dict:
    """A run directory holding the documented files of every stage (no stage code needed)."""
    import cv2

    from lowlight_mapper.io.framestore import FrameStore

    for d in ("00_read", "10_enhance", "20_track", "30_refine", "50_export", "60_evaluate"):
        (root / d).mkdir(parents=True, exist_ok=True)
        (root / d / ".stage.json").write_text("{}")
    rng = np.random.default_rng(1)
    raw = np.clip(40 + 30 * np.sin(np.arange(n) / 9.0), 3, 255)
    with open(root / "10_enhance" / "brightness.csv", "w") as f:
        f.write("index,timestamp,raw_mean,enhanced_mean,ms\n")
        for i in range(n):
            f.write(f"{i},{i / 30:.6f},{raw[i]:.2f},{min(255, raw[i] * 2.5):.2f},{20 + rng.random():.2f}\n")
    with FrameStore(root / "10_enhance" / "frames") as fs:
        for i in range(n):
            img = np.full((48, 64, 3), int(min(255, raw[i] * 2.5)), np.uint8)
            img[10:30, 10:40] = (200, 30, 30)
            fs.write(i, i / 30, img[..., 0].copy(), img)
    status = ["new_segment"] + ["tracked"] * (n - 1)
    status[30] = "lost"
    status[31] = "relocalised"
    with open(root / "20_track" / "frames.csv", "w") as f:
        f.write("index,timestamp,status,segment,keyframe,corners,tracked,inliers,parallax_px,ms\n")
        for i in range(n):
            f.write(f"{i},{i / 30:.6f},{status[i]},0,{int(i % 10 == 0)},200,{150 - i % 7},{120 - i % 5},3.0,8.0\n")
    (root / "20_track" / "keyframes.txt").write_text("".join(f"{i} {i / 30:.6f} 0\n" for i in range(0, n, 10)))
    est = _circle(n, 0.02)
    vo = _circle(n, 0.05, seed=3)
    vo.write_tum(root / "20_track" / "trajectory.tum")
    est.write_tum(root / "30_refine" / "trajectory.tum")
    est.write_tum(root / "50_export" / "trajectory.tum")
    (root / "30_refine" / "loops.txt").write_text("# kf_a kf_b frame_a frame_b inliers similarity\n5 0 50 0 77 0.8\n")
    plan = np.full((120, 160, 3), 255, np.uint8)
    cv2.rectangle(plan, (20, 20), (140, 100), (40, 40, 40), 3)
    cv2.imwrite(str(root / "50_export" / "plan.png"), plan)
    metrics = {"ate_rmse_m": 0.0345, "align": "sim3", "fscore": 0.91, "rpe_trans_rmse_m": 0.011} if with_gt else {}
    if with_gt:
        _circle(n).write_tum(root / "60_evaluate" / "groundtruth.tum")
        (root / "60_evaluate" / "metrics.json").write_text(json.dumps(metrics))
        (root / "60_evaluate" / "ate_errors.csv").write_text(
            "timestamp,error_m\n" + "".join(f"{i / 30:.6f},{0.03 + 0.01 * np.sin(i):.6f}\n" for i in range(n)))
    summary = {
        "recording": str(root / "missing_recording.bag"), "recipe": "test", "lowlight_mapper": "0.1.0",
        "run_dir": str(root), "finished": "now", "wall_seconds": 12.5,
        "info": {"frames": n, "sensor": "rgbd", "rate_hz": 30.0, "resolution": [64, 48]},
        "stages": {"00_read": {"status": "cached", "seconds": 0.1, "outputs": {"frames": n}},
                   "10_enhance": {"status": "ran", "seconds": 3.2, "outputs": {}},
                   "20_track": {"status": "ran", "seconds": 4.0, "cpu_seconds": 6.5, "peak_rss_mib": 487.2,
                                "outputs": {"lost": 1}},
                   "30_refine": {"status": "ran", "seconds": 2.0, "outputs": {"loops": 1}},
                   "40_fuse": {"status": "not applicable", "reason": "the recording has no depth"},
                   "50_export": {"status": "ran", "seconds": 0.5, "outputs": {}},
                   "60_evaluate": {"status": "ran", "seconds": 0.3, "outputs": {}}},
        "metrics": metrics, "files": {"trajectory.tum": {"from": "50_export/trajectory.tum", "bytes": 1234}},
    }
    return summary


def test_report_is_self_contained_with_every_section(tmp_path):
    summary = make_fake_run(tmp_path)
    out = write_report(tmp_path, summary)
    text = out.read_text()
    assert text.startswith("<!DOCTYPE html>")
    for sid in ("numbers", "trajectory", "brightness", "tracking", "darkest", "plan", "timings", "all-numbers"):
        assert f'id="{sid}"' in text
    # offline: no external resources of any kind
    assert not re.search(r"""(src|href)\s*=\s*["'](https?:)?//""", text)
    assert "<link" not in text and "@import" not in text
    imgs = re.findall(r'<img [^>]*src="data:image/(png|jpeg);base64,', text)
    # numbers cards + trajectory + brightness + tracking + 3 darkest x enhanced (raw missing) + plan + timings
    assert len(imgs) >= 9, len(imgs)
    traj = re.search(r'id="trajectory".*?</section>', text, re.S).group(0)
    assert traj.count("<img ") == 2  # top view + ATE over time
    assert "not available" in text  # the raw frames: the recording does not exist here
    assert "ATE RMSE 0.034" in text or "0.0345" in text
    assert "not applicable (the recording has no depth)" in text
    assert "4.00 s (CPU 6.50 s, process peak 487 MiB)" in text  # the stage accounting of report.json
    # the numbers of report.json ride along, parseable
    blob = re.search(r'<script type="application/json" id="report-json">(.*?)</script>', text, re.S).group(1)
    assert json.loads(blob)["metrics"]["fscore"] == 0.91


def test_report_without_ground_truth_or_files(tmp_path):
    summary = make_fake_run(tmp_path, with_gt=False)
    (tmp_path / "10_enhance" / "brightness.csv").unlink()
    text = re.sub(r'base64,[^"]+', "base64,", render_report(tmp_path, summary))
    assert "no 10_enhance/brightness.csv" in text
    traj = re.search(r'id="trajectory".*?</section>', text, re.S).group(0)
    assert "<img" in traj and "ground truth" not in traj.replace("ground truth beside", "")
    # an empty run directory still gives a page
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no trajectory in this run" in render_report(empty, {"stages": {}})


def test_helpers(tmp_path):
    p = tmp_path / "loops.txt"
    p.write_text("# a b\n10 2 50\n\n7, 1, 3\nbad line\n")
    assert read_loops(p) == [(10, 2), (7, 1)]
    p.write_text("# kf_a kf_b frame_a frame_b inliers similarity\n5 0 50 0 77 0.8\n")
    assert read_loops(p) == [(50, 0)]
    assert dict(flatten({"a": {"b": 1, "c": [1, 2]}, "d": "x"})) == {"a.b": 1, "a.c": "1, 2", "d": "x"}


def _chromium(args: list[str], tmp_path: Path, timeout: int = 90) -> subprocess.CompletedProcess:
    profile = tmp_path / "chromium-profile"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
           f"--user-data-dir={profile}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=dict(os.environ, HOME=str(tmp_path)))


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed")
def test_report_renders_in_headless_chromium(tmp_path):
    import cv2

    summary = make_fake_run(tmp_path / "run")
    out = write_report(tmp_path / "run", summary)
    n_imgs = out.read_text().count("<img ")
    r = _chromium(["--virtual-time-budget=5000", "--dump-dom", out.as_uri()], tmp_path)
    m = re.search(r'data-figures="(\d+)/(\d+)"', r.stdout)
    assert m, f"the page script did not run: {r.stderr[-500:]}"
    assert int(m.group(2)) == n_imgs and int(m.group(1)) == n_imgs, "some figures did not decode"
    shot = tmp_path / "shot.png"
    r = _chromium([f"--screenshot={shot}", "--window-size=1280,2400", "--hide-scrollbars", out.as_uri()], tmp_path)
    assert shot.is_file(), r.stderr[-500:]
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] == 1280
    # not blank: the page has plots (many distinct colours, a real spread of values)
    assert img.std() > 20
    assert len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 200
