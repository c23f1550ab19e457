"""KLT front end invariants: replenishment, uniform spread, forward-backward check, persistent ids."""

import numpy as np
import pytest

from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.klt import KLTFrontEnd, ORBFrontEnd, make_frontend, uniform_select


def _texture(h=480, w=640, seed=0, cell=8):
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // cell + 2, w // cell + 2)).astype(np.uint8)
    img = cv2.resize(small, None, fx=cell, fy=cell, interpolation=cv2.INTER_NEAREST)
    return cv2.GaussianBlur(img[:h, :w], (3, 3), 0.8)


def _shift(img, dx, dy):
    import cv2

    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def test_replenished_to_max_corners_and_min_distance():
    cfg = TrackConfig()
    fe = KLTFrontEnd(cfg)
    big = _texture(560, 720)
    counts = []
    for k in range(6):
        tr = fe.track(np.ascontiguousarray(big[20 + 3 * k:500 + 3 * k, 30:670]))
        counts.append(len(tr))
        d = np.linalg.norm(tr.uv[:, None] - tr.uv[None], axis=2) + np.eye(len(tr)) * 1e9
        assert d.min() >= cfg.min_distance * 0.5  # tracked points may drift closer, new ones keep the distance
    assert all(c == cfg.max_corners for c in counts)
    assert fe.track(big[0:480, 0:640]).n_tracked < cfg.max_corners  # a jump loses tracks ...
    assert len(fe.ids) == cfg.max_corners  # ... and detection fills them up again


def test_uniform_spread_over_the_grid():
    cfg = TrackConfig()
    img = _texture()
    # one very strong corner cluster on the left would eat every corner without bucketing
    img[:, :200] = np.clip(img[:, :200].astype(int) * 3 - 200, 0, 255).astype(np.uint8)
    tr = KLTFrontEnd(cfg).track(img)
    cx = np.clip((tr.uv[:, 0] * cfg.grid_cols / 640).astype(int), 0, cfg.grid_cols - 1)
    cy = np.clip((tr.uv[:, 1] * cfg.grid_rows / 480).astype(int), 0, cfg.grid_rows - 1)
    occ = np.bincount(cy * cfg.grid_cols + cx, minlength=cfg.grid_cols * cfg.grid_rows)
    assert (occ > 0).all()
    assert occ.max() <= 2 * np.ceil(cfg.max_corners / occ.size) + 2


def test_uniform_select_serves_empty_buckets_first():
    cand = np.array([[10, 10]] * 5 + [[600, 400]], np.float64) + np.arange(6)[:, None]
    sel = uniform_select(cand, np.zeros((0, 2)), 2, 640, 480, 2, 2, 4)
    assert 5 in sel.tolist()  # the weak corner in the empty bucket beats the strong cluster


def test_tracks_follow_a_known_shift_and_keep_ids():
    fe = KLTFrontEnd(TrackConfig())
    img = _texture()
    a = fe.track(img)
    b = fe.track(_shift(img, 3.4, -2.1))
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    assert len(common) > 0.9 * len(a)
    d = b.uv[ib] - a.uv[ia]
    np.testing.assert_allclose(np.median(d, axis=0), [3.4, -2.1], atol=0.05)
    assert np.percentile(np.linalg.norm(d - [3.4, -2.1], axis=1), 90) < 0.2


def test_forward_backward_check_rejects_wrong_tracks():
    fe = KLTFrontEnd(TrackConfig())
    fe.track(_texture(seed=1))
    tr = fe.track(_texture(seed=2, cell=11))  # an unrelated image: almost nothing may survive
    assert tr.n_tracked < 0.15 * TrackConfig().max_corners
    # the same pair with the check switched off keeps many wrong tracks
    loose = KLTFrontEnd(TrackConfig(fb_threshold_px=1e6))
    loose.track(_texture(seed=1))
    assert loose.track(_texture(seed=2, cell=11)).n_tracked > 3 * max(tr.n_tracked, 1)


def test_black_frame_gives_no_corners_and_recovers():
    fe = KLTFrontEnd(TrackConfig())
    img = _texture()
    fe.track(img)
    tr = fe.track(np.zeros_like(img))
    assert len(tr) == 0
    assert len(fe.track(img)) == TrackConfig().max_corners


def test_lowq_finds_more_corners_in_the_dark():
    img = (_texture().astype(np.float32) * 0.05).astype(np.uint8)
    img[:240] = _texture()[:240]  # bright half sets the quality threshold
    n = len(KLTFrontEnd(TrackConfig()).track(img))
    lowq = KLTFrontEnd(TrackConfig(frontend="klt-lowq"))
    m = lowq.track(img)
    assert (m.uv[:, 1] > 240).sum() > (KLTFrontEnd(TrackConfig()).track(img).uv[:, 1] > 240).sum()
    assert n <= len(m)


def test_orb_front_end_keeps_ids_across_a_shift():
    fe = make_frontend(TrackConfig(frontend="orb"))
    assert isinstance(fe, ORBFrontEnd)
    img = _texture(cell=12)
    a = fe.track(img)
    b = fe.track(_shift(img, 5.0, 0.0))
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    assert len(common) > 50
    assert np.median(b.uv[ib, 0] - a.uv[ia, 0]) == pytest.approx(5.0, abs=0.6)


def test_config_validation():
    with pytest.raises(ValueError):
        TrackConfig(frontend="sift").validate()
    with pytest.raises(ValueError):
        TrackConfig(lk_window=20).validate()
    assert TrackConfig(frontend="klt-lowq").effective_quality == pytest.approx(0.001)


def test_detection_mask_is_the_cv2_circle_mask():
    import cv2

    fe = KLTFrontEnd(TrackConfig())
    rng = np.random.default_rng(0)
    for n in (0, 1, 37, 250):  # points inside, on and beyond the image border (negative too)
        uv = (rng.random((n, 2)) * [660, 500] - 10).astype(np.float32)
        ref = np.zeros((480, 640), np.uint8)
        b = fe.cfg.border_px
        ref[b:480 - b, b:640 - b] = 255
        for x, y in uv:
            cv2.circle(ref, (int(x), int(y)), fe.cfg.min_distance, 0, -1)
        assert np.array_equal(fe.detection_mask((480, 640), uv), ref)


def test_deferred_detection_gives_the_same_corners_and_ids():
    base = _texture(seed=3)
    frames = [_shift(base, 2.5 * i, 0.5 * i) for i in range(6)]
    a, b = KLTFrontEnd(TrackConfig()), KLTFrontEnd(TrackConfig())
    for g in frames:
        ta = a.track(g)
        tb = b.track(g, defer_detection=True)
        assert tb.n_detected == 0 and len(tb) == ta.n_tracked  # only the tracked ones until complete()
        k = min(3, ta.n_tracked)
        b.drop(tb.ids[:k])  # a back end may drop tracked ids before the new corners arrive
        a.drop(ta.ids[:k])
        n_new = b.complete()
        assert n_new == ta.n_detected
        assert np.array_equal(a.ids, b.ids) and np.array_equal(a.uv, b.uv)
