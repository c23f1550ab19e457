"""Session 9 audit: what a user hit on real recordings and bad input, each through ``cli.main``.

The standard: one line naming the file and the problem, exit code 1 (130 for Ctrl-C), nothing
half-written, the input untouched. Tiny synthetic recordings made here; no shared data needed.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from lowlight_mapper.cli import main
from lowlight_mapper.geometry import Intrinsics
from lowlight_mapper.io.base import Frame
from lowlight_mapper.io.write import write_sequence

K = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)


@pytest.fixture(autouse=True)
def _fresh_cli_logging():
    yield  # the CLI binds its log handler to the stderr of the moment; pytest swaps stderr per test
    logging.getLogger("lowlight_mapper").handlers[:] = []


def _frames(n=4, depth=True):
    rng = np.random.default_rng(0)
    return [Frame(i, 10.0 + i / 30, K, color_u8=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
                  depth_m=np.full((24, 32), 1.5, np.float32) if depth else None) for i in range(n)]


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    logging.getLogger("lowlight_mapper").handlers[:] = []
    return rc, out, err


def one_line_error(capsys, argv, *needles, rc_want=1):
    rc, out, err = run_cli(capsys, *argv)
    assert rc == rc_want, (rc, out, err)
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error")]
    assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], err
    assert "Traceback" not in err and "unexpected" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _jpeg_folder(tmp_path: Path, n=5) -> Path:
    d = tmp_path / "photos"
    d.mkdir()
    rng = np.random.default_rng(1)
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (5, 5), 0)
        assert cv2.imwrite(str(d / f"img_{i}.jpg"), img)
    return d


# ---- a truncated JPEG among good ones --------------------------------------------------------------


def test_truncated_jpeg_is_refused_not_read_as_grey(tmp_path, capsys):
    """OpenCV decodes a JPEG cut short without an error (libjpeg fills the rest with grey)."""
    d = _jpeg_folder(tmp_path)
    victim = d / "img_2.jpg"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    assert cv2.imread(str(victim)) is not None  # the trap: OpenCV returns an image
    before = _digest(d)
    one_line_error(capsys, ["convert", d, tmp_path / "o.bag", "--set", "camera.fx=50"], "img_2.jpg", "truncated")
    assert not any(p.name.startswith((".o.bag", "o.")) for p in tmp_path.iterdir())
    assert _digest(d) == before
    # the photo path of `enhance` (a folder of photos) refuses it too
    one_line_error(capsys, ["enhance", d, tmp_path / "enh", "--method", "gamma"], "img_2.jpg", "truncated")
    assert _digest(d) == before
    # a complete JPEG with padding after the end-of-image marker still reads
    victim.write_bytes(data + b"\x00" * 16)
    rc, out, err = run_cli(capsys, "convert", d, tmp_path / "o.bag", "--set", "camera.fx=50")
    assert rc == 0, err
    assert "5 frames" in out


# ---- a recipe made for another format ----------------------------------------------------------------


def test_recipe_for_another_format_names_both_and_the_way_out(tmp_path, capsys):
    bag = write_sequence(_frames(), tmp_path / "rec.bag", "bag", K)
    tum = write_sequence(_frames(), tmp_path / "tum", "tum", K)
    line = one_line_error(capsys, ["info", bag, "--recipe", "sevenscenes"], "rec.bag", "bag recording",
                          "'sevenscenes'", "--recipe realsense_d435", "--set reader.format=auto")
    assert "folders, this is a file" not in line
    one_line_error(capsys, ["run", tum, "--recipe", "sevenscenes", "--out", tmp_path / "run"], "tum recording",
                   "--recipe tum_rgbd")
    assert not (tmp_path / "run").exists()  # refused before a run directory is made
    rc, out, err = run_cli(capsys, "info", bag, "--recipe", "sevenscenes", "--set", "reader.format=auto")
    assert rc == 0, err
    assert "bag (rgbd)" in out and "fx 525.000" in out  # the recipe's colour camera applies


def test_tum_camera_yaml_overridden_by_recipe_is_said(tmp_path, capsys):
    """``run`` picks tum_rgbd (Freiburg 1 camera, distortion) for a converted TUM folder: say it."""
    tum = write_sequence(_frames(), tmp_path / "tum", "tum", K)
    rc, out, err = run_cli(capsys, "info", tum, "--recipe", "tum_rgbd")
    assert rc == 0, err
    assert "fx 517.300" in out
    assert "override the folder's camera.yaml" in err and "fx 517.3 (camera.yaml: 30)" in err
    assert "dist [0.2624" in err
    rc, out, err = run_cli(capsys, "info", tum)  # no recipe: the folder's own camera, no warning
    assert rc == 0 and "fx 30.000" in out and "override" not in err
    # `run` picks the recipe from the format: a TUM folder with its own camera.yaml gets the built-in defaults
    # (the folder's calibration), a plain TUM benchmark folder the Freiburg 1 recipe
    from lowlight_mapper.pipeline import auto_recipe

    assert auto_recipe(tum) is None
    (tum / "camera.yaml").unlink()
    assert auto_recipe(tum) == "tum_rgbd"


# ---- reader and camera values that used to be taken as "unset" ---------------------------------------


@pytest.mark.parametrize("override, needle", [
    ("reader.stride=0", "reader.stride must be >= 1, got 0"),
    ("reader.depth_scale=0", "reader.depth_scale must be > 0"),
    ("reader.start=-3", "reader.start must be >= 0"),
    ("reader.rate_hz=-30", "reader.rate_hz must be > 0"),
    ("camera.fx=-5", "camera.fx must be > 0"),
    ("camera.dist=[0.1,0.2,0.3]", "camera.dist must hold 4, 5"),
])
def test_bad_reader_and_camera_values_are_refused(tmp_path, capsys, override, needle):
    bag = write_sequence(_frames(), tmp_path / "rec.bag", "bag", K)
    one_line_error(capsys, ["info", bag, "--set", override], needle)


# ---- outputs: a file, under a file, not writable, a folder of other things ---------------------------


def test_outputs_that_cannot_be_written_fail_first_in_one_line(tmp_path, capsys):
    bag = write_sequence(_frames(), tmp_path / "rec.bag", "bag", K)
    afile = tmp_path / "afile"
    afile.write_text("mine")
    traj = tmp_path / "traj.tum"
    traj.write_text("".join(f"{10.0 + i / 30:.6f} 0 0 0 0 0 0 1\n" for i in range(4)))
    cases = [
        (["run", bag, "--out", afile], "afile", "is a file"),
        (["track", bag, "--out", afile / "trk"], "afile", "is a file"),
        (["convert", bag, afile / "x.bag"], "afile", "is a file"),
        (["convert", bag, afile, "--format", "tum"], "afile", "is a file"),
        (["enhance", bag, afile / "e.bag", "--method", "gamma"], "afile", "is a file"),
        (["fuse", bag, "--trajectory", traj, "--out", afile / "f"], "afile", "is a file"),
    ]
    if Path("/proc/self").is_dir():  # a place no one can create files in, even root
        cases += [(["run", bag, "--out", "/proc/llm_audit_run"], "/proc/llm_audit_run", "cannot write"),
                  (["convert", bag, "/proc/llm_audit.bag"], "/proc/llm_audit.bag", "cannot write"),
                  (["track", bag, "--out", "/proc/llm_audit_trk"], "/proc/llm_audit_trk", "cannot write")]
    for argv, *needles in cases:
        one_line_error(capsys, argv, *needles)
    assert afile.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "rec.bag", "traj.tum"]


def test_run_refuses_a_folder_that_is_not_a_run_directory(tmp_path, capsys):
    bag = write_sequence(_frames(), tmp_path / "rec.bag", "bag", K)
    mine = tmp_path / "photos_of_site"
    mine.mkdir()
    (mine / "keep.txt").write_text("keep")
    one_line_error(capsys, ["run", bag, "--out", mine], "photos_of_site", "not a run directory")
    assert sorted(p.name for p in mine.iterdir()) == ["keep.txt"]
    # an empty folder is fine as a new run directory (dry run: nothing runs)
    (tmp_path / "empty").mkdir()
    rc, out, err = run_cli(capsys, "run", bag, "--out", tmp_path / "empty", "--dry-run")
    assert rc == 0, err


def test_run_on_a_folder_without_recording_makes_no_run_directory(tmp_path, capsys):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "readme.txt").write_text("no images here")
    one_line_error(capsys, ["run", tmp_path / "notes", "--out", tmp_path / "run"], "notes", "holds no recording")
    assert not (tmp_path / "run").exists()


def test_os_errors_are_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    from lowlight_mapper.commands import info

    def boom(args):
        raise OSError(28, "No space left on device", str(tmp_path / "out.bag"))

    monkeypatch.setattr(info, "run", boom)
    one_line_error(capsys, ["info", "x"], f"{tmp_path / 'out.bag'}: No space left on device")


# ---- Ctrl-C -----------------------------------------------------------------------------------------


def test_ctrl_c_inside_a_compiled_kernel_is_an_interrupt(capsys, monkeypatch):
    """numba's dispatcher turns a KeyboardInterrupt into "SystemError: ... returned a result with an
    exception set" (seen on ``convert`` of the kitchen with depth registration)."""
    from lowlight_mapper.commands import info

    def kernel_interrupted(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise SystemError("CPUDispatcher(<function register_depth_into>) returned a result with an "
                              "exception set") from e

    monkeypatch.setattr(info, "run", kernel_interrupted)
    one_line_error(capsys, ["info", "x"], "interrupted", rc_want=130)


def test_interrupted_run_says_so_in_its_log(tmp_path, capsys, monkeypatch):
    import lowlight_mapper.pipeline as pipeline

    bag = write_sequence(_frames(), tmp_path / "rec.bag", "bag", K)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_pipeline", interrupted)
    one_line_error(capsys, ["run", bag, "--out", tmp_path / "run"], "interrupted", rc_want=130)
    assert "run interrupted (Ctrl-C)" in (tmp_path / "run" / "log.txt").read_text()


# ---- enhance ----------------------------------------------------------------------------------------


def _video(path: Path, n=6) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    assert w.isOpened()
    rng = np.random.default_rng(2)
    for _ in range(n):
        w.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    w.release()
    return path


def test_enhance_video_needs_a_format_and_says_so_first(tmp_path, capsys):
    vid = _video(tmp_path / "walk.avi")
    one_line_error(capsys, ["enhance", vid, tmp_path / "walk_enh.avi", "--method", "gamma", "--set", "camera.fx=50"],
                   "walk_enh.avi", "--format tum, bag or 7scenes")
    rc, out, err = run_cli(capsys, "enhance", vid, tmp_path / "walk_enh", "--format", "tum", "--method", "gamma",
                           "--set", "camera.fx=50")
    assert rc == 0, err
    assert "recording: 6 frame(s)" in out and (tmp_path / "walk_enh" / "rgb.txt").is_file()


def test_enhance_photo_output_names(tmp_path, capsys):
    d = _jpeg_folder(tmp_path, n=1)
    photo = d / "img_0.jpg"
    one_line_error(capsys, ["enhance", photo, tmp_path / "enhanced", "--method", "gamma"], "enhanced",
                   "image extension")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]
    rc, out, err = run_cli(capsys, "enhance", photo, tmp_path / "new" / "sub" / "e.png", "--method", "gamma")
    assert rc == 0, err
    assert cv2.imread(str(tmp_path / "new" / "sub" / "e.png")).shape == (48, 64, 3)


