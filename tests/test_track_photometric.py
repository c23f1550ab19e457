"""LK on the ratio image (``track.lk_photometric: ratio``): tracks that hold under gain changes across the image."""

from dataclasses import replace

import numpy as np
import pytest

from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.klt import KLTFrontEnd, ratio_image

H, W = 480, 640


def _scene(seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.random((H + 40, W + 40)).astype(np.float32), (0, 0), 2.0)
    return (big - big.min()) / (big.max() - big.min())


def _image(scene, dx, dy, gain):
    """The scene moved by (-dx, -dy) px under a per-pixel ``gain`` (vignetting, a lamp's falloff, exposure)."""
    import cv2

    M = np.float32([[1, 0, 20 + dx], [0, 1, 20 + dy]])
    t = cv2.warpAffine(scene, M, (W, H), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    return np.clip(40 + 120 * t * gain, 0, 255).astype(np.uint8)


def _track_error(mode: str, gain_b, eps: float = 4.0) -> tuple[float, int]:
    """(mean error px, tracks kept) from an image under a vignetting to the moved scene under ``gain_b``."""
    scene = _scene()
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    vignetting = 1 - 0.5 * ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    dx, dy = 1.8, 0.9
    fe = KLTFrontEnd(replace(TrackConfig(), lk_photometric=mode, lk_photometric_eps=eps))
    t0 = fe.track(_image(scene, 0, 0, vignetting))
    t1 = fe.track(_image(scene, dx, dy, gain_b(vignetting, xx)))
    at = dict(zip(t1.ids.tolist(), t1.uv))
    err = [np.linalg.norm(at[i] - u - np.array([-dx, -dy])) for i, u in zip(t0.ids.tolist(), t0.uv) if i in at]
    return float(np.mean(err)), len(err)


def test_ratio_tracks_hold_under_an_exposure_change_and_a_gain_ramp():
    # exposure down 24 % and a left-right ramp of +-9 %: plain LK slides off by pixels, the ratio stays sub-pixel
    change = lambda v, xx: v * 0.76 * (1 + 0.18 * (xx / W - 0.5))  # noqa: E731
    (plain, n_plain), (ratio, n_ratio) = _track_error("none", change), _track_error("ratio", change)
    assert ratio < 0.1 and n_ratio > 190  # of 200 (eps 4: the full normalisation; measured 0.058 px)
    assert n_plain < 0.6 * n_ratio and plain > 10 * ratio  # the FB check drops half, those kept are off (12 px)
    # the default eps (32) normalises the dark parts less: still sub-pixel where plain LK is lost
    ratio32, n32 = _track_error("ratio", change, TrackConfig().lk_photometric_eps)
    assert ratio32 < 0.15 and n32 > 150 and plain > 10 * ratio32  # measured 0.11 px, 189 tracks


def test_ratio_costs_nothing_without_a_gain_change():
    same = lambda v, xx: v  # noqa: E731
    (plain, n_plain), (ratio, n_ratio) = _track_error("none", same), _track_error("ratio", same)
    assert ratio < 0.1 and abs(ratio - plain) < 0.02 and n_ratio > 190 and n_plain > 190


def test_ratio_image_cancels_a_smooth_gain():
    scene = (60 + 120 * _scene(1)[:H, :W]).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    gain = 0.5 + 0.5 * xx / W  # a factor 2 across the image
    raw_a, raw_b = np.clip(scene, 0, 255).astype(np.uint8), np.clip(scene * gain, 0, 255).astype(np.uint8)
    a, b = ratio_image(raw_a, 15, 1.0), ratio_image(raw_b, 15, 1.0)
    assert a.dtype == np.uint8 and a.shape == raw_a.shape
    inner = (slice(20, H - 20), slice(20, W - 20))
    # grey levels: measured 0.58 between the ratio images against 29.8 between the raw ones
    assert np.abs(a.astype(float) - b)[inner].mean() < 1.5
    assert np.abs(raw_a.astype(float) - raw_b)[inner].mean() > 20
    assert ratio_image(np.zeros((8, 8), np.uint8), 3, 4.0).max() == 0  # black stays black


def test_relocalisation_flow_uses_the_same_images():
    # flow_from (an older keyframe into the last image) must compare ratio with ratio, not raw with ratio
    scene = _scene()
    fe = KLTFrontEnd(replace(TrackConfig(), lk_photometric="ratio", lk_photometric_eps=4.0))
    a = _image(scene, 0, 0, 1.0)
    t0 = fe.track(a)
    fe.track(_image(scene, 2.0, 1.0, 0.7))
    uv, ok = fe.flow_from(a, t0.uv)
    assert ok.mean() > 0.9
    assert np.median(np.linalg.norm(uv[ok] - t0.uv[ok] - np.array([-2.0, -1.0]), axis=1)) < 0.1


@pytest.mark.parametrize("bad", [dict(lk_photometric="log"), dict(lk_photometric_box_px=16),
                                 dict(lk_photometric_box_px=1), dict(lk_photometric_eps=0.0)])
def test_validation(bad):
    with pytest.raises(ValueError):
        replace(TrackConfig(), **bad).validate()


def test_auto_is_ratio_for_rgbd_and_none_for_monocular():
    from lowlight_mapper.geometry import Intrinsics
    from lowlight_mapper.track.klt import make_frontend
    from lowlight_mapper.track.stage import make_tracker

    cfg = TrackConfig()
    assert cfg.lk_photometric == "auto"
    assert make_frontend(cfg, "rgbd").cfg.lk_photometric == "ratio"
    assert make_frontend(cfg, "mono").cfg.lk_photometric == "none"
    assert make_frontend(cfg).cfg.lk_photometric == "none"  # no back end named: the plain image
    assert make_frontend(replace(cfg, lk_photometric="none"), "rgbd").cfg.lk_photometric == "none"
    intr = Intrinsics(W, H, 500.0, 500.0, W / 2, H / 2)
    assert make_tracker(cfg, intr, "rgbd").fe.cfg.lk_photometric == "ratio"
    assert make_tracker(cfg, intr, "mono").fe.cfg.lk_photometric == "none"
    scene = _image(_scene(), 0, 0, 1.0)
    assert not np.array_equal(make_frontend(cfg, "rgbd")._pyramid(scene), scene)
    assert make_frontend(cfg, "mono")._pyramid(scene) is scene
