"""Stage timing: CPU seconds and load beside wall seconds, and the real-time factor of a run."""

from __future__ import annotations

import json
import time

import pytest

from lowlight_mapper.pipeline import MAPPING_STAGES, realtime_summary
from lowlight_mapper.run import RunDir


def test_run_stage_records_cpu_time_and_load(tmp_path):
    run = RunDir(tmp_path / "run")

    def busy(tmp):
        t0 = time.process_time()
        x = 0
        while time.process_time() - t0 < 0.2:
            x += 1
        time.sleep(0.2)  # wall without CPU
        (tmp / "out.txt").write_text(str(x))
        return {"n": 1}

    res = run.run_stage("10_busy", 1, {"a": 1}, {}, busy)
    info = json.loads((tmp_path / "run" / "10_busy" / ".stage.json").read_text())
    assert info["cpu_seconds"] == pytest.approx(res.cpu_seconds, abs=1e-3)
    assert 0.18 < info["cpu_seconds"] < info["seconds"]  # busy 0.2 s, then asleep
    assert info["seconds"] >= 0.4 and info["load_avg_1min"] >= 0
    assert run.manifest()["stages"]["10_busy"]["cpu_seconds"] == info["cpu_seconds"]


def test_realtime_summary():
    stages = {"00_read": {"status": "ran", "seconds": 0.1, "cpu_seconds": 0.1},
              "10_enhance": {"status": "ran", "seconds": 2.0, "cpu_seconds": 3.0},
              "20_track": {"status": "ran", "seconds": 3.0, "cpu_seconds": 3.5},
              "30_refine": {"status": "ran", "seconds": 2.5, "cpu_seconds": 2.0},
              "40_fuse": {"status": "ran", "seconds": 1.5, "cpu_seconds": 2.5},
              "50_export": {"status": "ran", "seconds": 9.0, "cpu_seconds": 9.0}}
    rt = realtime_summary(stages, {"frames": 300, "rate_hz": 30.0})
    assert rt["stages"] == list(MAPPING_STAGES) and rt["complete"]
    assert rt["seconds"] == pytest.approx(9.0) and rt["cpu_seconds"] == pytest.approx(11.0)
    assert rt["recording_seconds"] == pytest.approx(10.0) and rt["realtime_factor"] == pytest.approx(0.9)
    assert rt["ms_per_frame"] == pytest.approx(30.0)
    stages["40_fuse"]["status"] = "cached"  # a resumed run: only what ran now counts, and says so
    rt = realtime_summary(stages, {"frames": 300, "rate_hz": 30.0})
    assert not rt["complete"] and rt["seconds"] == pytest.approx(7.5)
    assert realtime_summary(stages, {"frames": 300}) is None


def test_passive_openmp_unless_the_user_chose():
    import os
    import subprocess
    import sys

    code = ("import os; from lowlight_mapper.pipeline import passive_openmp; passive_openmp(); "
            "print(os.environ.get('OMP_WAIT_POLICY'))")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "PASSIVE"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ACTIVE"
