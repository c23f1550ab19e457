"""Fewer keyframes / tracks in the bundle adjustment (``refine.ba_keyframes``, ``refine.ba_max_tracks_per_keyframe``):
opt-in; off changes nothing, on: fewer images in ``sparse/``, every frame still posed, ATE within a measured bound."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from lowlight_mapper.evaluate.ate import ate
from lowlight_mapper.geometry import Trajectory
from lowlight_mapper.io.framestore import FrameStore
from lowlight_mapper.refine.config import RefineConfig
from lowlight_mapper.refine.stage import ba_keyframe_mask, ba_track_mask, refine_stage
from lowlight_mapper.refine.synthetic import make_synthetic_track
from lowlight_mapper.refine.trackdir import load_track_dir

FILES = ("trajectory.tum", "loops.txt", "sparse.ply", "sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin")


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """The synthetic RGB-D loop of test_refine_synthetic (180 frames, 60 keyframes, revisits), refined by default."""
    root = tmp_path_factory.mktemp("cull")
    syn = make_synthetic_track(n_frames=180, mode="rgbd", seed=1)
    track = syn.write(root / "track", root / "frames")
    res = refine_stage(RefineConfig(), None, FrameStore(root / "frames"), track, root / "default")
    return syn, root, track, res


def _run(loop, name, **kw):
    syn, root, track, _ = loop
    res = refine_stage(replace(RefineConfig(), **kw), None, FrameStore(root / "frames"), track, root / name)
    return root / name, res


def _ate_cm(path, syn) -> float:
    return 100 * ate(Trajectory.read_tum(path / "trajectory.tum"), syn.groundtruth, align="sim3", max_dt=1e-3).rmse


def test_keeping_every_keyframe_changes_nothing(loop):
    """The culling path with nothing culled (stride 1, a track limit above any keyframe's count) writes the default's
    files byte for byte: subsetting, the loop parameters' scaling and the loops' index mapping are identities."""
    syn, root, _, res = loop
    assert RefineConfig().ba_keyframes == "all" and RefineConfig().ba_max_tracks_per_keyframe == 0
    out, res1 = _run(loop, "stride1", ba_keyframes="stride", ba_keyframe_stride=1, ba_max_tracks_per_keyframe=10_000)
    for f in FILES:
        assert (out / f).read_bytes() == (root / "default" / f).read_bytes(), f
    st = json.loads((out / "stats.json").read_text())
    assert st["ba_keyframes"]["kept"] == syn.data.num_keyframes and res1["ba_keyframes"] == syn.data.num_keyframes
    assert "ba_keyframes" not in json.loads((root / "default" / "stats.json").read_text())  # off: no new keys
    assert "ba_keyframes" not in res


def test_stride_two_halves_the_model_and_poses_every_frame(loop):
    import pycolmap

    syn, root, track, _ = loop
    out, res = _run(loop, "stride2", ba_keyframes="stride", ba_keyframe_scale_loops=True)
    K = syn.data.num_keyframes  # 60
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_images() == res["ba_keyframes"] == 31 and res["keyframes"] == K
    names = {img.name for img in rec.images.values()}
    assert names == {f"{int(f):06d}.grey.png" for f in syn.data.kf_frames[::2]} | {f"{int(syn.data.kf_frames[-1]):06d}.grey.png"}
    traj = Trajectory.read_tum(out / "trajectory.tum")
    assert len(traj) == len(syn.data.trajectory) == 180  # every frame with a VO pose, the left-out keyframes too
    # loops.txt keeps its contract: keyframe indices into tracks.npz, with their frames
    kf = load_track_dir(track).kf_frames
    rows = [ln.split() for ln in (out / "loops.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(rows) == res["loops_found"] >= 3
    for a, b, fa, fb, *_ in rows:
        kept = {k for k in range(len(kf)) if k % 2 == 0} | {len(kf) - 1}  # every 2nd, and the last always
        assert kf[int(a)] == int(fa) and kf[int(b)] == int(fb) and int(a) in kept and int(b) in kept
    # measured (session 7): default 0.820 cm, stride 2 1.011 cm, VO 6.6 cm
    vo = 100 * ate(syn.data.trajectory, syn.groundtruth, align="sim3", max_dt=1e-3).rmse
    assert _ate_cm(out, syn) < 1.3 and _ate_cm(root / "default", syn) < 1.0 and vo > 5.0
    st = json.loads((out / "stats.json").read_text())
    scaled = max(1, round(RefineConfig().loop_query_stride * 31 / 60))  # the loop search's counts scaled by kept / all
    assert st["ba_keyframes"]["loop_min_gap_keyframes"] == 8 and st["ba_keyframes"]["loop_query_stride"] == scaled
    assert st["safeguard"]["decision"] == "accepted"


def test_parallax_mask_keeps_segment_ends_and_limits_the_gap():
    syn = make_synthetic_track(n_frames=120, mode="rgbd", seed=3, laps=0.5, kf_every=1, breaks=(60,))
    d = syn.data
    cfg = RefineConfig(ba_keyframes="parallax", ba_keyframe_parallax_px=25.0, ba_keyframe_min_shared=0.5)
    keep = ba_keyframe_mask(cfg, d)
    assert 0.3 * len(keep) < keep.sum() < 0.7 * len(keep)  # ~10 px per keyframe: every 2nd kept
    for s in np.unique(d.kf_segment):  # each segment's first and last keyframe
        ks = np.nonzero(d.kf_segment == s)[0]
        assert keep[ks[0]] and keep[ks[-1]]
    kept = np.nonzero(keep)[0]
    for a, b in zip(kept[:-1], kept[1:]):  # kept neighbours: within the limits unless they are neighbours anyway
        if d.kf_segment[a] != d.kf_segment[b] or b == a + 1:
            continue
        ta, tb = d.obs_track[d.obs_kf == a], d.obs_track[d.obs_kf == b]
        common = np.intersect1d(ta, tb)
        assert len(common) >= 0.5 * len(np.unique(ta))
        ua = {t: uv for t, uv in zip(ta, d.obs_uv[d.obs_kf == a])}
        ub = {t: uv for t, uv in zip(tb, d.obs_uv[d.obs_kf == b])}
        assert np.median([np.linalg.norm(ua[t] - ub[t]) for t in common]) <= 25.0
    assert ba_keyframe_mask(RefineConfig(), d).all()
    sub = d.subset_keyframes(keep)
    assert sub.num_keyframes == keep.sum() and sub.obs_kf.max() == sub.num_keyframes - 1
    assert np.array_equal(sub.extra["kf_index"], kept) and len(sub.trajectory) == len(d.trajectory)


def test_track_limit_keeps_long_and_held_out_tracks():
    from lowlight_mapper.refine.safeguard import holdout_mask

    d = make_synthetic_track(n_frames=90, mode="rgbd", seed=4, laps=0.4).data
    cfg = RefineConfig(ba_max_tracks_per_keyframe=60)
    m = ba_track_mask(cfg, d)
    assert 0.3 * len(m) < m.sum() < 0.95 * len(m)
    held = holdout_mask(d.obs_track, cfg.holdout_fraction)
    assert m[held].all()  # the safeguard judges on the same tracks as without the limit
    for k in range(d.num_keyframes):  # each keyframe keeps at least the limit (or all it has)
        n_all = len(np.unique(d.obs_track[d.obs_kf == k]))
        assert len(np.unique(d.obs_track[(d.obs_kf == k) & m & ~held])) >= min(60, n_all - int((held & (d.obs_kf == k)).sum()))
    tracks = np.unique(d.obs_track)
    length = {t: int((d.obs_track == t).sum()) for t in tracks}
    kept_t = set(np.unique(d.obs_track[m]).tolist())
    dropped_len = [length[t] for t in tracks if t not in kept_t]
    kept_len = [length[t] for t in kept_t]
    assert np.mean(kept_len) > np.mean(dropped_len)  # longest first
    assert ba_track_mask(RefineConfig(), d).all()


def test_config_validation():
    for bad in (dict(ba_keyframes="some"), dict(ba_keyframe_stride=0), dict(ba_keyframe_parallax_px=0.0),
                dict(ba_keyframe_min_shared=1.5), dict(ba_max_tracks_per_keyframe=-1)):
        with pytest.raises(ValueError):
            RefineConfig(**bad).validate()
    RefineConfig(ba_keyframes="parallax", ba_max_tracks_per_keyframe=100).validate()


def test_stride_across_vo_segments(tmp_path):
    """Two VO segments: each keeps its first and last keyframe, the segments are still merged, every frame posed."""
    syn = make_synthetic_track(n_frames=150, mode="rgbd", seed=5, breaks=(75,))
    track = syn.write(tmp_path / "track", tmp_path / "frames")
    res = refine_stage(RefineConfig(ba_keyframes="stride"), None, FrameStore(tmp_path / "frames"), track,
                       tmp_path / "out")
    d = syn.data
    firsts_lasts = {int(d.kf_frames[np.nonzero(d.kf_segment == s)[0][i]]) for s in (0, 1) for i in (0, -1)}
    import pycolmap

    names = {img.name for img in pycolmap.Reconstruction(str(tmp_path / "out" / "sparse")).images.values()}
    assert {f"{f:06d}.grey.png" for f in firsts_lasts} <= names and len(names) == res["ba_keyframes"] < d.num_keyframes
    assert res["segments_merged"] == 1
    ref = Trajectory.read_tum(tmp_path / "out" / "trajectory.tum")
    assert len(ref) == len(d.trajectory)
    assert 100 * ate(ref, syn.groundtruth, align="sim3", max_dt=1e-3).rmse < 2.2  # measured: 1.75 cm (every keyframe: 1.39 cm)
