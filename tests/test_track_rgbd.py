"""RGB-D tracker on a ray-cast room with known poses: accuracy, loss handling, stage outputs."""

import json

import numpy as np
import pytest

from lowlight_mapper.geometry import Trajectory, invert_pose, rotation_angle_deg
from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.rgbd import RGBDTracker, sample_depth
from lowlight_mapper.track.synthetic import as_sequence, render_sequence

N = 45


@pytest.fixture(scope="module")
def scene():
    return render_sequence(N, step_m=0.012, yaw_deg_per_frame=0.5, supersample=1)


def _errors(results, frames):
    """Per frame (translation m, rotation deg) of the VO pose against truth, both relative to frame 0."""
    g0 = frames[0].world_from_cam
    out = {}
    for r in results:
        if r.world_from_cam is None:
            continue
        g = invert_pose(g0) @ frames[r.index].world_from_cam
        d = invert_pose(g) @ r.world_from_cam
        out[r.index] = (float(np.linalg.norm(r.world_from_cam[:3, 3] - g[:3, 3])), float(rotation_angle_deg(d[:3, :3])))
    return out


def _run(intr, frames, cfg=None, greys=None, depths=None):
    tr = RGBDTracker(cfg or TrackConfig(), intr)
    res = []
    for i, f in enumerate(frames):
        g = f.grey_u8 if greys is None else greys[i]
        d = f.depth_m if depths is None else depths[i]
        res.append(tr.process(i, i / 30.0, g, d))
    return tr, res


def test_recovers_known_poses(scene):
    intr, frames = scene
    tr, res = _run(intr, frames)
    assert res[0].status == "new_segment"
    assert all(r.status == "tracked" for r in res[1:])
    err = _errors(res, frames)
    path = sum(np.linalg.norm(frames[i + 1].world_from_cam[:3, 3] - frames[i].world_from_cam[:3, 3]) for i in range(N - 1))
    assert path > 0.3
    assert max(e[0] for e in err.values()) < 0.006  # measured 2.7 mm over 0.33 m
    assert max(e[1] for e in err.values()) < 0.2  # degrees (measured 0.07)
    assert 2 <= len(tr.keyframes) < N // 2


@pytest.mark.parametrize("frontend,bound_m", [("klt-lowq", 0.006), ("orb", 0.04)])
def test_other_front_ends_track_the_room(scene, frontend, bound_m):
    intr, frames = scene
    tr, res = _run(intr, frames, TrackConfig(frontend=frontend))
    assert all(r.status == "tracked" for r in res[1:])
    err = _errors(res, frames)
    assert max(e[0] for e in err.values()) < bound_m  # ORB (a peer): measured 2.4 cm on this room


def test_black_colour_frame_is_carried_by_depth(scene):
    intr, frames = scene
    greys = [f.grey_u8 for f in frames]
    for k in (20, 21):
        greys[k] = np.zeros_like(greys[k])
    tr, res = _run(intr, frames, greys=greys)
    assert [res[k].source for k in (20, 21)] == ["icp", "icp"]
    assert all(r.status != "lost" for r in res)
    err = _errors(res, frames)
    assert max(e[0] for e in err.values()) < 0.03


def test_black_frame_without_depth_is_lost_then_relocalised(scene):
    intr, frames = scene
    greys = [f.grey_u8 for f in frames]
    depths = [f.depth_m for f in frames]
    for k in (20, 21, 22):
        greys[k] = np.zeros_like(greys[k])
        depths[k] = np.zeros_like(depths[k])
    tr, res = _run(intr, frames, greys=greys, depths=depths)
    assert [res[k].status for k in (20, 21, 22)] == ["lost"] * 3
    assert all(res[k].world_from_cam is None for k in (20, 21, 22))
    assert res[23].status == "relocalised"
    assert all(r.status == "tracked" for r in res[24:])
    assert len({r.segment for r in res}) == 1
    err = _errors(res, frames)
    assert max(e[0] for k, e in err.items() if k > 22) < 0.02


