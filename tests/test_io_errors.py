"""Bad input gives one line naming the file and the problem, exit code 1, no traceback (through the CLI)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lowlight_mapper.cli import main
from lowlight_mapper.geometry import Intrinsics
from lowlight_mapper.io.base import Frame
from lowlight_mapper.io.write import write_sequence

K = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)


def _frames(n=4):
    rng = np.random.default_rng(0)
    return [Frame(i, 10.0 + i / 30, K, color_u8=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
                  depth_m=np.full((24, 32), 1.5, np.float32)) for i in range(n)]


@pytest.fixture(autouse=True)
def _fresh_cli_logging():
    yield  # the CLI binds its log handler to the stderr of the moment; pytest swaps stderr per test
    import logging

    logging.getLogger("lowlight_mapper").handlers[:] = []


def run_cli(capsys, *argv):
    import logging

    rc = main(list(argv))
    out, err = capsys.readouterr()
    logging.getLogger("lowlight_mapper").handlers[:] = []
    return rc, out, err


def one_line_error(capsys, argv, *needles):
    rc, out, err = run_cli(capsys, *argv)
    assert rc == 1, (rc, out, err)
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error")]  # info logs may precede it
    assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], err
    assert "Traceback" not in err and "unexpected" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def test_missing_file(tmp_path, capsys):
    one_line_error(capsys, ["info", str(tmp_path / "nope.bag")], "nope.bag", "no such file")


def test_truncated_and_corrupt_bag(tmp_path, capsys):
    good = write_sequence(_frames(), tmp_path / "good.bag", "bag", K)
    data = good.read_bytes()
    (tmp_path / "trunc.bag").write_bytes(data[: len(data) // 2])
    one_line_error(capsys, ["info", str(tmp_path / "trunc.bag")], "trunc.bag", "truncated or corrupt")
    (tmp_path / "junk.bag").write_bytes(np.random.default_rng(0).bytes(5000))
    one_line_error(capsys, ["info", str(tmp_path / "junk.bag")], "junk.bag")
    (tmp_path / "empty.bag").write_bytes(b"")
    one_line_error(capsys, ["info", str(tmp_path / "empty.bag")], "empty.bag")


def test_unreadable_image(tmp_path, capsys):
    out = write_sequence(_frames(), tmp_path / "tum", "tum", K)
    victim = sorted((out / "rgb").iterdir())[2]
    victim.write_bytes(b"not a png at all")
    one_line_error(capsys, ["convert", str(out), str(tmp_path / "o.bag")], victim.name, "unreadable")
    assert not (tmp_path / "o.bag").exists() and not any(p.name.startswith(".o.bag") for p in tmp_path.iterdir())


def test_timestamps_out_of_order(tmp_path, capsys):
    out = write_sequence(_frames(), tmp_path / "tum", "tum", K)
    lines = (out / "rgb.txt").read_text().splitlines()
    head = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    body[1], body[2] = body[2], body[1]
    (out / "rgb.txt").write_text("\n".join(head + body) + "\n")
    one_line_error(capsys, ["info", str(out)], "rgb.txt", "out of order")


def test_depth_of_wrong_size(tmp_path, capsys):
    out = write_sequence(_frames(), tmp_path / "s7", "7scenes", K)
    cv2.imwrite(str(out / "frame-000001.depth.png"), np.zeros((12, 16), np.uint16))
    one_line_error(capsys, ["convert", str(out), str(tmp_path / "o.bag")], "frame-000001.depth.png", "16x12")


def test_missing_intrinsics(tmp_path, capsys):
    out = write_sequence(_frames(), tmp_path / "tum", "tum", K)
    (out / "camera.yaml").unlink()
    one_line_error(capsys, ["convert", str(out), str(tmp_path / "o.bag")], "carry no intrinsics", "camera.fx")
    rc, o, e = run_cli(capsys, "info", str(out), "--set", "camera.fx=30")
    assert rc == 0 and "fx 30.000" in o
    # info still shows the rest (session 9): frames and size are what one needs to choose the intrinsics
    rc, o, e = run_cli(capsys, "info", str(out))
    assert rc == 0 and "none in the recording" in o and "32x24" in o
    folder = tmp_path / "imgs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.zeros((8, 8), np.uint8))
    one_line_error(capsys, ["track", str(folder), "--out", str(tmp_path / "trk")], "carry no intrinsics")


def test_bad_trajectories(tmp_path, capsys):
    est = tmp_path / "est.tum"
    est.write_text("0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n0.5 2 0 0 0 0 0 1\n")
    gt = tmp_path / "gt.tum"
    gt.write_text("".join(f"{t} {t} 0 0 0 0 0 1\n" for t in range(5)))
    one_line_error(capsys, ["eval", str(est), str(gt)], "est.tum", "out of order")
    est.write_text("100 0 0 0 0 0 0 1\n101 1 0 0 0 0 0 1\n102 1 1 0 0 0 0 1\n")
    one_line_error(capsys, ["eval", str(est), str(gt)], "est.tum", "have ground truth within", "gt.tum")
    est.write_text("0 0 0 zero 0 0 0 1\n")
    one_line_error(capsys, ["eval", str(est), str(gt)], "est.tum", "not a number")


def test_unknown_format_and_folder(tmp_path, capsys):
    (tmp_path / "x.xyz").write_text("hello")
    one_line_error(capsys, ["info", str(tmp_path / "x.xyz")], "unknown recording format")
    (tmp_path / "empty").mkdir()
    one_line_error(capsys, ["info", str(tmp_path / "empty")], "holds no recording")


def test_convert_refuses_output_inside_input(tmp_path, capsys):
    out = write_sequence(_frames(), tmp_path / "s7", "7scenes", K)
    before = sorted(p.name for p in out.iterdir())
    one_line_error(capsys, ["convert", str(out), str(out / "inside.bag")], "never written to")
    assert sorted(p.name for p in out.iterdir()) == before
