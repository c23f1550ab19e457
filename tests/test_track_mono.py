"""Monocular tracker on a ray-cast room: trajectory up to scale, scale said to be arbitrary."""

import numpy as np
import pytest

from lowlight_mapper.geometry import umeyama
from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.mono import MonoTracker, triangulate
from lowlight_mapper.track.synthetic import as_sequence, render_sequence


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
    assert ate < 0.025 * path  # measured 1.5 % of the path after Sim(3) alignment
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
