"""Motion-only refinement with the frame's own depth, map-point fusion, and the bench's target helpers."""

import numpy as np

from lowlight_mapper.geometry import Intrinsics, invert_pose, so3_exp
from lowlight_mapper.track.config import TrackConfig
from lowlight_mapper.track.vo import refine_pose_rgbd, reprojection_errors


def _scene(seed=0, n=120, half_width=1.5):
    rng = np.random.default_rng(seed)
    K = Intrinsics(640, 480, 525.0, 525.0, 320.0, 240.0).K
    world = np.column_stack([rng.uniform(-half_width, half_width, n), rng.uniform(-half_width, half_width, n) * 0.7,
                             rng.uniform(1.5, 4.0, n)])
    truth = np.eye(4)
    truth[:3, :3] = so3_exp(np.array([0.02, -0.03, 0.01]))
    truth[:3, 3] = [0.05, -0.02, 0.10]  # world_from_cam
    cw = invert_pose(truth)
    pc = world @ cw[:3, :3].T + cw[:3, 3]
    uv = np.column_stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]])
    return K, world, uv, pc[:, 2], truth, rng


def test_exact_data_converges_to_the_truth_from_a_wrong_start():
    K, world, uv, z, truth, _ = _scene()
    start = truth.copy()
    start[:3, 3] += [0.03, -0.02, 0.06]
    start[:3, :3] = start[:3, :3] @ so3_exp(np.array([0.01, 0.0, -0.01]))
    for w in (0.0, 1.0):
        T = refine_pose_rgbd(K, world, uv, z if w else np.zeros_like(z), start, depth_weight=w, iterations=10)
        assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 1e-6
        assert np.max(reprojection_errors(K, invert_pose(T), world, uv)) < 1e-4


def test_depth_term_fixes_the_axial_error_that_pixel_noise_leaves():
    """Corners bunched in a narrow view (a corridor, one lit patch): with 1 px pixel noise PnP
    mixes the motion along the optical axis with rotation; measured depth (Kinect-like noise)
    pins it: the depth-aided estimate is closer to the truth on average."""
    errs = {0.0: [], 1.0: []}
    for seed in range(20):
        K, world, uv, z, truth, rng = _scene(seed, n=60, half_width=0.3)
        uvn = uv + rng.normal(0, 1.0, uv.shape)
        zn = z + rng.normal(0, 1.0, z.shape) * (0.003 + 0.0015 * z ** 2)
        for w in errs:
            T = refine_pose_rgbd(K, world, uvn, zn if w else np.zeros_like(zn), truth, depth_weight=w, iterations=10)
            errs[w].append(np.linalg.norm(T[:3, 3] - truth[:3, 3]))
    assert np.mean(errs[1.0]) < 0.7 * np.mean(errs[0.0])


def test_outliers_in_depth_are_damped_by_huber():
    K, world, uv, z, truth, rng = _scene(3)
    zb = z.copy()
    zb[:10] += 0.5  # ten grossly wrong depths (edges, multipath)
    T = refine_pose_rgbd(K, world, uv, zb, truth, depth_weight=1.0, iterations=10)
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.01


def test_defaults_and_validation():
    cfg = TrackConfig()
    assert cfg.depth_weight > 0 and cfg.map_point_fusion and cfg.rgbd_ransac_threshold_px == 1.0
    for bad in ({"depth_weight": -1.0}, {"rgbd_ransac_threshold_px": -0.5}):
        try:
            TrackConfig(**bad).validate()
        except ValueError:
            continue
        raise AssertionError(f"{bad} accepted")


def test_bench_phase_errors_and_ranking():
    from lowlight_mapper.bench.track import phase_rmse, ranking_table

    n = 100
    ref = {i: np.eye(4) for i in range(n)}
    for i in range(n):
        ref[i][:3, 3] = [0.01 * i, 0.002 * i, 0.0]
    est = {i: ref[i].copy() for i in range(n)}
    for i in range(60, n):  # the very dark phase is off by 2 cm in z
        est[i][:3, 3] = ref[i][:3, 3] + [0.0, 0.0, 0.02 * (1 if i % 2 else -1)]
    ph = phase_rmse(est, ref, n)
    assert ph[0] < 0.005 and ph[1] < 0.005 and 0.015 < ph[2] < 0.025
    summ = {("redkitchen-dark", "ours (klt)", "uvle"): {"ate_sim3": 0.03, "runs": [0.03, 0.031, 0.029]},
            ("redkitchen-dark", "ours (klt)", "none"): {"ate_sim3": 0.032, "runs": [0.032, 0.030, 0.033]},
            ("redkitchen-dark", "Open3D RGB-D odometry", "uvle"): {"ate_sim3": 0.035, "runs": [0.035]}}
    t = ranking_table(summ)
    rows = {r[0]: r for r in t.rows}
    assert rows["ours (klt) + none"][4] == "2/3"  # seed by seed: 0.03<0.032, 0.031>0.030, 0.029<0.033
    assert rows["Open3D RGB-D odometry + uvle"][4] == "3/3"
    assert abs(rows["ours (klt) + none"][3] - (-0.002)) < 1e-12
