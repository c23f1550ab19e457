"""Monocular map building on a walk that turns while it moves forward: new points from a track's first keyframe."""

import numpy as np
import pytest

from lowlight_mapper.geometry import Intrinsics
from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.mono import MonoTracker


def _keyframes_sideways(cfg: TrackConfig, n_kf: int = 17, step_m: float = 0.003, n_pts: int = 40, seed: int = 0):
    """``n_kf`` keyframes 3 mm apart sideways, all seeing ``n_pts`` points 2 m away. The window's oldest keyframe
    (``mono_local_map_keyframes`` = 8 back) sees them from 2.4 cm: under 1 degree (0.7); the first keyframe (16 back)
    from 4.8 cm: 1.4 degrees."""
    rng = np.random.default_rng(seed)
    intr = Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)
    X = np.column_stack([rng.uniform(-0.8, 0.8, n_pts), rng.uniform(-0.6, 0.6, n_pts), np.full(n_pts, 2.0)])
    tr = MonoTracker(cfg, intr)
    tr.segment = 0
    ids = np.arange(n_pts, dtype=np.int64)
    for k in range(n_kf):
        wfc = np.eye(4)
        wfc[0, 3] = k * step_m
        Xc = X - wfc[:3, 3]
        uv = (intr.K @ Xc.T).T
        kf = tr._add_keyframe(10 * k, k / 3.0, wfc, ids, uv[:, :2] / uv[:, 2:], None)
    return tr, kf, X


def test_new_points_are_triangulated_from_the_tracks_first_keyframe():
    """Tracks older than the window: the default triangulates them against their first keyframe (1.4 degrees, all
    40 points, exact); the window alone (``mono_tri_first_obs=false``, the tracker before) sees them under 0.7 degrees,
    below ``mono_ba_min_angle_deg``, and adds none."""
    cfg = TrackConfig()
    assert cfg.mono_tri_first_obs and cfg.mono_local_map_keyframes == 8 and cfg.mono_ba_min_angle_deg == 1.0
    tr, kf, X = _keyframes_sideways(cfg)
    assert all(v == 0 for v in tr.first_kf.values())  # every track was first seen by keyframe 0
    assert tr._triangulate_new(kf) == 40
    got = np.stack([tr.map_xyz[t] for t in range(40)])
    np.testing.assert_allclose(got, X, atol=1e-6)
    assert all(tr.map_kf[t] == 16 for t in range(40))  # made by the current keyframe (kept while in the window)

    off, kf_off, _ = _keyframes_sideways(TrackConfig(mono_tri_first_obs=False))
    assert off._triangulate_new(kf_off) == 0 and not off.map_xyz


def test_first_keyframe_bookkeeping_forgets_dead_tracks_and_new_segments():
    tr, kf, _ = _keyframes_sideways(TrackConfig(), n_kf=3)
    # a later keyframe sees tracks 0-9 and two new ones: the new ones are first seen there, the dead ones forgotten
    ids = np.array(list(range(10)) + [100, 101], np.int64)
    kf2 = tr._add_keyframe(99, 9.9, np.eye(4), ids, np.full((12, 2), 100.0), None)
    assert tr.first_kf[100] == tr.first_kf[101] == 3 and tr.first_kf[5] == 0
    tr._triangulate_new(kf2)
    assert set(tr.first_kf) == set(ids.tolist())
    # a track id seen again in a new segment starts there
    tr.segment = 1
    tr._add_keyframe(120, 12.0, np.eye(4), ids[:2], np.full((2, 2), 50.0), None)
    assert tr.first_kf[0] == tr.first_kf[1] == 4 and tr.first_kf[5] == 0  # keyframes 0-2, 3, then 4
    tr._new_segment()
    assert not tr.first_kf


def test_first_observation_points_hold_a_forward_turning_walk_without_the_bundle_adjustment():
    """The session-9 walk (1.5 degrees and 2.5 cm a frame, 48 frames) with 2-degree points and no local bundle
    adjustment: from the old window alone (5 keyframes) the map thins to 30 points and frames 41-47 are lost; with the
    defaults (first keyframe, window 8) every frame stays tracked (measured 47 points, ATE 4.1 % of the path; the
    first keyframe alone with window 5: 38 points, 4.1 %; the old window: 4.4 % over the frames it kept)."""
    from test_track_mono import _forward_turning_walk, _sim3_ate

    intr, frames = _forward_turning_walk()
    out = {}
    for first in (False, True):
        tr = MonoTracker(TrackConfig(mono_local_ba=False, mono_tri_first_obs=first,
                                     mono_local_map_keyframes=8 if first else 0), intr)
        res = [tr.process(i, i / 30.0, f.grey_u8, None) for i, f in enumerate(frames)]
        out[first] = (res, len(tr.map_xyz))
    res, n_pts = out[True]
    assert all(r.status == "tracked" for r in res[1:]) and {r.segment for r in res} == {0}
    ate, path, idx = _sim3_ate(res, frames)
    assert len(idx) == len(frames) and ate < 0.06 * path  # measured 4.1 %
    assert n_pts > out[False][1]  # measured 47 against 30
    assert sum(r.status == "lost" for r in out[False][0]) >= 5  # measured 7 (frames 41-47)


def test_a_longer_monocular_window_reaches_the_first_keyframe():
    """``mono_local_map_keyframes`` is the window new points are triangulated in (0 = local_map_keyframes, 5): with
    16 the first keyframe is in it and the window alone adds all 40 points; with 5 (the tracker before) none."""
    assert TrackConfig().local_map_keyframes == 5
    for n, added in ((0, 0), (5, 0), (16, 40)):
        tr, kf, _ = _keyframes_sideways(TrackConfig(mono_tri_first_obs=False, mono_local_map_keyframes=n))
        assert tr._triangulate_new(kf) == added
    cfg = TrackConfig(mono_tri_first_obs=False, mono_local_map_keyframes=16)
    tr, kf, X = _keyframes_sideways(cfg)
    assert tr._triangulate_new(kf) == 40
    np.testing.assert_allclose(np.stack([tr.map_xyz[t] for t in range(40)]), X, atol=1e-6)


def test_mono_turn_config_is_validated():
    TrackConfig().validate()
    TrackConfig(mono_local_map_keyframes=8).validate()
    with pytest.raises(ValueError):
        TrackConfig(mono_local_map_keyframes=-1).validate()
