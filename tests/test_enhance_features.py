"""Enhancement metrics: absolute-threshold corners, coverage, repeatability, truth-confirmed KLT tracks."""

import numpy as np
import pytest

from lowlight_mapper.evaluate import features as F


def _checker(h=240, w=320, sq=20, lo=0.2, hi=0.8):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.where(((yy // sq) + (xx // sq)) % 2 == 0, lo, hi).astype(np.float32)


def test_corners_absolute_threshold_sees_contrast():
    img = _checker()
    pts = F.corners_abs(img)
    # inner checkerboard crossings: (240/20 - 1) * (320/20 - 1) = 165
    assert 150 <= len(pts) <= 170
    # same structure at 1/100 of the contrast (1.5 grey levels): the absolute threshold loses it,
    # at 1/20 (7.7 grey levels) it still holds (the response scales with contrast squared)
    assert len(F.corners_abs(img * 0.01)) == 0
    assert len(F.corners_abs(img * 0.05)) == len(pts)
    assert F.coverage(pts, img.shape, cell=40) > 0.8
    assert F.coverage(np.zeros((0, 2)), img.shape) == 0.0


def test_repeatability_identity_and_homography():
    rng = np.random.default_rng(0)
    img = F._f32((rng.random((240, 320)) * 255).astype(np.uint8))
    import cv2

    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    pts = F.corners_abs(img, threshold=1e-5)
    assert F.repeatability(pts, pts, np.eye(3), img.shape) == 1.0
    H = F.random_homography(img.shape, np.random.default_rng(1), strength=0.03)
    r = F.repeatability(pts, F.corners_abs(F.warp(img, H), threshold=1e-5), H, img.shape)
    assert 0.4 < r <= 1.0
    assert F.repeatability(pts, np.zeros((0, 2), np.float32), H, img.shape) == 0.0


def test_exposure_error_and_gradient():
    assert F.exposure_error(np.full((32, 32), 0.5, np.float32)) == pytest.approx(0.0)
    assert F.exposure_error(np.full((32, 32), 0.1, np.float32)) == pytest.approx(0.4)
    assert F.gradient_mean(np.full((10, 10), 0.3, np.float32)) == pytest.approx(0.0, abs=1e-7)
    ramp = np.tile(np.arange(20, dtype=np.float32) * 0.01, (20, 1))
    assert F.gradient_mean(ramp) == pytest.approx(0.01, rel=0.15)


def test_klt_confirmed_on_known_motion():
    # a textured plane at 2 m; the camera moves 5 cm along x: the image shifts by f * 0.05 / 2 px
    rng = np.random.default_rng(0)
    import cv2

    big = cv2.GaussianBlur(rng.random((300, 420)).astype(np.float32), (0, 0), 1.5)
    big = (big - big.min()) / (big.max() - big.min())
    f = 400.0
    shift = f * 0.05 / 2.0  # 10 px
    a = big[30:270, 40:360]
    b = big[30:270, 40 + int(shift):360 + int(shift)]
    K = np.array([[f, 0, 160.0], [0, f, 120.0], [0, 0, 1]])
    depth = np.full(a.shape, 2.0, np.float32)
    pa = np.eye(4)
    pb = np.eye(4)
    pb[0, 3] = 0.05  # world_from_cam of b: camera moved +x -> points move -x in the image
    res = F.klt_confirmed(a, b, depth, K, pa, pb, tol_px=2.0)
    assert res.tracked > 100 and res.share > 0.9
    # wrong truth (camera moved the other way): nothing is confirmed
    pb[0, 3] = -0.05
    assert F.klt_confirmed(a, b, depth, K, pa, pb, tol_px=2.0).share < 0.05


def test_flicker_zero_for_identical_frames():
    x = _checker()
    assert F.flicker([x, x, x]) == {"mean_change": 0.0, "lowpass_change": 0.0, "relative_change": 0.0}
    rng = np.random.default_rng(0)
    noisy = [x * 0.1 + rng.normal(0, 0.01, x.shape).astype(np.float32) for _ in range(4)]
    # a pure gain scales the change but not the relative change
    a, b = F.flicker(noisy), F.flicker([n * 4 for n in noisy])
    assert b["lowpass_change"] == pytest.approx(4 * a["lowpass_change"], rel=1e-3)
    assert b["relative_change"] == pytest.approx(a["relative_change"], rel=1e-3)
    assert F.flicker([x, x * 0.9])["mean_change"] > 5.0
