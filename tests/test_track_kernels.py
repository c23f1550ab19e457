"""The compiled detection mask equals one cv2.circle per live track, pixel for pixel."""

import numpy as np
import pytest

pytest.importorskip("numba")

from lowlight_mapper.track import klt  # noqa: E402
from lowlight_mapper.track.config import TrackConfig  # noqa: E402
from lowlight_mapper.track.kernels import clear_discs, disc_runs  # noqa: E402


def _circles(shape, centres, r, border):
    import cv2

    h, w = shape
    mask = np.zeros((h, w), np.uint8)
    mask[border:h - border, border:w - border] = 255
    for x, y in np.clip(centres, -r - 1, [w + r, h + r]).tolist():
        cv2.circle(mask, (int(x), int(y)), r, 0, -1)
    return mask


@pytest.mark.parametrize("r", [1, 3, 7, 12, 20])
def test_discs_match_cv2_circle_everywhere(r):
    rng = np.random.default_rng(r)
    h, w = 120, 160
    # centres inside, on and beyond every border (down to -r-1 and w+r: what the front end clips to)
    c = rng.integers([-r - 1, -r - 1], [w + r + 1, h + r + 1], size=(400, 2)).astype(np.int64)
    ref = np.full((h, w), 255, np.uint8)
    import cv2

    for x, y in c.tolist():
        cv2.circle(ref, (x, y), r, 0, -1)
    got = np.full((h, w), 255, np.uint8)
    clear_discs(got, c, disc_runs(r))
    assert np.array_equal(got, ref)
    assert (got == 0).sum() > 1000  # 400 discs: a no-op kernel cannot pass


def test_front_end_mask_is_the_circle_mask():
    cfg = TrackConfig()
    fe = klt.KLTFrontEnd(cfg)
    rng = np.random.default_rng(0)
    uv = rng.uniform([-30, -30], [670, 510], size=(200, 2)).astype(np.float32)
    uv[5] = np.nan  # a non-finite track draws nothing
    got = fe.detection_mask((480, 640), uv)
    keep = np.isfinite(uv).all(axis=1)
    ref = _circles((480, 640), uv[keep].astype(np.float64).astype(np.int64), int(cfg.min_distance), cfg.border_px)
    assert np.array_equal(got, ref)
    assert 0 < (got == 255).sum() < 0.9 * (440 * 600)  # discs cleared inside the border


def test_mask_without_the_kernel_is_the_same(monkeypatch):
    cfg = TrackConfig()
    uv = np.random.default_rng(3).uniform([-30, -30], [670, 510], size=(150, 2)).astype(np.float32)
    with_kernel = klt.KLTFrontEnd(cfg).detection_mask((480, 640), uv)
    monkeypatch.setattr(klt, "_STAMPER", [None])  # as without numba: one cv2.circle per track
    assert np.array_equal(klt.KLTFrontEnd(cfg).detection_mask((480, 640), uv), with_kernel)


def test_the_tracker_does_not_import_numba_itself():
    import subprocess
    import sys

    code = ("import sys, numpy as np; from lowlight_mapper.track import klt; from lowlight_mapper.track.config import "
            "TrackConfig; m = klt.KLTFrontEnd(TrackConfig()).detection_mask((480, 640), np.full((5, 2), 100.0)); "
            "print('numba' in sys.modules, int((m == 0).sum()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    loaded, zeros = out.stdout.split()
    assert loaded == "False" and int(zeros) > 0
