"""Monocular tracker on a ray-cast room: trajectory up to scale, scale said to be arbitrary."""

import numpy as np
import pytest

from lowlight_mapper.geometry import invert_pose, umeyama
from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.mono import MonoTracker, triangulate
from lowlight_mapper.track.synthetic import as_sequence, render_sequence
from lowlight_mapper.track.vo import reprojection_errors


@pytest.fixture(scope="module")
def scene():
    return render_sequence(50, step_m=0.015, yaw_deg_per_frame=0.4, seed=0, supersample=1)


def _sim3_ate(res, frames):
    idx = [r.index for r in res if r.world_from_cam is not None]
    E = np.stack([res[i].world_from_cam[:3, 3] for i in idx])
    G = np.stack([frames[i].world_from_cam[:3, 3] for i in idx])
    S = umeyama(E, G, with_scale=True)
    e = np.linalg.norm(S.apply_points(E) - G, axis=1)
    path = float(np.linalg.norm(np.diff(G, axis=0), axis=1).sum())
    return float(np.sqrt(np.mean(e ** 2))), path, idx


def test_mono_recovers_trajectory_up_to_scale(scene):
    intr, frames = scene
    tr = MonoTracker(TrackConfig(), intr)
    res = [tr.process(i, i / 30.0, f.grey_u8, None) for i, f in enumerate(frames)]
    ate, path, idx = _sim3_ate(res, frames)
    assert res[0].status == "new_segment"
    assert len(idx) == len(frames)  # the frames before the two-view start were filled in
    assert all(r.status == "tracked" for r in res[1:])
    assert path > 0.4
    assert ate < 0.025 * path  # measured 0.5 % of the path after Sim(3) alignment (0.3 % without the local BA)
    assert len(tr.keyframes) >= 3 and len(tr.map_xyz) > 50
    assert "arbitrary" in tr.scale_note


def test_mono_black_frames_are_lost_then_relocalised(scene):
    intr, frames = scene
    tr = MonoTracker(TrackConfig(), intr)
    res = []
    for i, f in enumerate(frames):
        g = np.zeros_like(f.grey_u8) if i in (35, 36) else f.grey_u8
        res.append(tr.process(i, i / 30.0, g, None))
    assert [res[i].status for i in (35, 36)] == ["lost", "lost"]
    assert res[37].status == "relocalised"
    assert all(r.status == "tracked" for r in res[38:])
    ate, path, idx = _sim3_ate(res, frames)
    assert ate < 0.03 * path  # measured 1.6 %


def test_mono_stage_outputs_say_the_scale_is_arbitrary(scene, tmp_path):
    from lowlight_mapper.track.stage import track_stage

    intr, frames = scene
    seq = as_sequence(intr, frames[:35], with_depth=False)
    s = track_stage(TrackConfig(stats_plot=False), seq, None, tmp_path)
    assert s["mode"] == "mono" and "arbitrary" in s["scale"]
    assert "arbitrary" in (tmp_path / "trajectory.tum").read_text().splitlines()[0]
    z = np.load(tmp_path / "tracks.npz", allow_pickle=False)
    assert str(z["mode"]) == "mono" and np.all(z["obs_depth_m"] == 0)


def test_triangulate_rejects_points_behind_and_small_angles():
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    a = np.eye(4)
    b = np.eye(4)
    b[0, 3] = -0.2  # camera b at x = +0.2
    X = np.array([[0.1, 0.0, 2.0], [0.0, 0.1, 50.0]])
    pa = (K @ X.T).T
    pa = pa[:, :2] / pa[:, 2:]
    Xb = X + b[:3, 3]
    pb = (K @ Xb.T).T
    pb = pb[:, :2] / pb[:, 2:]
    P, ok = triangulate(K, a, b, pa, pb, 1.0, 1.0)
    assert ok.tolist() == [True, False]  # the far point is seen under < 1 degree
    np.testing.assert_allclose(P[0], X[0], atol=1e-6)


