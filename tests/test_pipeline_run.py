"""Run machinery of the pipeline with small fake stages: cache keys, resume after SIGKILL, --from/--only/--force.

The fake stages have the real stage names and write the files the top level publishes, so
everything but the stage bodies is the real code. The recording is a text file of numbers.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lowlight_mapper.errors import ConfigError, InputError, StageError
from lowlight_mapper.pipeline import Stage, resolve_stage, run_pipeline
from lowlight_mapper.run import RunDir, digest_path

HERE = Path(__file__).resolve().parent


def _log_call(name: str) -> None:
    calls = os.environ.get("FAKE_CALLS")
    if calls:
        with open(calls, "a") as f:
            f.write(name + "\n")


def _maybe_slow(name: str, i: int) -> None:
    if os.environ.get("FAKE_SLOW_STAGE") == name:
        time.sleep(float(os.environ.get("FAKE_SLEEP", "0.05")))


def _values(path: Path) -> list[float]:
    return [float(x) for x in path.read_text().split()]


def f_read(ctx, out: Path) -> dict:
    _log_call("00_read")
    vals = _values(ctx.recording)
    streams = ["grey"] if os.environ.get("FAKE_MONO") else ["color", "depth"]
    (out / "info.json").write_text(json.dumps({"frames": len(vals), "streams": streams, "groundtruth": False}))
    return {"frames": len(vals)}


def f_enhance(ctx, out: Path) -> dict:
    _log_call("10_enhance")
    g = ctx.recipe.enhance.gamma
    (out / "frames").mkdir()
    for i, v in enumerate(_values(ctx.recording)):
        (out / "frames" / f"{i:06d}.txt").write_text(f"{v ** g:.9f}\n")
        _maybe_slow("10_enhance", i)
    return {"gamma": g}


def f_track(ctx, out: Path) -> dict:
    _log_call("20_track")
    frames = sorted((ctx.dir("10_enhance") / "frames").glob("*.txt"))
    step = ctx.recipe.track.max_corners / 1000.0
    with open(out / "trajectory.tum", "w") as f:
        x = 0.0
        for i, p in enumerate(frames):
            x += float(p.read_text()) * step
            f.write(f"{i * 0.1:.6f} {x:.9f} 0 0 0 0 0 1\n")
            f.flush()
            _maybe_slow("20_track", i)
    return {"poses": len(frames)}


def f_refine(ctx, out: Path) -> dict:
    _log_call("30_refine")
    lines = (ctx.dir("20_track") / "trajectory.tum").read_text().splitlines()
    s = 1.0 + ctx.recipe.refine.max_iterations / 1000.0
    rows = []
    for ln in lines:
        t, x, *rest = ln.split()
        rows.append(" ".join([t, f"{float(x) * s:.9f}", *rest]))
    (out / "trajectory.tum").write_text("\n".join(rows) + "\n")
    (out / "sparse").mkdir()
    (out / "sparse" / "points3D.txt").write_text(f"{len(rows)} points\n")
    return {"poses": len(rows)}


def f_fuse(ctx, out: Path) -> dict:
    _log_call("40_fuse")
    n = len((ctx.dir("30_refine") / "trajectory.tum").read_text().splitlines())
    (out / "mesh.ply").write_text(f"ply fake voxel={ctx.recipe.fuse.voxel_size} frames={n}\n")
    return {"triangles": n}


def f_export(ctx, out: Path) -> dict:
    _log_call("50_export")
    (out / "mesh.ply").write_bytes((ctx.dir("40_fuse") / "mesh.ply").read_bytes())
    (out / "mesh.glb").write_bytes(b"glTF" + (ctx.dir("40_fuse") / "mesh.ply").read_bytes())
    (out / "trajectory.tum").write_bytes((ctx.dir("30_refine") / "trajectory.tum").read_bytes())
    import shutil

    shutil.copytree(ctx.dir("30_refine") / "sparse", out / "sparse")
    return {}


def f_fail(ctx, out: Path) -> dict:
    (out / "partial.txt").write_text("half")
    raise RuntimeError("fake stage failure")


def fake_stages(fail: str | None = None) -> list[Stage]:
    body = {"00_read": f_read, "10_enhance": f_enhance, "20_track": f_track, "30_refine": f_refine,
            "40_fuse": f_fuse, "50_export": f_export}
    if fail:
        body[fail] = f_fail
    spec = [("00_read", ("reader", "camera"), ()), ("10_enhance", ("enhance",), ("00_read",)),
            ("20_track", ("track",), ("00_read", "10_enhance")), ("30_refine", ("refine",), ("20_track",)),
            ("40_fuse", ("fuse",), ("30_refine",)), ("50_export", ("export",), ("30_refine", "40_fuse"))]
    from lowlight_mapper.pipeline import _applies_fuse

    applies = {"40_fuse": _applies_fuse, "50_export": _applies_fuse}  # as the real stage list: mesh needs depth
    return [Stage(n, sec, needs, body[n], version=1, applies=applies.get(n)) for n, sec, needs in spec]


OUTPUTS = ["trajectory.tum", "mesh.ply", "mesh.glb", "sparse/points3D.txt"]


def _digests(root: Path) -> dict[str, str]:
    return {f: hashlib.sha256((root / f).read_bytes()).hexdigest() for f in OUTPUTS}


@pytest.fixture
def recording(tmp_path) -> Path:
    p = tmp_path / "rec.txt"
    p.write_text("\n".join(f"{0.05 + 0.01 * i:.3f}" for i in range(40)) + "\n")
    return p


def _take(calls: Path) -> list[str]:
    out = calls.read_text().split() if calls.exists() else []
    calls.unlink(missing_ok=True)
    return out


ALL = ["00_read", "10_enhance", "20_track", "30_refine", "40_fuse", "50_export"]


def test_cached_rerun_and_changed_parameter(tmp_path, recording, calls):
    run = tmp_path / "run"
    mtime = recording.stat().st_mtime_ns
    digest = digest_path(recording)
    s1 = run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    assert _take(calls) == ALL
    assert all(s1["stages"][n]["status"] == "ran" for n in ALL)
    d1 = _digests(run)
    # top level holds what users look for; recipe saved; the recording untouched
    for f in ("trajectory.tum", "mesh.ply", "mesh.glb", "sparse", "recipe.yaml", "manifest.json"):
        assert (run / f).exists(), f
    assert recording.stat().st_mtime_ns == mtime and digest_path(recording) == digest

    s2 = run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    assert _take(calls) == []
    assert all(s2["stages"][n]["status"] == "cached" for n in ALL)
    assert _digests(run) == d1

    # a parameter of refine: refine and what reads it rerun, not read/enhance/track
    keys_before = {n: RunDir(run).completed_key(n) for n in ALL}
    run_pipeline(recording, None, run, overrides=["refine.max_iterations=7"], stages=fake_stages(), report=False)
    assert _take(calls) == ["30_refine", "40_fuse", "50_export"]
    keys_after = {n: RunDir(run).completed_key(n) for n in ALL}
    for n in ALL[:3]:
        assert keys_after[n] == keys_before[n]
    for n in ALL[3:]:
        assert keys_after[n] != keys_before[n]
    assert _digests(run)["trajectory.tum"] != d1["trajectory.tum"]

    # back to the old value: recomputed (the folder holds one version), same bytes as the first run
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    assert _take(calls) == ["30_refine", "40_fuse", "50_export"]
    assert _digests(run) == d1

    # a parameter of fuse only touches fuse and export
    run_pipeline(recording, None, run, overrides=["fuse.voxel_size=0.05"], stages=fake_stages(), report=False)
    assert _take(calls) == ["40_fuse", "50_export"]
    assert "voxel=0.05" in (run / "mesh.ply").read_text()
    assert recording.stat().st_mtime_ns == mtime and digest_path(recording) == digest


def test_changed_recording_reruns_everything(tmp_path, recording, calls):
    run = tmp_path / "run"
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    _take(calls)
    recording.write_text(recording.read_text() + "0.9\n")
    s = run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    assert _take(calls) == ALL
    assert s["stages"]["00_read"]["outputs"]["frames"] == 41


def test_cache_keys_depend_on_name_version_config_inputs():
    k = RunDir.stage_key("20_track", 1, {"track": {"a": 1}}, {"10_enhance": "abc"})
    assert k == RunDir.stage_key("20_track", 1, {"track": {"a": 1}}, {"10_enhance": "abc"})
    assert k != RunDir.stage_key("20_track", 2, {"track": {"a": 1}}, {"10_enhance": "abc"})
    assert k != RunDir.stage_key("20_track", 1, {"track": {"a": 2}}, {"10_enhance": "abc"})
    assert k != RunDir.stage_key("20_track", 1, {"track": {"a": 1}}, {"10_enhance": "abd"})
    assert k != RunDir.stage_key("30_refine", 1, {"track": {"a": 1}}, {"10_enhance": "abc"})
    # dict order does not matter
    assert RunDir.stage_key("x", 1, {"a": 1, "b": 2}, {}) == RunDir.stage_key("x", 1, {"b": 2, "a": 1}, {})


def test_version_bump_reruns_stage(tmp_path, recording, calls):
    run = tmp_path / "run"
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    _take(calls)
    stages = fake_stages()
    stages[2] = Stage("20_track", ("track",), ("00_read", "10_enhance"), f_track, version=2)
    run_pipeline(recording, None, run, stages=stages, report=False)
    assert _take(calls) == ["20_track", "30_refine", "40_fuse", "50_export"]


def test_from_only_force(tmp_path, recording, calls):
    run = tmp_path / "run"
    st = fake_stages()
    with pytest.raises(StageError, match="has not run"):
        run_pipeline(recording, None, run, only="fuse", stages=st, report=False)
    run_pipeline(recording, None, run, stages=st, report=False)
    _take(calls)
    run_pipeline(recording, None, run, from_stage="refine", stages=st, report=False)
    assert _take(calls) == ["30_refine", "40_fuse", "50_export"]
    run_pipeline(recording, None, run, force=["track"], stages=st, report=False)
    # same inputs and config: the stages after it keep their keys and are not rerun
    assert _take(calls) == ["20_track"]
    run_pipeline(recording, None, run, only="40_fuse", force=["40"], stages=st, report=False)
    assert _take(calls) == ["40_fuse"]
    # --only with a changed parameter runs just that stage
    run_pipeline(recording, None, run, only="fuse", overrides=["fuse.voxel_size=0.04"], stages=st, report=False)
    assert _take(calls) == ["40_fuse"]
    # the stale export no longer feeds the top level: the mesh is fuse's new one, the glb is gone
    assert "voxel=0.04" in (run / "mesh.ply").read_text() and not (run / "mesh.glb").exists()
    with pytest.raises(ConfigError, match="unknown stage"):
        run_pipeline(recording, None, run, only="nosuch", stages=st, report=False)
    assert resolve_stage("track") == "20_track" and resolve_stage("60") == "60_evaluate"


def test_failed_stage_leaves_no_folder(tmp_path, recording, calls):
    run = tmp_path / "run"
    with pytest.raises(RuntimeError, match="fake stage failure"):
        run_pipeline(recording, None, run, stages=fake_stages(fail="30_refine"), report=False)
    assert (run / "20_track" / ".stage.json").is_file()
    assert not (run / "30_refine").exists()
    assert not list(run.glob(".30_refine.tmp-*"))
    m = json.loads((run / "manifest.json").read_text())
    assert m["stages"]["30_refine"]["status"] == "failed"
    assert "fake stage failure" in m["stages"]["30_refine"]["error"]
    _take(calls)
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    assert _take(calls) == ["30_refine", "40_fuse", "50_export"]


def test_bad_inputs(tmp_path, recording):
    with pytest.raises(InputError, match="no such recording"):
        run_pipeline(tmp_path / "missing.bag", None, tmp_path / "run", stages=fake_stages(), report=False)
    with pytest.raises(ConfigError, match="unknown key"):
        run_pipeline(recording, None, tmp_path / "run", overrides=["fuse.nosuch=1"], stages=fake_stages())
    folder = tmp_path / "rec_folder"
    folder.mkdir()
    with pytest.raises(InputError, match="inside the recording"):
        run_pipeline(folder, None, folder / "run", stages=fake_stages(), report=False)


def test_second_run_on_same_dir_is_refused(tmp_path, recording):
    run = RunDir(tmp_path / "run")
    with run.lock():
        with pytest.raises(StageError, match="another run"):
            run_pipeline(recording, None, tmp_path / "run", stages=fake_stages(), report=False)


SCRIPT = """
import sys
sys.path.insert(0, {here!r})
from test_pipeline_run import fake_stages
from lowlight_mapper.pipeline import run_pipeline
run_pipeline(sys.argv[1], None, sys.argv[2], stages=fake_stages(), report=False)
"""


def _script(tmp_path: Path) -> Path:
    p = tmp_path / "fake_run.py"
    p.write_text(SCRIPT.format(here=str(HERE)))
    return p


@pytest.mark.parametrize("stage", ["10_enhance", "20_track"])
def test_sigkill_mid_stage_then_resume(tmp_path, recording, calls, stage):
    script = _script(tmp_path)
    ref = tmp_path / "ref"
    subprocess.run([sys.executable, str(script), str(recording), str(ref)], check=True, timeout=120)
    _take(calls)
    run = tmp_path / "run"
    env = dict(os.environ, FAKE_SLOW_STAGE=stage, FAKE_SLEEP="0.1")
    proc = subprocess.Popen([sys.executable, str(script), str(recording), str(run)], env=env)
    try:
        deadline = time.time() + 60
        tmp = None
        while time.time() < deadline:
            found = [p for p in run.glob(f".{stage}.tmp-*") if any(p.rglob("*"))] if run.exists() else []
            if found:
                tmp = found[0]
                break
            time.sleep(0.02)
        assert tmp is not None, "the stage never started"
        time.sleep(0.3)  # in the middle of writing
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # the half-written folder is only under its temporary name; nothing looks complete
    assert tmp.exists() and not (run / stage).exists()
    assert not (run / "trajectory.tum").exists()
    m = json.loads((run / "manifest.json").read_text())
    assert m["stages"][stage]["status"] == "running"
    before = _take(calls)
    assert before[-1] == stage
    subprocess.run([sys.executable, str(script), str(recording), str(run)], check=True, timeout=120)
    after = _take(calls)
    assert after == ALL[ALL.index(stage):], "completed stages must be skipped, the killed one rerun"
    assert not list(run.glob(".*.tmp-*")) and not list(run.glob(".*.old-*"))
    assert _digests(run) == _digests(ref)
    assert json.loads((run / "manifest.json").read_text())["stages"][stage]["status"] == "done"


def test_interrupted_swap_is_repaired(tmp_path, recording, calls):
    """Killed between moving the old stage folder aside and moving the new one in."""
    run = tmp_path / "run"
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    _take(calls)
    os.replace(run / "40_fuse", run / ".40_fuse.old-999999")
    (run / ".40_fuse.tmp-999999").mkdir()
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    assert _take(calls) == []  # the old complete folder was restored and is up to date
    assert not list(run.glob(".40_fuse.*"))


def test_dry_run_says_what_would_run_and_why(tmp_path, recording, calls):
    run = tmp_path / "run"
    fresh = run_pipeline(recording, None, run, stages=fake_stages(), dry_run=True)
    assert [r["status"] for r in fresh["plan"]][:1] == ["will run"] and fresh["plan"][0]["why"] == "not run yet"
    assert not (run / "00_read").exists() and _take(calls) == []
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    _take(calls)
    manifest = (run / "manifest.json").read_text()
    p = run_pipeline(recording, None, run, overrides=["refine.max_iterations=7"], stages=fake_stages(), dry_run=True)
    by = {r["stage"]: r for r in p["plan"]}
    assert [by[n]["status"] for n in ALL] == ["up to date"] * 3 + ["will run"] * 3
    from lowlight_mapper.refine.config import RefineConfig

    assert f"refine.max_iterations: {RefineConfig().max_iterations} -> 7" in by["30_refine"]["why"]
    assert by["40_fuse"]["why"] == "input 30_refine changed"
    assert _take(calls) == [] and (run / "manifest.json").read_text() == manifest
    p = run_pipeline(recording, None, run, force=["track"], stages=fake_stages(), dry_run=True)
    assert {r["stage"]: r["why"] for r in p["plan"]}["20_track"] == "forced"


def test_no_depth_no_mesh_and_stale_mesh_removed(tmp_path, recording, calls, monkeypatch):
    run = tmp_path / "run"
    run_pipeline(recording, None, run, stages=fake_stages(), report=False)
    assert (run / "mesh.ply").is_file()
    _take(calls)
    # the same folder, now a recording without depth: read reruns (its info changed), no fuse/export
    monkeypatch.setenv("FAKE_MONO", "1")
    s = run_pipeline(recording, None, run, force=["read"], stages=fake_stages(), report=False)
    assert _take(calls) == ["00_read"]  # enhance ... refine keep their keys (read's config and inputs are unchanged)
    assert s["stages"]["40_fuse"]["status"] == "not applicable" and "no depth" in s["stages"]["40_fuse"]["reason"]
    assert s["stages"]["50_export"]["status"] == "not applicable"
    assert not (run / "mesh.ply").exists() and not (run / "mesh.glb").exists()
    assert s["files"]["trajectory.tum"]["from"] == "30_refine/trajectory.tum"
    assert s["files"]["sparse"]["from"] == "30_refine/sparse"
    m = json.loads((run / "manifest.json").read_text())
    assert m["stages"]["40_fuse"]["status"] == "not applicable"


def test_publish_twice_leaves_no_temporary_file(tmp_path):
    """Publishing a file already linked at the top level must not leave ``.NAME.tmp-PID`` behind (renaming a hard
    link onto the same file does nothing; every rerun then logged a half-written leftover)."""
    from lowlight_mapper.pipeline import publish

    src = tmp_path / "stage" / "trajectory.tum"
    src.parent.mkdir()
    src.write_text("0 0 0 0 0 0 0 1\n")
    dst = tmp_path / "trajectory.tum"
    assert publish(src, dst) and publish(src, dst)
    assert dst.read_text() == src.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stage", "trajectory.tum"]
    src2 = tmp_path / "stage" / "other.tum"
    src2.write_text("1 0 0 0 0 0 0 1\n")
    assert publish(src2, dst) and dst.read_text() == src2.read_text()  # a new source still replaces it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stage", "trajectory.tum"]