def test_long_loss_starts_a_new_segment(scene):
    from lowlight_mapper.geometry import make_pose, so3_exp
    from lowlight_mapper.track.synthetic import TexturedRoom

    intr, frames = scene
    cfg = TrackConfig(lost_frames_new_segment=3)
    # after 5 frames of noise without depth the camera looks the other way: nothing to relocalise against
    turn = make_pose(so3_exp([0.0, np.pi, 0.0]))
    room = TexturedRoom()
    back = [room.render(intr, turn @ f.world_from_cam, supersample=1) for f in frames[20:32]]
    seq = frames[:20] + back
    greys = [f.grey_u8 for f in seq]
    depths = [f.depth_m for f in seq]
    rng = np.random.default_rng(0)
    for k in range(15, 20):
        greys[k] = rng.integers(0, 255, greys[k].shape).astype(np.uint8)
        depths[k] = np.zeros_like(depths[k])
    tr, res = _run(intr, seq, cfg, greys=greys, depths=depths)
    st = [r.status for r in res]
    assert st[:15] == ["new_segment"] + ["tracked"] * 14
    assert st[15:20] == ["lost"] * 5
    assert st[20] == "new_segment" and res[20].segment == 1
    assert st[21:] == ["tracked"] * (len(seq) - 21)
    # inside the new segment the motion is right again (relative to its first frame)
    g20 = seq[20].world_from_cam
    for k in range(21, len(seq)):
        d_true = invert_pose(g20) @ seq[k].world_from_cam
        d_est = invert_pose(res[20].world_from_cam) @ res[k].world_from_cam
        assert np.linalg.norm(d_true[:3, 3] - d_est[:3, 3]) < 0.006


def test_sample_depth_rejects_holes_and_edges():
    d = np.full((10, 10), 2.0, np.float32)
    d[:, 5:] = 3.0
    d[0, 0] = 0.0
    uv = np.array([[2.5, 2.5], [4.5, 3.0], [0.2, 0.2], [7.0, 7.0]])
    z = sample_depth(d, uv, 0.1, 6.0)
    assert z[0] == pytest.approx(2.0) and z[3] == pytest.approx(3.0)
    assert z[1] == 0.0  # across the depth edge
    assert z[2] == 0.0  # next to a hole


def test_stage_writes_the_contract_files(scene, tmp_path):
    from lowlight_mapper.track.stage import read_frames_csv, track_stage

    intr, frames = scene
    seq = as_sequence(intr, frames[:25])
    out = tmp_path / "20_track"
    summary = track_stage(TrackConfig(), seq, None, out)
    assert summary["mode"] == "rgbd" and summary["scale"] == "metric"
    for f in ("trajectory.tum", "frames.csv", "keyframes.txt", "tracks.npz", "intrinsics.json", "stats.png"):
        assert (out / f).is_file(), f
    assert not list(out.glob(".*tmp*"))
    rows = read_frames_csv(out / "frames.csv")
    assert [r["index"] for r in rows] == list(range(25))
    assert rows[0]["status"] == "new_segment"
    traj = Trajectory.read_tum(out / "trajectory.tum")
    assert len(traj) == sum(r["status"] != "lost" for r in rows)
    z = np.load(out / "tracks.npz", allow_pickle=False)
    K = len(z["kf_frames"])
    kf_lines = [l for l in (out / "keyframes.txt").read_text().splitlines() if not l.startswith("#")]
    assert K == len(kf_lines) == sum(r["keyframe"] for r in rows) >= 2
    assert z["kf_world_from_cam"].shape == (K, 4, 4) and z["kf_segment"].shape == (K,)
    M = len(z["obs_kf"])
    assert z["obs_track"].shape == (M,) and z["obs_uv"].shape == (M, 2) and z["obs_depth_m"].shape == (M,)
    assert z["obs_kf"].max() == K - 1 and str(z["mode"]) == "rgbd"
    assert (z["obs_depth_m"] > 0).mean() > 0.8
    # a track seen in two keyframes: its depth-backprojected world points agree (same 3-D point)
    intr_d = json.loads((out / "intrinsics.json").read_text())
    assert intr_d["fx"] == intr.fx
    from lowlight_mapper.geometry import Intrinsics

    k = Intrinsics.from_dict(intr_d)
    pts = {}
    for o in range(M):
        if z["obs_depth_m"][o] > 0:
            T = z["kf_world_from_cam"][z["obs_kf"][o]]
            p = k.backproject(z["obs_uv"][o:o + 1], z["obs_depth_m"][o:o + 1])[0]
            pts.setdefault(int(z["obs_track"][o]), []).append(T[:3, :3] @ p + T[:3, 3])
    spread = [np.linalg.norm(v[0] - v[-1]) for v in pts.values() if len(v) > 1]
    assert len(spread) > 50 and np.median(spread) < 0.01