def _two_view(n: int, keep: int, seed: int = 0):
    """A reference frame with ``n`` tracks and a later one that kept ``keep`` of them, after the camera moved
    0.15 m forward while turning 6 degrees: every point is seen under 1-2 degrees (too little for the strict start)."""
    from lowlight_mapper.geometry import Intrinsics

    rng = np.random.default_rng(seed)
    intr = Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)
    K = intr.K
    cur_from_ref = np.eye(4)
    yaw = np.radians(6.0)
    cur_from_ref[:3, :3] = [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
    cur_from_ref[:3, 3] = cur_from_ref[:3, :3] @ np.array([0.0, 0.0, -0.15])
    pts, uv0, uv1 = [], [], []
    while len(pts) < n:
        X = np.array([rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(3.0, 6.0)])
        Xc = cur_from_ref[:3, :3] @ X + cur_from_ref[:3, 3]
        a = np.degrees(np.arccos(X @ (X - (-cur_from_ref[:3, :3].T @ cur_from_ref[:3, 3]))
                                 / np.linalg.norm(X) / np.linalg.norm(X + cur_from_ref[:3, :3].T @ cur_from_ref[:3, 3])))
        p0, p1 = K @ X, K @ Xc
        p0, p1 = p0[:2] / p0[2], p1[:2] / p1[2]
        if Xc[2] > 0.5 and 1.1 < a < 1.9 and (0 < p0).all() and (0 < p1).all() and p0[0] < 640 and p1[0] < 640 \
                and p0[1] < 480 and p1[1] < 480:
            pts.append(X)
            uv0.append(p0)
            uv1.append(p1)
    ids = np.arange(n, dtype=np.int64)
    return intr, ids, np.array(uv0, np.float32), ids[:keep], np.array(uv1, np.float32)[:keep], cur_from_ref


@pytest.mark.parametrize("keep, starts", [(150, False), (90, True)])
def test_mono_start_is_relaxed_once_the_reference_loses_half_its_tracks(keep, starts):
    """A walk that turns while it moves forward: 1-2 degree points only. While the reference keeps most of its
    tracks the strict start waits (60 points under 2 degrees); with fewer than half left it starts on the relaxed
    test (40 points under 1 degree) with the right motion, instead of restarting from a new reference."""
    intr, ids0, uv0, ids1, uv1, cur_from_ref = _two_view(200, keep)
    grey = np.zeros((480, 640), np.uint8)
    tr = MonoTracker(TrackConfig(), intr)
    tr.ref = (0, 0.0, ids0, uv0, grey, np.eye(4))
    pose = tr._try_initialise(10, 10 / 30.0, ids1, uv1, grey)
    assert (pose is not None) == starts
    strict = MonoTracker(TrackConfig(mono_init_relaxed_angle_deg=2.0), intr)  # the start before the relaxation
    strict.ref = tr.ref
    assert strict._try_initialise(10, 10 / 30.0, ids1, uv1, grey) is None
    if starts:
        ref_from_cur = pose  # world = the reference camera
        t_true = np.linalg.inv(cur_from_ref)[:3, 3]
        t_est = ref_from_cur[:3, 3]
        cosang = t_est @ t_true / np.linalg.norm(t_est) / np.linalg.norm(t_true)
        assert cosang > 0.98  # the direction of travel within ~11 degrees (the scale is arbitrary; measured 9)
        R_err = ref_from_cur[:3, :3].T @ np.linalg.inv(cur_from_ref)[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.6  # measured 0.38 (6 degrees turned)
        assert len(tr.map_xyz) >= TrackConfig().mono_init_relaxed_points


def _forward_turning_walk(n: int = 48, step_m: float = 0.025, yaw_deg: float = 1.5, seed: int = 0):
    """A walk that turns while it moves forward (the demo site's: 1.5 degrees and 2.5 cm a frame) in a 10 m room:
    the walls are far, new points reach the 2-degree triangulation angle slowly and the tracks leave the view."""
    from lowlight_mapper.geometry import make_pose, so3_exp
    from lowlight_mapper.track.synthetic import TexturedRoom, default_intrinsics

    room = TexturedRoom(size=(10.0, 3.0, 10.0), seed=seed)
    intr = default_intrinsics(320, 240)
    pos, frames = np.array([0.0, 0.0, -0.6]), []
    for i in range(n):
        R = so3_exp([0.0, np.radians(yaw_deg * i), 0.0])
        frames.append(room.render(intr, make_pose(R, pos.copy()), 1))
        pos = pos + R[:, 2] * step_m
    return intr, frames


def test_mono_local_ba_keeps_a_forward_turning_walk_in_one_segment():
    """The local bundle adjustment (default on) admits 1-degree points and refines them: every frame of the walk
    is tracked in one segment. Without it (and its 1-degree points) the map thins out (30 points) and the walk is
    lost from frame 41 on (it restarted in a second segment at frame 52 of a longer walk)."""
    intr, frames = _forward_turning_walk()
    assert TrackConfig().mono_local_ba
    tr = MonoTracker(TrackConfig(), intr)
    res = [tr.process(i, i / 30.0, f.grey_u8, None) for i, f in enumerate(frames)]
    ate, path, idx = _sim3_ate(res, frames)
    assert len(idx) == len(frames) and all(r.status == "tracked" for r in res[1:])
    assert {r.segment for r in res} == {0}
    assert ate < 0.035 * path  # measured 2.5 % of the 1.2 m path
    assert len(tr.map_xyz) > 100  # measured 166 (148 before session 10's window of 8 keyframes)
    # the tracker before the BA (and before session 10's mono_tri_first_obs / mono_local_map_keyframes, which also
    # hold this walk without the BA: see tests/test_track_mono_turn.py)
    off = MonoTracker(TrackConfig(mono_local_ba=False, mono_tri_first_obs=False, mono_local_map_keyframes=0), intr)
    res_off = [off.process(i, i / 30.0, f.grey_u8, None) for i, f in enumerate(frames)]
    assert sum(r.status == "lost" for r in res_off) >= 5  # measured 7 (frames 41-47)


def test_mono_local_ba_holds_the_oldest_two_keyframes_and_refines_the_rest(scene):
    """After a local bundle adjustment the two oldest keyframes of the window keep their poses exactly (gauge and
    scale), the map points of the window reproject within 2 x ransac_threshold_px in every window keyframe."""
    intr, frames = scene
    tr = MonoTracker(TrackConfig(mono_local_ba=True), intr)
    for i, f in enumerate(frames):
        tr.process(i, i / 30.0, f.grey_u8, None)
    win = tr.recent_keyframes(TrackConfig().mono_ba_keyframes)[::-1]
    assert len(win) >= 3
    before = [kf.world_from_cam.copy() for kf in win]
    out = tr._local_ba()
    assert out is not None and out["points"] > 150  # measured 214 points in a window of 4 keyframes, 0 dropped
    np.testing.assert_array_equal(win[0].world_from_cam, before[0])
    np.testing.assert_array_equal(win[1].world_from_cam, before[1])
    assert not np.array_equal(win[-1].world_from_cam, before[-1])  # the others move
    for kf in win:
        sel = [k for k, t in enumerate(kf.ids.tolist()) if t in tr.map_xyz]
        X = np.stack([tr.map_xyz[int(kf.ids[k])] for k in sel])
        e = reprojection_errors(tr.K, invert_pose(kf.world_from_cam), X, kf.uv[sel])
        assert np.median(e) < 0.4 and np.mean(e < 2 * TrackConfig().ransac_threshold_px) > 0.9  # 0.05-0.16 px, all


@pytest.mark.parametrize("bad", [dict(mono_ba_keyframes=2), dict(mono_ba_iterations=0), dict(mono_ba_loss_px=0.0),
                                 dict(mono_ba_min_angle_deg=0.0)])
def test_mono_ba_config_is_validated(bad):
    TrackConfig().validate()
    with pytest.raises(ValueError):
        TrackConfig(**bad).validate()
