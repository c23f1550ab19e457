"""Real data: the redkitchen frames (7-Scenes) and the EuRoC excerpt; skipped without ../shared/data."""

import subprocess
import sys

import numpy as np
import pytest

from lowlight_mapper.track.config import TrackConfig

from conftest import need_data


@pytest.fixture(scope="module")
def kitchen100(shared_data):
    from lowlight_mapper.bench.track import kitchen_sequence, load_frames

    need_data(shared_data, "redkitchen_0000_0499")
    seq = kitchen_sequence(shared_data, 100, registered=True)
    return seq, load_frames(seq)


def test_redkitchen_first_100_frames_ate(kitchen100):
    from lowlight_mapper.bench.track import evaluate, run_ours

    seq, frames = kitchen100
    r = run_ours(frames, [f["grey"] for f in frames], seq.intrinsics, TrackConfig())
    ev = evaluate(r["poses"], frames)
    assert r["share"] == 1.0 and r["lost"] == 0 and r["segments"] == 1
    # measured 6.7 mm (Sim3) and 9.5 mm (SE3); the bounds leave about 2x margin
    assert ev["ate_sim3"] < 0.015
    assert ev["ate_se3"] < 0.02
    assert 0.85 < ev["scale"] < 1.2


def test_redkitchen_dark_stretch_keeps_the_track(kitchen100):
    """Frames 40-59 nearly black (colour only, grey levels 0-6): LK on the plain image fails there and depth carries
    the pose; LK on the ratio image (the RGB-D default) still tracks them. Nothing is lost either way."""
    from dataclasses import replace

    from lowlight_mapper.bench.track import evaluate, run_ours

    seq, frames = kitchen100
    greys = [f["grey"] if not 40 <= f["index"] < 60 else (f["grey"] // 40) for f in frames]
    r = run_ours(frames, greys, seq.intrinsics, replace(TrackConfig(), lk_photometric="none"))
    ev = evaluate(r["poses"], frames)
    assert r["share"] == 1.0 and r["segments"] == 1
    assert r["depth_carried"] >= 5
    assert ev["ate_sim3"] < 0.015  # measured 6.2 mm (SE3 13.5 mm), 21 frames carried by depth
    assert ev["ate_se3"] < 0.03
    r = run_ours(frames, greys, seq.intrinsics, TrackConfig())
    ev = evaluate(r["poses"], frames)
    assert r["share"] == 1.0 and r["segments"] == 1
    assert r["depth_carried"] < 5  # measured 2: colour holds on the ratio image
    assert ev["ate_sim3"] < 0.015  # measured 6.1 mm (SE3 9.4 mm)
    assert ev["ate_se3"] < 0.03


def test_cli_track_writes_a_run_folder(shared_data, tmp_path):
    src = need_data(shared_data, "redkitchen_0000_0499")
    out = tmp_path / "trk"
    cmd = [sys.executable, "-m", "lowlight_mapper.cli", "-q", "track", str(src), "--out", str(out), "--enhance", "none",
           "--set", "reader.stop=15"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "15 frames" in p.stdout
    for f in ("trajectory.tum", "frames.csv", "keyframes.txt", "tracks.npz", "intrinsics.json", "stats.png"):
        assert (out / f).is_file()
    p2 = subprocess.run(cmd, capture_output=True, text=True, timeout=300)  # exists, no --force
    assert p2.returncode == 1 and "exists" in p2.stderr and len(p2.stderr.strip().splitlines()) == 1
    p3 = subprocess.run(cmd[:-2] + ["--set", "track.frontend=sift"], capture_output=True, text=True, timeout=300)
    assert p3.returncode == 1 and "frontend" in p3.stderr


def test_euroc_mono_tracks_the_excerpt(shared_data):
    """EuRoC cam0 (drone on the ground, 1.7 cm of motion): monocular runs over every frame without a crash."""
    from lowlight_mapper.io.open import open_sequence
    from lowlight_mapper.track.stage import make_tracker, run_tracker, sequence_frames

    src = need_data(shared_data, "euroc_v1_01_first50")
    seq = open_sequence(src)
    assert not seq.intrinsics.has_distortion  # undistorted by the reader
    tr = make_tracker(TrackConfig(), seq.intrinsics, "mono")
    res = run_tracker(tr, sequence_frames(seq, None, use_depth=False))
    assert len(res) == len(seq)
    # 1.7 cm of motion never gives the two-view start: no frame gets a pose (the waiting reference frame 0 reads
    # lost; it used to keep a made-up identity pose)
    assert all(r.world_from_cam is None for r in res) and res[0].status == "lost"
    assert all(r.corners > 100 for r in res)  # 200 corners kept alive on real grey images
    assert np.median([r.tracked for r in res[1:]]) > 180


def test_redkitchen_monocular_150_frames(shared_data):
    """The monocular back end (local bundle adjustment) on 150 real kitchen frames, colour only: every frame posed
    in one segment, Sim(3) ATE measured 1.9 cm over the 1.07 m walk (seeds 0-2: 1.7-2.9 cm; 1.5-3.5 without the
    local BA: at this length the two tie, the BA's gain shows on the 500-frame walk and the turning site)."""
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.evaluate.ate import ate
    from lowlight_mapper.geometry import Trajectory
    from lowlight_mapper.io.open import open_sequence
    from lowlight_mapper.track.stage import make_tracker, run_tracker, sequence_frames

    src = need_data(shared_data, "redkitchen_0000_0499")
    rec = load_recipe("sevenscenes", ["reader.stop=150"])
    seq = open_sequence(src, rec)
    tr = make_tracker(rec.track, seq.intrinsics, "mono")
    res = run_tracker(tr, sequence_frames(seq, None, use_depth=False))
    rows = [r for r in res if r.world_from_cam is not None]
    assert len(rows) == 150 and len({r.segment for r in rows}) == 1
    traj = Trajectory(np.array([r.timestamp for r in rows]), np.stack([r.world_from_cam for r in rows]))
    assert ate(traj, seq.groundtruth, align="sim3").rmse < 0.04
