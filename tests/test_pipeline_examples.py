"""The examples run as scripts and produce what they say."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _run(args: list[str], cwd: Path, timeout: int = 600) -> str:
    r = subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_examples_exist_and_document_themselves():
    names = {p.name for p in EXAMPLES.glob("*.py")}
    assert {"map_a_bag.py", "convert_dataset_to_bag.py", "enhance_folder.py", "compare_two_visits.py",
            "batch_on_dask.py"} <= names
    for p in EXAMPLES.glob("*.py"):
        text = p.read_text()
        assert text.startswith("#!/usr/bin/env python3\n\"\"\"") and "__main__" in text, p.name


def test_enhance_folder_example(tmp_path):
    import cv2

    src = tmp_path / "dark"
    src.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        img = (rng.random((48, 64, 3)) * 40).astype(np.uint8)
        cv2.imwrite(str(src / f"img{i}.png"), img)
    out = _run([str(EXAMPLES / "enhance_folder.py"), str(src), str(tmp_path / "out"), "--method", "clahe"], tmp_path)
    assert "img0.png" in out and "written to" in out
    for i in range(2):
        a = cv2.imread(str(src / f"img{i}.png"))
        b = cv2.imread(str(tmp_path / "out" / f"img{i}.png"))
        assert b.shape == a.shape and b.mean() > a.mean()


@pytest.mark.slow
def test_map_a_bag_example(tmp_path):
    out = _run([str(EXAMPLES / "map_a_bag.py"), "--out", str(tmp_path / "m"), "--frames", "40"], tmp_path)
    assert "ATE RMSE" in out
    ate = float(out.split("ATE RMSE ")[1].split()[0])
    assert ate < 0.05
    assert (tmp_path / "m" / "50_export" / "mesh.ply").is_file()


@pytest.mark.slow
def test_convert_dataset_example(tmp_path, shared_data):
    if not (shared_data / "redkitchen_0000_0499").is_dir():
        pytest.skip("redkitchen not present")
    out = _run([str(EXAMPLES / "convert_dataset_to_bag.py"), str(shared_data / "redkitchen_0000_0499"),
                str(tmp_path / "k.bag"), "--frames", "10", "--recipe", "sevenscenes"], tmp_path)
    assert "reads back 10 frames, ground truth yes" in out
