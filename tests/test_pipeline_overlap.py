"""Enhance and track run concurrently (track reads each enhanced frame as it is written).

Fast tests use small stand-in stages with the real names that write and read a real FrameStore
through the real :class:`LiveFrameStore`; one test runs the real enhance and track stages on a
tiny synthetic bag and compares the trajectory byte for byte with the sequential run.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lowlight_mapper.errors import InputError, StageError
from lowlight_mapper.io.framestore import FrameStore, LiveFrameStore
from lowlight_mapper.pipeline import Stage, realtime_summary, run_pipeline
from lowlight_mapper.run import RunDir


@pytest.fixture(autouse=True)
def overlap_on(monkeypatch):
    """The overlap is opt-in (off by default): these tests run with it switched on by the environment."""
    monkeypatch.setenv("LOWLIGHT_MAPPER_OVERLAP", "1")

HERE = Path(__file__).resolve().parent


# --------------------------------------------------------------------------------------------
# LiveFrameStore on its own
# --------------------------------------------------------------------------------------------


def _grey(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, (12, 16), dtype=np.uint8)


def test_live_store_reads_frames_while_they_are_written(tmp_path):
    live = LiveFrameStore(tmp_path / "fs")
    written = [0, 1, 2, 4, 5]  # frame 3 is skipped by the writer

    def writer():
        with FrameStore(tmp_path / "fs", color="none", live=live) as fs:
            for i in written:
                time.sleep(0.02)
                fs.write(i, 0.1 * i, _grey(i))
        # the folder may be renamed before the reader is done: it reads through an open descriptor
        os.replace(tmp_path / "fs", tmp_path / "moved")
        live.finish()

    th = threading.Thread(target=writer)
    th.start()
    got = {}
    for i in range(7):
        if i in live:
            got[i] = live.grey(i)
    th.join()
    assert sorted(got) == written
    for i in written:
        assert np.array_equal(got[i], _grey(i))
    assert live.waits > 0  # the reader was ahead of the writer and waited
    assert live.index == {i: pytest.approx(0.1 * i) for i in written} and len(live) == 5
    with pytest.raises(InputError, match="frame 3 is not in"):
        live.grey(3)
    # what the reader got is what the store holds once complete
    fs = FrameStore(tmp_path / "moved")
    assert all(np.array_equal(fs.grey(i), got[i]) for i in written)
    live.close()


def test_live_store_writer_failure_and_reader_cancel(tmp_path):
    live = LiveFrameStore(tmp_path / "fs")
    with FrameStore(tmp_path / "fs", color="none", live=live) as fs:
        fs.write(0, 0.0, _grey(0))
        assert 0 in live
        live.fail(RuntimeError("enhancer broke"))
    with pytest.raises(StageError, match="enhancer broke"):
        _ = 1 in live
    with pytest.raises(StageError, match="enhancer broke"):
        live.index
    live.close()

    live = LiveFrameStore(tmp_path / "fs2")
    with FrameStore(tmp_path / "fs2", color="none", live=live) as fs:
        fs.write(0, 0.0, _grey(0))
        live.cancel("track failed")
        with pytest.raises(StageError, match="stopped: track failed"):
            fs.write(1, 0.1, _grey(1))
    live.close()


# --------------------------------------------------------------------------------------------
# stand-in stages that stream through a FrameStore
# --------------------------------------------------------------------------------------------


def _log_call(name: str) -> None:
    calls = os.environ.get("FAKE_CALLS")
    if calls:
        with open(calls, "a") as f:
            f.write(name + "\n")


def _values(path: Path) -> list[float]:
    return [float(x) for x in path.read_text().split()]


def s_read(ctx, out: Path) -> dict:
    _log_call("00_read")
    vals = _values(ctx.recording)
    (out / "info.json").write_text(json.dumps({"frames": len(vals), "rate_hz": 30.0, "streams": ["color", "depth"],
                                               "groundtruth": False}))
    return {"frames": len(vals)}


def s_enhance(ctx, out: Path) -> dict:
    _log_call("10_enhance")
    fail_at = int(os.environ.get("FAKE_ENHANCE_FAIL_AT", "-1"))
    sleep = float(os.environ.get("FAKE_ENHANCE_SLEEP", "0.005"))
    g = ctx.recipe.enhance.gamma
    with FrameStore(out / "frames", color="none", live=ctx.live.get("10_enhance")) as fs:
        for i, v in enumerate(_values(ctx.recording)):
            if i == fail_at:
                raise RuntimeError("fake enhancer failure")
            img = np.full((6, 8), int(255 * v ** g) % 256, np.uint8)
            img[0, 0] = i % 256
            fs.write(i, i / 30.0, img)
            time.sleep(sleep)
    return {"gamma": g}


def s_track(ctx, out: Path) -> dict:
    _log_call("20_track")
    frames = ctx.live.get("10_enhance") or FrameStore(ctx.dir("10_enhance") / "frames")
    fail_at = int(os.environ.get("FAKE_TRACK_FAIL_AT", "-1"))
    sleep = float(os.environ.get("FAKE_TRACK_SLEEP", "0.0"))
    step = ctx.recipe.track.max_corners / 1000.0
    x = 0.0
    with open(out / "trajectory.tum", "w") as f:
        for i in range(len(_values(ctx.recording))):
            if i == fail_at:
                raise RuntimeError("fake tracker failure")
            if i not in frames:
                raise InputError(frames.root, f"enhanced frame {i} missing")
            g = frames.grey(i)
            x += float(g[1:].mean()) * step
            f.write(f"{i / 30.0:.6f} {x:.9f} 0 0 0 0 0 1\n")
            f.flush()
            time.sleep(sleep)
    return {"poses": len(_values(ctx.recording))}


def s_refine(ctx, out: Path) -> dict:
    _log_call("30_refine")
    rows = (ctx.dir("20_track") / "trajectory.tum").read_text()
    (out / "trajectory.tum").write_text(rows)
    (out / "sparse").mkdir()
    (out / "sparse" / "points3D.txt").write_text(f"{len(rows.splitlines())} points\n")
    return {}


def s_fuse(ctx, out: Path) -> dict:
    _log_call("40_fuse")
    n = len((ctx.dir("30_refine") / "trajectory.tum").read_text().splitlines())
    (out / "mesh.ply").write_text(f"ply fake frames={n}\n")
    return {}


def _live(ctx):
    return LiveFrameStore(ctx.dir("10_enhance") / "frames")


def streaming_stages() -> list[Stage]:
    return [
        Stage("00_read", ("reader", "camera"), (), s_read, version=1),
        Stage("10_enhance", ("enhance",), ("00_read",), s_enhance, version=1, streams_to="20_track", live=_live),
        Stage("20_track", ("track",), ("00_read", "10_enhance"), s_track, version=1),
        Stage("30_refine", ("refine",), ("20_track",), s_refine, version=1),
        Stage("40_fuse", ("fuse",), ("30_refine",), s_fuse, version=1),
    ]


ALL = ["00_read", "10_enhance", "20_track", "30_refine", "40_fuse"]
OUTPUTS = ["10_enhance/frames/grey.u8", "10_enhance/frames/index.csv", "20_track/trajectory.tum", "mesh.ply"]


def _digests(root: Path) -> dict[str, str]:
    return {f: hashlib.sha256((root / f).read_bytes()).hexdigest() for f in OUTPUTS}


@pytest.fixture
def recording(tmp_path) -> Path:
    p = tmp_path / "rec.txt"
    p.write_text("\n".join(f"{0.05 + 0.013 * i:.3f}" for i in range(60)) + "\n")
    return p


def _take(calls: Path) -> list[str]:
    """The stages that ran since the last call, in stage order (overlapped ones start in either order)."""
    out = calls.read_text().split() if calls.exists() else []
    calls.unlink(missing_ok=True)
    return sorted(out)


def _no_leftovers(run: Path) -> None:
    assert not list(run.glob(".*.tmp-*")) and not list(run.glob(".*.old-*"))


def test_overlap_same_outputs_keys_and_honest_timing(tmp_path, recording, calls):
    seq = run_pipeline(recording, None, tmp_path / "seq", stages=streaming_stages(), report=False, overlap=False)
    assert _take(calls) == ALL
    ov = run_pipeline(recording, None, tmp_path / "ov", stages=streaming_stages(), report=False, overlap=True)
    assert _take(calls) == ALL
    assert _digests(tmp_path / "ov") == _digests(tmp_path / "seq")
    for n in ALL:  # same cache keys: a run dir made one way is up to date for the other
        assert ov["stages"][n]["key"] == seq["stages"][n]["key"]
    m = json.loads((tmp_path / "ov" / "manifest.json").read_text())["stages"]
    assert m["10_enhance"]["status"] == m["20_track"]["status"] == "done"
    assert m["10_enhance"]["overlapped_with"] == "20_track" and m["20_track"]["overlapped_with"] == "10_enhance"
    assert "overlapped_with" not in json.loads((tmp_path / "seq" / "manifest.json").read_text())["stages"]["20_track"]
    st = ov["stages"]
    # the two spans overlap and track ends after enhance (it reads enhance's last frame)
    (e0, e1), (t0, t1) = st["10_enhance"]["span_s"], st["20_track"]["span_s"]
    assert t0 < e1 and e1 <= t1
    rt = ov["realtime"]
    assert rt["measured"] == "span" and rt["overlapped"] == [["10_enhance", "20_track"]]
    assert rt["seconds"] < rt["stage_seconds_sum"]
    # spans and the figure are stored rounded to 1 ms: allow the roundings (2 ms failed once on a loaded machine)
    assert rt["seconds"] == pytest.approx(st["40_fuse"]["span_s"][1] - e0, abs=5e-3)
    assert seq["realtime"]["overlapped"] == [] and seq["realtime"]["seconds"] <= seq["realtime"]["stage_seconds_sum"] + 0.1
    _no_leftovers(tmp_path / "ov")
    # rerun: all cached; a run dir made with overlap resumes without it and the other way round
    again = run_pipeline(recording, None, tmp_path / "ov", stages=streaming_stages(), report=False, overlap=False)
    assert _take(calls) == [] and all(again["stages"][n]["status"] == "cached" for n in ALL)
    assert again["realtime"] is None


def test_overlap_only_when_both_must_run(tmp_path, recording, calls, monkeypatch):
    run = tmp_path / "run"
    run_pipeline(recording, None, run, stages=streaming_stages(), report=False)
    _take(calls)
    # track changed: enhance is cached, track reads the complete store (no live reader)
    s = run_pipeline(recording, None, run, overrides=["track.max_corners=900"], stages=streaming_stages(),
                     report=False)
    assert _take(calls) == ["20_track", "30_refine", "40_fuse"]
    assert "overlapped_with" not in s["stages"]["20_track"]
    # enhance forced with an unchanged key: track is up to date and does not run
    s = run_pipeline(recording, None, run, overrides=["track.max_corners=900"], force=["enhance"],
                     stages=streaming_stages(), report=False)
    assert _take(calls) == ["10_enhance"] and s["stages"]["20_track"]["status"] == "cached"
    # --only track: just track
    run_pipeline(recording, None, run, only="track", force=["track"], stages=streaming_stages(), report=False)
    assert _take(calls) == ["20_track"]
    # --from enhance with overlap: both run together, then the rest
    s = run_pipeline(recording, None, run, from_stage="enhance", stages=streaming_stages(), report=False)
    assert _take(calls) == ALL[1:] and s["stages"]["20_track"].get("overlapped_with") == "10_enhance"
    # the environment switch turns it off
    monkeypatch.setenv("LOWLIGHT_MAPPER_OVERLAP", "0")
    s = run_pipeline(recording, None, run, from_stage="enhance", stages=streaming_stages(), report=False)
    assert "overlapped_with" not in s["stages"]["20_track"]


def test_failing_enhancer_fails_both_cleanly(tmp_path, recording, calls, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setenv("FAKE_ENHANCE_FAIL_AT", "20")
    with pytest.raises(RuntimeError, match="fake enhancer failure"):  # the cause, not track's consequence
        run_pipeline(recording, None, run, stages=streaming_stages(), report=False)
    assert not (run / "10_enhance").exists() and not (run / "20_track").exists()
    _no_leftovers(run)
    m = json.loads((run / "manifest.json").read_text())["stages"]
    assert m["10_enhance"]["status"] == "failed" and "fake enhancer failure" in m["10_enhance"]["error"]
    assert m["20_track"]["status"] == "failed" and "fake enhancer failure" in m["20_track"]["error"]
    # enhance fails after its last frame (e.g. writing its csv): track has read everything, and still
    # is not kept without enhance
    monkeypatch.setenv("FAKE_ENHANCE_FAIL_AT", "-1")

    def late_failure(ctx, out):
        s_enhance(ctx, out)
        time.sleep(0.2)
        raise RuntimeError("late enhancer failure")

    stages = streaming_stages()
    stages[1] = Stage("10_enhance", ("enhance",), ("00_read",), late_failure, version=1, streams_to="20_track",
                      live=_live)
    with pytest.raises(RuntimeError, match="late enhancer failure"):
        run_pipeline(recording, None, run, stages=stages, report=False)
    assert not (run / "10_enhance").exists() and not (run / "20_track").exists()
    _no_leftovers(run)
    _take(calls)
    run_pipeline(recording, None, run, stages=streaming_stages(), report=False)
    assert _take(calls) == ALL[1:]


def test_failing_tracker_stops_enhance(tmp_path, recording, calls, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setenv("FAKE_TRACK_FAIL_AT", "5")
    monkeypatch.setenv("FAKE_ENHANCE_SLEEP", "0.02")  # 60 frames = 1.2 s: stopped long before the end
    with pytest.raises(RuntimeError, match="fake tracker failure"):
        run_pipeline(recording, None, run, stages=streaming_stages(), report=False)
    assert not (run / "10_enhance").exists() and not (run / "20_track").exists()
    _no_leftovers(run)
    m = json.loads((run / "manifest.json").read_text())["stages"]
    assert m["20_track"]["status"] == "failed" and "fake tracker failure" in m["20_track"]["error"]
    assert m["10_enhance"]["status"] == "failed" and "stopped: 20_track failed" in m["10_enhance"]["error"]


SCRIPT = """
import sys
sys.path.insert(0, {here!r})
from test_pipeline_overlap import streaming_stages
from lowlight_mapper.pipeline import run_pipeline
run_pipeline(sys.argv[1], None, sys.argv[2], stages=streaming_stages(), report=False)
"""


@pytest.mark.parametrize("when", ["both running", "enhance done"])
def test_sigkill_during_overlap_then_resume(tmp_path, recording, calls, when):
    script = tmp_path / "fake_run.py"
    script.write_text(SCRIPT.format(here=str(HERE)))
    ref = tmp_path / "ref"
    subprocess.run([sys.executable, str(script), str(recording), str(ref)], check=True, timeout=120)
    _take(calls)
    run = tmp_path / "run"
    # "enhance done": track is slow, so the kill lands after enhance's folder is in place
    env = dict(os.environ, FAKE_ENHANCE_SLEEP="0.02", FAKE_TRACK_SLEEP="0.02" if when == "both running" else "0.05")
    proc = subprocess.Popen([sys.executable, str(script), str(recording), str(run)], env=env)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            if when == "both running":
                ok = run.exists() and list(run.glob(".10_enhance.tmp-*")) and list(run.glob(".20_track.tmp-*/*"))
            else:
                ok = (run / "10_enhance" / ".stage.json").is_file()
            if ok:
                break
            time.sleep(0.01)
        assert ok, "the stages never got there"
        time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "20_track").exists()
    m = json.loads((run / "manifest.json").read_text())["stages"]
    assert m["20_track"]["status"] == "running"
    assert (m["10_enhance"]["status"] == "done") == (when == "enhance done")
    _take(calls)
    subprocess.run([sys.executable, str(script), str(recording), str(run)], check=True, timeout=120)
    after = _take(calls)
    assert after == (ALL[1:] if when == "both running" else ALL[2:])
    _no_leftovers(run)
    assert _digests(run) == _digests(ref)


def test_realtime_summary_span_and_sum():
    stages = {"10_enhance": {"status": "ran", "seconds": 5.0, "cpu_seconds": 8.0, "span_s": [1.0, 6.0],
                             "cpu_span_s": [2.0, 10.0], "overlapped_with": "20_track"},
              "20_track": {"status": "ran", "seconds": 6.0, "cpu_seconds": 9.0, "span_s": [1.0, 7.0],
                           "cpu_span_s": [2.0, 11.0], "overlapped_with": "10_enhance"},
              "30_refine": {"status": "ran", "seconds": 2.0, "cpu_seconds": 2.5, "span_s": [7.0, 9.0],
                            "cpu_span_s": [11.0, 13.5]},
              "40_fuse": {"status": "ran", "seconds": 3.0, "cpu_seconds": 4.0, "span_s": [9.0, 12.0],
                          "cpu_span_s": [13.5, 17.5]}}
    rt = realtime_summary(stages, {"frames": 300, "rate_hz": 30.0})
    assert rt["measured"] == "span" and rt["seconds"] == pytest.approx(11.0)
    assert rt["cpu_seconds"] == pytest.approx(15.5) and rt["stage_seconds_sum"] == pytest.approx(16.0)
    assert rt["realtime_factor"] == pytest.approx(1.1) and rt["overlapped"] == [["10_enhance", "20_track"]]


# --------------------------------------------------------------------------------------------
# the real stages on a tiny synthetic bag
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory) -> Path:
    from lowlight_mapper.synth.generate import generate

    p = tmp_path_factory.mktemp("site") / "site.bag"
    generate(p, frames=40, seed=1, fmt="bag", width=160, height=120, shadow_size=64, overwrite=True)
    return p


def test_real_enhance_and_track_overlapped_bit_identical(tiny_bag, tmp_path, monkeypatch):
    from lowlight_mapper.pipeline import STAGES

    stages = STAGES[:3]
    seq = run_pipeline(tiny_bag, "synthetic_site", tmp_path / "seq", stages=stages, report=False, overlap=False)
    ov = run_pipeline(tiny_bag, "synthetic_site", tmp_path / "ov", stages=stages, report=False, overlap=True)
    assert ov["stages"]["20_track"].get("overlapped_with") == "10_enhance"
    a, b = (np.load(tmp_path / d / "20_track" / "tracks.npz") for d in ("seq", "ov"))
    assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)
    for rel in ("10_enhance/frames/grey.u8", "10_enhance/frames/index.csv", "10_enhance/brightness.csv",
                "20_track/trajectory.tum", "20_track/keyframes.txt", "20_track/frames.csv"):
        a, b = (tmp_path / "seq" / rel).read_bytes(), (tmp_path / "ov" / rel).read_bytes()
        if rel.endswith(".csv") and "index" not in rel:  # their last column is a time in ms
            a, b = (b"\n".join(ln.rsplit(b",", 1)[0] for ln in x.splitlines()) for x in (a, b))
        assert a == b, rel
    lines = (tmp_path / "ov" / "20_track" / "trajectory.tum").read_text().splitlines()
    n_pose = sum(1 for ln in lines if ln.strip() and not ln.startswith("#"))
    assert n_pose >= 30  # the tiny site is tracked, not an empty trajectory compared with another

    # a real enhancer that breaks on its third batch: both stages fail, nothing is left
    import lowlight_mapper.enhance.api as api

    real = api.get_enhancer

    def breaking(cfg):
        enh = real(cfg)
        orig, count = enh.enhance_grey_batch, [0]

        def batch(*a, **k):
            count[0] += 1
            if count[0] == 3:
                raise RuntimeError("enhancer exploded")
            return orig(*a, **k)

        enh.enhance_grey_batch = batch
        return enh

    monkeypatch.setattr(api, "get_enhancer", breaking)
    run = tmp_path / "broken"
    with pytest.raises(RuntimeError, match="enhancer exploded"):
        run_pipeline(tiny_bag, "synthetic_site", run, stages=stages, report=False, overlap=True)
    assert not (run / "10_enhance").exists() and not (run / "20_track").exists()
    _no_leftovers(run)
    m = RunDir(run).manifest()["stages"]
    assert m["10_enhance"]["status"] == m["20_track"]["status"] == "failed"
