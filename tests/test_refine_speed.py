"""The refine stage's vectorised / shortcut paths give the numbers of the plain loops they replace, bit for bit
(issue 6's 300 x 200 time target, session 6: docs/notes/refine.md)."""

from __future__ import annotations

import filecmp

import numpy as np
import pytest

from lowlight_mapper.geometry import invert_pose, so3_log
from lowlight_mapper.refine.colmap import build_reconstruction, bundle_adjust, export_model, forget, virtual_baseline_m
from lowlight_mapper.refine.config import RefineConfig
from lowlight_mapper.refine.safeguard import _first_real_loop, first_real_images, step_changes
from lowlight_mapper.refine.stage import _reanchor
from lowlight_mapper.refine.synthetic import make_synthetic_track


def _reanchor_per_frame(data, kf_refined):
    """The per-frame loop (one scipy Slerp per frame) that ``_reanchor`` replaced."""
    from scipy.spatial.transform import Rotation, Slerp

    fidx, ts, vo = data.frame_pose_table()
    kf_frames, kf_vo = data.kf_frames, data.kf_world_from_cam
    seg_of_frame = dict(zip(data.frame_index.tolist(), data.frame_segment.tolist()))
    kf_t = dict(zip(fidx.tolist(), ts.tolist()))
    out_t, out_T = [], []
    for f, t, T_vo in zip(fidx, ts, vo):
        s = seg_of_frame.get(int(f))
        same = np.nonzero(data.kf_segment == s)[0] if s is not None else np.arange(len(kf_frames))
        if len(same) == 0:
            continue
        before, after = same[kf_frames[same] <= f], same[kf_frames[same] >= f]
        cands = []
        if len(before):
            cands.append((before[-1], kf_refined[before[-1]] @ invert_pose(kf_vo[before[-1]]) @ T_vo))
        if len(after):
            cands.append((after[0], kf_refined[after[0]] @ invert_pose(kf_vo[after[0]]) @ T_vo))
        if len(cands) == 2 and cands[0][0] != cands[1][0]:
            ta, tb = kf_t.get(int(kf_frames[cands[0][0]])), kf_t.get(int(kf_frames[cands[1][0]]))
            w = 0.5 if ta is None or tb is None or tb <= ta else float(np.clip((t - ta) / (tb - ta), 0, 1))
            A, B = cands[0][1], cands[1][1]
            sl = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))
            T = np.eye(4)
            T[:3, :3] = sl([w]).as_matrix()[0]
            T[:3, 3] = (1 - w) * A[:3, 3] + w * B[:3, 3]
        else:
            T = cands[0][1]
        out_t.append(t)
        out_T.append(T)
    return np.array(out_t), np.array(out_T).reshape(-1, 4, 4)


def _perturbed(poses, seed):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = poses.copy()
    out[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (len(poses), 3))).as_matrix() @ out[:, :3, :3]
    out[:, :3, 3] += rng.normal(0, 0.1, (len(poses), 3))
    return out


@pytest.mark.parametrize("breaks", [(), (40,)])
def test_reanchor_equals_the_per_frame_slerp(breaks):
    syn = make_synthetic_track(n_frames=90, mode="rgbd", seed=21, laps=0.4, breaks=breaks)
    data = syn.data
    kf = _perturbed(data.kf_world_from_cam, 3)
    t_ref, T_ref = _reanchor_per_frame(data, kf)
    traj = _reanchor(data, kf)
    assert len(traj) == len(t_ref) > 80
    assert np.array_equal(traj.timestamps, t_ref)
    assert np.array_equal(traj.world_from_cam, T_ref)  # bit for bit


def test_step_changes_equal_the_per_step_loop():
    rng = np.random.default_rng(4)
    from scipy.spatial.transform import Rotation

    def poses(n):
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1, (n, 3))).as_matrix()
        T[:, :3, 3] = rng.normal(0, 3, (n, 3))
        return T

    vo, ref = poses(60), poses(60)
    seg = np.repeat([0, 1, 2], 20)
    dt, dr = step_changes(ref, vo, seg)
    want_t, want_r = [], []
    for k in range(59):
        if seg[k] != seg[k + 1]:
            continue
        d = invert_pose(invert_pose(vo[k]) @ vo[k + 1]) @ (invert_pose(ref[k]) @ ref[k + 1])
        want_t.append(float(np.linalg.norm(d[:3, 3])))
        want_r.append(float(np.degrees(np.linalg.norm(so3_log(d[:3, :3])))))
    assert len(dt) == 57
    assert np.array_equal(dt, np.array(want_t)) and np.array_equal(dr, np.array(want_r))
    assert len(step_changes(ref[:1], vo[:1], seg[:1])[0]) == 0


@pytest.fixture(scope="module")
def adjusted():
    """A bundle-adjusted RGB-D reconstruction (virtual depth camera) with its element index."""
    syn = make_synthetic_track(n_frames=90, mode="rgbd", seed=22, laps=0.4)
    d = syn.data
    cfg = RefineConfig()
    rec, _, st = build_reconstruction(d.intrinsics, d.kf_frames, d.kf_world_from_cam, d.obs_kf, d.obs_track, d.obs_uv,
                                      d.obs_depth_m, cfg, baseline_m=virtual_baseline_m(d.intrinsics, d.obs_depth_m, cfg))
    ba = bundle_adjust(rec, cfg)
    assert ba["removed_observations"] > 0  # the index went through the outlier filter
    return rec, st, d.num_keyframes


def test_first_real_images_from_the_index_equal_the_track_loop(adjusted):
    rec, _, K = adjusted
    fast = first_real_images(rec, K)
    slow = _first_real_loop(rec)
    assert len(fast) == rec.num_points3D() > 100
    assert fast == slow


def test_export_with_the_build_keypoints_writes_the_same_model(adjusted, tmp_path):
    rec, st, K = adjusted
    assert len(st.keypoints) == K
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    export_model(rec, K, st.keypoints).write(str(a))
    export_model(rec, K).write(str(b))
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert filecmp.cmp(a / name, b / name, shallow=False), name
    # keypoints that do not match the images are not used
    assert export_model(rec, K, [k[:1] for k in st.keypoints]).num_points3D() == export_model(rec, K).num_points3D()
    forget(rec)
