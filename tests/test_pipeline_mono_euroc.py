"""A monocular recording whose camera barely moves (EuRoC V1_01 first 50 frames: 1.7 cm) must not
crash the pipeline: refine passes the VO through and evaluate says why nothing was evaluated."""

import json

from lowlight_mapper.cli import main

from conftest import need_data


def test_still_monocular_recording_runs_through(shared_data, tmp_path, capfd):
    rec = need_data(shared_data, "euroc_v1_01_first50")
    out = tmp_path / "run"
    rc = main(["-q", "run", str(rec), "--out", str(out), "--set", "enhance.method=none"])
    assert rc == 0
    cap = capfd.readouterr()
    err = cap.out + cap.err
    # no report section failing on the empty trajectory, no Open3D complaint about the empty sparse cloud
    assert "failed" not in err and "Read PLY failed" not in err, err
    stats = json.loads((out / "30_refine" / "stats.json").read_text())
    assert "skipped" in stats and stats["points"] == 0
    # the two-view start never came: no frame has a pose (frame 0, the waiting reference, used to read identity)
    assert not [ln for ln in (out / "20_track" / "trajectory.tum").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    assert "tracking never started" in stats["skipped"]
    metrics = json.loads((out / "60_evaluate" / "metrics.json").read_text())
    assert "trajectory_not_evaluated" in metrics
    assert (out / "report.html").is_file() and (out / "sparse" / "cameras.bin").is_file()
    assert "has no poses (tracking never started)" in (out / "report.html").read_text()
