"""Speed knobs of the KLT front end (session 5): the backward LK of the forward-backward check on fewer
pyramid levels (``fb_levels``), detection only below a share of the target (``detect_below``), and the
detection mask drawn with ``cv2.circle``."""

import numpy as np
import pytest

from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.klt import KLTFrontEnd
from test_track_frontend import _shift, _texture


def _pair(cfg, a, b):
    fe = KLTFrontEnd(cfg)
    ta = fe.track(a)
    return ta, fe.track(b)


def test_defaults_keep_the_full_check_and_validate():
    cfg = TrackConfig()
    cfg.validate()
    assert cfg.fb_levels == -1 and cfg.lk_levels == 3  # the full FB check by default; cheaper one opt-in
    assert cfg.detect_below == 1.0  # replenished on every frame (the cheaper detection rate is opt-in)
    for bad in (dict(fb_levels=-2), dict(fb_levels=9), dict(detect_below=0.0), dict(detect_below=1.5)):
        with pytest.raises(ValueError):
            TrackConfig(**bad).validate()
    TrackConfig(fb_levels=-1, detect_below=0.5).validate()


@pytest.mark.parametrize("fb_levels", [0, 1, 2])
def test_cheaper_backward_check_keeps_the_full_checks_tracks_on_a_shift(fb_levels):
    img = _texture()
    b = _shift(img, 3.4, -2.1)
    fa, fb = _pair(TrackConfig(fb_levels=-1), img, b)
    ca, cb = _pair(TrackConfig(fb_levels=fb_levels), img, b)
    assert np.array_equal(fa.ids, ca.ids) and np.array_equal(fa.uv, ca.uv)
    # the forward flow is the same call: a track both keep sits on the same pixel (bit for bit)
    common, i_f, i_c = np.intersect1d(fb.ids[:fb.n_tracked], cb.ids[:cb.n_tracked], return_indices=True)
    assert len(common) >= 0.98 * max(fb.n_tracked, cb.n_tracked)
    assert np.abs(fb.uv[i_f] - cb.uv[i_c]).max() <= 1e-4
    assert cb.n_tracked >= 0.9 * TrackConfig().max_corners
    d = cb.uv[i_c] - fa.uv[np.searchsorted(fa.ids, common)]
    np.testing.assert_allclose(np.median(d, axis=0), [3.4, -2.1], atol=0.05)


@pytest.mark.parametrize("fb_levels", [2, 1])
def test_cheaper_backward_check_rejects_corners_that_do_not_return(fb_levels):
    img = _texture(seed=1)
    b = _shift(img, 2.0, 1.0)
    b[:, 320:] = _texture(seed=5, cell=11)[:, 320:]  # right half occluded by something else

    def kept(cfg):
        ta, tb = _pair(cfg, img, b)
        k = np.isin(ta.ids, tb.ids[:tb.n_tracked])
        return k[ta.uv[:, 0] > 340], k[ta.uv[:, 0] < 300]  # clear of the seam

    right, left = kept(TrackConfig(fb_levels=fb_levels))
    right_full, _ = kept(TrackConfig(fb_levels=-1))
    right_off, _ = kept(TrackConfig(fb_threshold_px=1e6))
    assert right_off.mean() > 0.8  # without the check most occluded corners "track" somewhere
    assert right.mean() < 0.3  # the cheaper check kills them (measured 0.19 with 2 levels, 0.22 with 1) ...
    assert right_full.mean() < 0.2  # ... the full one slightly more (0.13)
    assert left.mean() > 0.9  # good tracks live


@pytest.mark.parametrize("fb_levels", [2, 1])
def test_cheaper_backward_check_on_an_unrelated_image(fb_levels):
    a, b = _texture(seed=1), _texture(seed=2, cell=11)
    n = _pair(TrackConfig(fb_levels=fb_levels), a, b)[1].n_tracked
    n_full = _pair(TrackConfig(fb_levels=-1), a, b)[1].n_tracked
    assert n < 0.25 * TrackConfig().max_corners  # measured 35 (2 levels) / 45 (1 level) of 200 survive
    assert n_full < 0.15 * TrackConfig().max_corners  # the full check: 23
    assert n <= 2 * n_full + 5  # weaker on gross mismatches, by this much at most


def test_relocalisation_flow_keeps_the_full_backward_check():
    fe = KLTFrontEnd(TrackConfig(fb_levels=0))
    img = _texture()
    fe.track(_shift(img, 30.0, 0.0))
    calls = []
    import cv2

    orig = cv2.calcOpticalFlowPyrLK

    def spy(*a, **k):
        calls.append(k.get("maxLevel"))
        return orig(*a, **k)

    cv2.calcOpticalFlowPyrLK = spy
    try:
        uv, ok = fe.flow_from(img, fe.uv.copy())
        fe.track(_shift(img, 31.0, 0.0))
    finally:
        cv2.calcOpticalFlowPyrLK = orig
    assert calls == [4, 4, 3, 0]  # flow_from: one level more both ways; per frame: 3 forward, fb_levels back
    assert ok.mean() > 0.8


def test_detect_below_skips_detection_while_enough_tracks_live():
    img = _texture()
    fe = KLTFrontEnd(TrackConfig(detect_below=0.9))
    assert len(fe.track(img)) == 200
    fe.drop(fe.ids[:10])  # 190 live >= 0.9 x 200: no detection
    tr = fe.track(img)
    assert tr.n_detected == 0 and len(tr) == tr.n_tracked >= 180
    fe.drop(fe.ids[:len(fe.ids) - 170])  # 170 < 180: replenished to the full target
    tr = fe.track(img)
    assert tr.n_tracked <= 170 and tr.n_detected > 0 and len(tr) == 200
    # the default (1.0) replenishes on every frame that lost a track
    fe = KLTFrontEnd(TrackConfig())
    fe.track(img)
    fe.drop(fe.ids[:3])
    tr = fe.track(img)
    assert tr.n_detected >= 3 and len(tr) == 200


def test_detect_below_with_deferred_detection():
    img = _texture()
    fe = KLTFrontEnd(TrackConfig(detect_below=0.9))
    fe.track(img)
    fe.drop(fe.ids[:10])
    tr = fe.track(img, defer_detection=True)
    assert fe.complete() == 0 and len(fe.ids) == len(tr) >= 180
    fe.drop(fe.ids[:len(fe.ids) - 170])
    fe.track(img, defer_detection=True)
    assert fe.complete() >= 30 and len(fe.ids) == 200
