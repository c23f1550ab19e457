"""The pose convention helpers: rotations, inverses, Umeyama, interpolation, association, TUM io."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.errors import InputError
from lowlight_mapper.geometry import (Intrinsics, Sim3, Trajectory, associate_timestamps, interpolate_poses,
                                      invert_pose, make_pose, matrix_to_quat_xyzw, quat_xyzw_to_matrix,
                                      rotation_angle_deg, so3_exp, so3_log, transform_points, umeyama)


def test_quaternion_round_trip_and_convention():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    R = quat_xyzw_to_matrix(q)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", R, R), np.tile(np.eye(3), (50, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat_xyzw(R), q, atol=1e-12)
    # 90 degrees about z, x y z w order: x axis -> y axis
    Rz = quat_xyzw_to_matrix(np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]))
    np.testing.assert_allclose(Rz @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_invert_pose_and_log_exp():
    rng = np.random.default_rng(1)
    for _ in range(10):
        w = rng.normal(size=3)
        T = make_pose(so3_exp(w), rng.normal(size=3))
        np.testing.assert_allclose(T @ invert_pose(T), np.eye(4), atol=1e-12)
        if np.linalg.norm(w) < np.pi:
            np.testing.assert_allclose(so3_log(T[:3, :3]), w, atol=1e-9)
            assert rotation_angle_deg(T[:3, :3]) == pytest.approx(np.degrees(np.linalg.norm(w)))
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(invert_pose(T), transform_points(T, p)), p, atol=1e-12)


def test_umeyama_recovers_sim3_and_rejects_bad_input():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(30, 3))
    S = Sim3(2.5, so3_exp([0.3, -1.0, 2.0]), np.array([1.0, -2.0, 0.5]))
    dst = S.apply_points(src)
    est = umeyama(src, dst)
    assert est.s == pytest.approx(2.5)
    np.testing.assert_allclose(est.R, S.R, atol=1e-10)
    np.testing.assert_allclose(est.t, S.t, atol=1e-10)
    rig = umeyama(src, dst, with_scale=False)
    assert rig.s == 1.0 and np.linalg.det(rig.R) == pytest.approx(1.0)
    np.testing.assert_allclose(S.inverse().apply_points(dst), src, atol=1e-12)
    with pytest.raises(ValueError):
        umeyama(src[:2], dst[:2])
    # poses: rotation stays orthonormal under a scaled alignment
    T = np.stack([make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(4)])
    A = S.apply_poses(T)
    np.testing.assert_allclose(A[:, :3, 3], S.apply_points(T[:, :3, 3]), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(A[:, :3, :3]), 1.0, atol=1e-12)


def test_interpolate_poses_midpoint_and_clamp():
    T0 = make_pose(np.eye(3), [0, 0, 0])
    T1 = make_pose(so3_exp([0, 0, np.pi / 2]), [2, 0, 0])
    out = interpolate_poses(np.array([0.0, 1.0]), np.stack([T0, T1]), np.array([0.5, -1.0, 3.0]))
    np.testing.assert_allclose(out[0][:3, 3], [1, 0, 0])
    assert rotation_angle_deg(out[0][:3, :3]) == pytest.approx(45.0)
    np.testing.assert_allclose(out[1], T0)
    np.testing.assert_allclose(out[2], T1, atol=1e-12)


def test_associate_one_to_one_nearest():
    a = np.array([0.0, 0.1, 0.2, 0.3])
    b = np.array([0.005, 0.095, 0.098, 0.5])
    ia, ib = associate_timestamps(a, b, max_diff=0.02)
    assert list(zip(ia, ib)) == [(0, 0), (1, 2)]  # 0.098 is the closer one; 0.095 left unmatched
    ia, ib = associate_timestamps(a, b, max_diff=0.02, offset=0.2)
    assert list(zip(ia, ib)) == [(2, 0), (3, 2)]


def test_tum_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(3)
    T = np.stack([make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(7)])
    tr = Trajectory(np.arange(7) * 0.1 + 1e9, T)
    p = tr.write_tum(tmp_path / "a.tum", header="hello")
    back = Trajectory.read_tum(p)
    np.testing.assert_allclose(back.world_from_cam, T, atol=1e-8)
    np.testing.assert_allclose(back.timestamps, tr.timestamps, atol=1e-9)
    assert not (tmp_path / "a.tum.tmp").exists()
    (tmp_path / "b.tum").write_text("1 2 3\n")
    with pytest.raises(InputError, match="line 1"):
        Trajectory.read_tum(tmp_path / "b.tum")
    (tmp_path / "c.tum").write_text("0 0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match="zero-length"):
        Trajectory.read_tum(tmp_path / "c.tum")
    with pytest.raises(InputError, match="not found"):
        Trajectory.read_tum(tmp_path / "none.tum")


def test_intrinsics_scaled_and_projection():
    k = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    h = k.scaled(0.5)
    assert (h.width, h.height, h.fx, h.cx, h.cy) == (320, 240, 250.0, 159.5, 119.5)
    uv = np.array([[100.0, 50.0], [400.0, 300.0]])
    z = np.array([2.0, 3.0])
    np.testing.assert_allclose(k.project(k.backproject(uv, z)), uv)
    assert Intrinsics.from_dict(k.to_dict()) == k


def test_so3_exp_closed_form_matches_scipy_at_every_angle():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    for angle in (0.0, 1e-12, 1e-9, 1e-7, 1e-4, 0.3, 1.0, 3.1, np.pi):
        w = rng.normal(size=3)
        w *= angle / np.linalg.norm(w)
        R = so3_exp(w)
        assert R.shape == (3, 3)
        np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-15)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    stack = rng.normal(size=(4, 3))
    np.testing.assert_allclose(so3_exp(stack), Rotation.from_rotvec(stack).as_matrix(), atol=1e-15)
