"""Batch on a Dask LocalCluster (loopback): one run per recording, a broken one reported, rerun resumes."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest

from lowlight_mapper.batch import failed_row, run_batch, run_names, summary_csv, summary_html

HERE = Path(__file__).resolve().parent


def test_run_names_are_unique_and_safe():
    assert run_names(["/a/site.bag", "/b/site.bag", "/c/site", "/d/my scan.bag"]) == \
        ["site", "site-2", "site-3", "my_scan"]


def test_summary_files():
    rows = [{"name": "a", "status": "ok", "frames": 10, "ate_rmse_m": 0.0123, "mesh_mb": 1.5, "seconds": 3.0},
            failed_row("b", "/x/b.bag", Path("/out/b"), "InputError: /x/b.bag: truncated bag\nmore")]
    text = summary_csv(rows)
    got = list(csv.DictReader(text.splitlines()))
    assert [r["status"] for r in got] == ["ok", "failed"]
    assert got[0]["ate_rmse_m"] == "0.0123" and got[1]["error"] == "InputError: /x/b.bag: truncated bag"
    h = summary_html(rows)
    assert 'href="a/report.html"' in h and "truncated bag" in h and "1 of 2 recordings mapped" in h


@pytest.fixture
def fake_env(tmp_path, monkeypatch):
    # the worker processes import the fake stages from this folder
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.delenv("FAKE_CALLS", raising=False)
    good = tmp_path / "good.txt"
    good.write_text("\n".join(f"{0.1 + 0.01 * i:.2f}" for i in range(20)) + "\n")
    broken = tmp_path / "broken.txt"
    broken.write_text("0.1\nnot-a-number\n")
    return good, broken


def test_batch_on_local_cluster_with_a_broken_recording(tmp_path, fake_env):
    from test_pipeline_run import fake_stages

    good, broken = fake_env
    out = tmp_path / "batch"
    missing = tmp_path / "missing.bag"
    seen = []
    rows = run_batch([good, broken, missing], None, out, workers=2, stages=fake_stages(), on_result=seen.append,
                     cluster_kwargs={"host": "127.0.0.1"})
    assert [r["name"] for r in rows] == ["good", "broken", "missing"]
    assert len(seen) == 3
    by = {r["name"]: r for r in rows}
    assert by["good"]["status"] == "ok" and by["good"]["frames"] == 20
    assert by["good"]["stages_ran"] == 6 and by["good"]["mesh_mb"] is not None
    assert by["broken"]["status"] == "failed" and "not-a-number" in by["broken"]["error"]
    assert by["missing"]["status"] == "failed" and "no such recording" in by["missing"]["error"]
    assert (out / "good" / "trajectory.tum").is_file() and (out / "good" / "report.json").is_file()
    assert "batch run broken failed" in (out / "broken" / "log.txt").read_text()
    summary = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    assert [r["status"] for r in summary] == ["ok", "failed", "failed"]
    assert (out / "summary.html").read_text().count("<tr>") == 4
    traj = (out / "good" / "trajectory.tum").read_bytes()

    # rerun on an existing cluster (--scheduler ADDRESS): the good run is resumed from its cache
    # (nothing recomputed), the broken one fails again
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        rows2 = run_batch([good, broken, missing], None, out, scheduler=cluster.scheduler_address,
                          stages=fake_stages())
    by2 = {r["name"]: r for r in rows2}
    assert by2["good"]["status"] == "ok" and by2["good"]["stages_ran"] == 0 and by2["good"]["stages_cached"] == 6
    assert by2["broken"]["status"] == "failed"
    assert (out / "good" / "trajectory.tum").read_bytes() == traj
    report = json.loads((out / "good" / "report.json").read_text())
    assert all(s["status"] == "cached" for s in report["stages"].values())


def test_bad_recipe_fails_before_the_cluster_starts(tmp_path, fake_env):
    from lowlight_mapper.errors import ConfigError

    good, _ = fake_env
    with pytest.raises(ConfigError, match="unknown key"):
        run_batch([good], None, tmp_path / "b", overrides=["fuse.nope=1"])
    assert not (tmp_path / "b" / "good").exists()


@pytest.mark.slow
def test_batch_cli_real_pipeline(tmp_path, capsys):
    """`lowlight-mapper batch` on a real synthetic bag and a truncated copy of it."""
    from lowlight_mapper.cli import main
    from lowlight_mapper.synth.generate import generate

    good = generate(tmp_path / "in" / "site.bag", frames=30, seed=2, fmt="bag", width=320, height=240)
    broken = tmp_path / "in" / "cut.bag"
    data = good.read_bytes()
    broken.write_bytes(data[: len(data) // 2])
    out = tmp_path / "batch"
    rc = main(["-q", "batch", str(good), str(broken), "--recipe", "synthetic_site", "--out", str(out),
               "--workers", "2", "--set", "refine.threads=1"])
    text = capsys.readouterr().out
    assert rc == 1 and "1 of 2 mapped" in text and "FAILED  cut" in text
    rows = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    by = {r["name"]: r for r in rows}
    assert by["site"]["status"] == "ok" and int(by["site"]["frames"]) == 30
    assert float(by["site"]["ate_rmse_m"]) < 0.05 and float(by["site"]["mesh_mb"]) > 0
    assert by["cut"]["status"] == "failed" and "cut.bag" in by["cut"]["error"]
    assert (out / "site" / "report.html").is_file() and (out / "site" / "mesh.ply").is_file()