# ---- process exit, global options, eval outputs ------------------------------------------------------


def test_early_error_waits_for_the_background_imports(capsys, monkeypatch):
    """The pipeline's daemon thread importing Open3D / numba kernels, cut off by the interpreter's exit
    after an early error, aborted the process (exit 134) about one run in three."""
    import threading
    import time

    from lowlight_mapper.commands import info
    from lowlight_mapper.errors import InputError

    done = threading.Event()

    def fails_while_importing(args):
        def work():
            time.sleep(0.3)
            done.set()

        threading.Thread(target=work, name="warm-imports", daemon=True).start()
        raise InputError("rec.bag", "frame 3: colour message missing")

    monkeypatch.setattr(info, "run", fails_while_importing)
    one_line_error(capsys, ["info", "x"], "rec.bag: frame 3")
    assert done.is_set()


@pytest.mark.parametrize("value", ["0", "-2", "many"])
def test_threads_must_be_positive(capsys, value):
    with pytest.raises(SystemExit) as e:
        main(["--threads", value, "recipes"])
    assert e.value.code == 2
    assert "--threads" in capsys.readouterr().err


def test_eval_outputs_checked_before_the_work(tmp_path, capsys):
    est = tmp_path / "est.tum"
    est.write_text("".join(f"{i * 0.1:.3f} {i * 0.01} 0 0 0 0 0 1\n" for i in range(10)))
    one_line_error(capsys, ["eval", est, est, "--plot", tmp_path / "ate.xyz"], "ate.xyz", ".png")
    (tmp_path / "afile").write_text("x")
    one_line_error(capsys, ["eval", est, est, "--json", tmp_path / "afile" / "m.json"], "afile", "is a file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "est.tum"]
    rc, out, err = run_cli(capsys, "eval", est, est, "--plot", tmp_path / "ate.png", "--align", "se3")
    assert rc == 0, err
    assert (tmp_path / "ate.png").read_bytes()[:4] == b"\x89PNG"


def test_refine_takes_a_run_directory(tmp_path, capsys):
    """``refine RUN --out X`` said "RUN/intrinsics.json: intrinsics.json not found"; export takes RUN already."""
    run = tmp_path / "run"
    (run / "20_track").mkdir(parents=True)
    (run / "20_track" / "tracks.npz").write_bytes(b"not an npz")  # enough to be found; refine then reads it
    rc, out, err = run_cli(capsys, "refine", run, "--out", tmp_path / "ref")
    assert rc == 1
    assert "20_track" in err and "RUN/intrinsics.json" not in err and str(run / "intrinsics.json") not in err


def test_info_works_without_intrinsics(tmp_path, capsys):
    """``info`` on a video or photo folder stopped at "carry no intrinsics": no frame count, no size."""
    vid = _video(tmp_path / "walk.avi", n=7)
    rc, out, err = run_cli(capsys, "info", vid)
    assert rc == 0, err
    assert "frames            7" in out and "64x48" in out and "none in the recording" in out
    rc, out, err = run_cli(capsys, "info", _jpeg_folder(tmp_path, n=3), "--json")
    assert rc == 0, err
    import json

    info = json.loads(out)
    assert info["frames"] == 3 and info["resolution"] == [64, 48] and info["intrinsics"] is None
    rc, out, err = run_cli(capsys, "info", vid, "--set", "camera.fx=40")
    assert rc == 0 and "fx 40.000  fy 40.000  cx 31.500  cy 23.500" in out


# ---- SIGTERM and writes killed outright ---------------------------------------------------------------


def test_sigterm_unwinds_like_ctrl_c(capsys, monkeypatch):
    import os
    import signal
    import time

    from lowlight_mapper.commands import info

    cleaned = []

    def killed(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        finally:
            cleaned.append(True)  # what write_sequence's cleanup does: it runs now

    monkeypatch.setattr(info, "run", killed)
    one_line_error(capsys, ["info", "x"], "terminated (SIGTERM)", rc_want=143)
    assert cleaned == [True]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored


def _dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_half_written_outputs_of_killed_processes_are_removed(tmp_path, capsys):
    import os

    tum = write_sequence(_frames(), tmp_path / "tum", "tum", K)
    dead = _dead_pid()
    stale = tmp_path / f".o.bag.partial-{dead}"
    stale.write_bytes(b"x" * 1000)
    alive = tmp_path / f".o.bag.partial-{os.getppid()}"  # a live process's write is left alone
    alive.write_bytes(b"y")
    rc, out, err = run_cli(capsys, "convert", tum, tmp_path / "o.bag")
    assert rc == 0, err
    assert not stale.exists() and alive.exists() and (tmp_path / "o.bag").is_file()
    stale_trk = tmp_path / f".trk.tmp-{dead}"
    stale_trk.mkdir()
    rc, out, err = run_cli(capsys, "track", tum, "--out", tmp_path / "trk", "--enhance", "none")
    assert not stale_trk.exists()


@pytest.mark.parametrize("argv, needle", [
    (["--data", "NOPE"], "no such data folder"),
    (["--methods", "bogus,gamma"], "--methods: unknown 'bogus'"),
    (["--frames", "0"], "--frames must be >= 1"),
    (["--out", "/proc/llm_audit_bench"], "cannot write"),
])
def test_bench_arguments_checked_before_it_runs(tmp_path, capsys, argv, needle):
    """``--data /nope`` measured the default data, ``--methods bogus`` wrote an empty table (exit 0), and
    an unwritable ``--out`` failed after the whole benchmark."""
    if "/proc/llm_audit_bench" in argv and not Path("/proc/self").is_dir():
        pytest.skip("no /proc")
    argv = [str(tmp_path / a) if a == "NOPE" else a for a in argv]
    one_line_error(capsys, ["bench", "enhance", "--out", tmp_path / "b", *argv], needle)
    assert not (tmp_path / "b").exists()


def test_fuse_never_writes_into_the_recording(tmp_path, capsys):
    """``fuse REC --out REC/mesh`` wrote its mesh folder into the recording (run, track, enhance refuse)."""
    tum = write_sequence(_frames(), tmp_path / "tum", "tum", K)
    traj = tmp_path / "traj.tum"
    traj.write_text("".join(f"{10.0 + i / 30:.6f} 0 0 0 0 0 0 1\n" for i in range(4)))
    before = _digest(tum)
    one_line_error(capsys, ["fuse", tum, "--trajectory", traj, "--out", tum / "mesh"], "inside the recording")
    assert _digest(tum) == before and not (tum / "mesh").exists()


@pytest.mark.parametrize("flag", [["--rate", "0"], ["--rate", "-5"], ["--depth-scale", "-1"], ["--depth-scale", "0"]])
def test_convert_rate_and_depth_scale_must_be_positive(tmp_path, capsys, flag):
    """``--depth-scale -1`` wrote a bag of negative depth units, ``--rate -5`` a negative stream rate;
    0 meant "unset"."""
    bag = write_sequence(_frames(), tmp_path / "rec.bag", "bag", K)
    one_line_error(capsys, ["convert", bag, tmp_path / "o.bag", *flag], flag[0], "must be > 0")
    assert not (tmp_path / "o.bag").exists()
    with pytest.raises(Exception, match="must be > 0"):
        write_sequence(_frames(), tmp_path / "o.bag", "bag", K, **{"rate_hz" if flag[0] == "--rate" else
                                                                   "depth_scale": float(flag[1])})


def test_train_refuses_zero_steps_and_a_non_pt_output(tmp_path, capsys):
    """`train --steps 0` wrote untrained weights with exit 0; `--out w.txt` was accepted."""
    data = _jpeg_folder(tmp_path)
    one_line_error(capsys, ["train", "--data", data, "--out", tmp_path / "w.pt", "--steps", "0"], "--steps", ">= 1")
    one_line_error(capsys, ["train", "--data", data, "--out", tmp_path / "w.txt", "--steps", "2"], "w.txt", ".pt")
    assert not list(tmp_path.glob("w.*"))


def test_run_refused_by_the_lock_writes_nothing_into_the_other_runs_log(tmp_path, capsys):
    """A second `run` on a run directory another process is using is refused in one line, before its log lines
    go into that run's log.txt."""
    import fcntl

    from lowlight_mapper.run import RunDir

    bag = write_sequence(_frames(), tmp_path / "rec.bag", "bag", K)
    out = tmp_path / "run"
    out.mkdir()
    (out / "manifest.json").write_text("{}")
    (out / "log.txt").write_text("the other run's log\n")
    assert not RunDir.locked_by_another(out)
    with open(out / ".lock", "a+") as fh:  # another process's lock (flock locks are per open file)
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert RunDir.locked_by_another(out)
        one_line_error(capsys, ["run", bag, "--out", out], "another run is using this run directory")
    assert (out / "log.txt").read_text() == "the other run's log\n"
    assert not RunDir.locked_by_another(out)


def test_library_run_that_fails_early_waits_for_the_background_imports(tmp_path, monkeypatch):
    """The same for a script calling ``run_pipeline``: its error propagates only after the import thread ended
    (else the script's exit right after could cut Open3D's import off and abort the process)."""
    import threading
    import time

    from lowlight_mapper import pipeline
    from lowlight_mapper.errors import InputError

    done = threading.Event()

    def fake_warm_imports(**kwargs):
        def work():
            time.sleep(0.3)
            done.set()

        threading.Thread(target=work, name="warm-imports", daemon=True).start()

    monkeypatch.setattr(pipeline, "warm_imports", fake_warm_imports)
    monkeypatch.delenv("LOWLIGHT_MAPPER_WARM_IMPORTS", raising=False)
    rec = tmp_path / "empty_recording"
    rec.mkdir()
    with pytest.raises(InputError):
        pipeline.run_pipeline(rec, None, tmp_path / "run")
    assert done.is_set()
