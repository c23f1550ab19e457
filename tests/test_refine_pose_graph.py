"""The loop-closure pose graph: its Jacobian is SciPy's finite differences entry for entry, and it closes a loop."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.geometry import invert_pose
from lowlight_mapper.refine.loops import _pose_graph_problem, odometry_edges, optimise_pose_graph


def _pose(rng, rot_deg=10.0, trans=1.0):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rot_deg) * rng.normal(size=3)).as_matrix()
    T[:3, 3] = trans * rng.normal(size=3)
    return T


def _circle(n=40, radius=3.0):
    """Keyframes on a circle looking outwards: a walk that returns to its start."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        T = np.eye(4)
        c, s = np.cos(a), np.sin(a)
        T[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T[:3, 3] = [radius * s, 0.0, radius * c]
        out.append(T)
    return np.array(out)


@pytest.mark.parametrize("sim3", [False, True])
def test_jacobian_equals_scipy_sparse_differences(sim3):
    from scipy.optimize._numdiff import approx_derivative
    from scipy.sparse import lil_matrix

    rng = np.random.default_rng(3)
    K = 25
    T0 = np.array([_pose(rng) for _ in range(K)])
    edges = [(k, k + 1, _pose(rng, 2, 0.1)) for k in range(K - 1)]
    n_odo = len(edges)
    edges += [(0, 20, _pose(rng, 2, 0.1)), (3, 17, _pose(rng, 2, 0.1)), (24, 5, _pose(rng, 2, 0.1))]
    if sim3:  # a loop with a scale drift
        edges[-1][2][:3, :3] *= 1.03
    resid, jac, nodes, n = _pose_graph_problem(T0, edges, n_odo, 0.5, 0.02, 0.01, sim3, 0, 2.0)
    dof = 7 if sim3 else 6
    assert n == dof * (K - 1)
    pattern = lil_matrix((dof * len(edges), n), dtype=np.int8)
    for e, (i, j, _) in enumerate(edges):
        for node in (i, j):
            if node:
                pattern[dof * e:dof * e + dof, dof * (node - 1):dof * node] = 1
    for x in (np.zeros(n), 0.05 * rng.normal(size=n)):
        ours = jac(x).toarray()
        ref = approx_derivative(resid, x, method="2-point", sparsity=pattern.tocsr()).toarray()
        assert np.array_equal(ours, ref)  # bit for bit: the same steps, the same edge arithmetic
        assert np.abs(ours).max() > 1.0
    assert np.allclose(nodes(np.zeros(n)), T0)


def test_loop_edge_closes_a_drifted_circle():
    truth = _circle()
    K = len(truth)
    rng = np.random.default_rng(0)
    # odometry with a steady yaw bias and noise: the walk ends 10-20 cm from where it started
    drifted = [truth[0]]
    for k in range(1, K):
        step = invert_pose(truth[k - 1]) @ truth[k]
        bias = np.eye(4)
        a = np.radians(0.15)
        bias[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        bias[:3, 3] = 0.002 * rng.normal(size=3)
        drifted.append(drifted[-1] @ step @ bias)
    drifted = np.array(drifted)
    err_before = np.linalg.norm(drifted[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert 0.05 < err_before[-1] < 0.5
    odo = odometry_edges(drifted, np.zeros(K, int))
    loop = [(0, K - 1, invert_pose(truth[0]) @ truth[K - 1])]  # a revisit: the true relative pose of the ends
    out = optimise_pose_graph(drifted, odo, loop)
    err_after = np.linalg.norm(out[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert np.allclose(out[0], drifted[0])  # the gauge node stays
    assert err_after[-1] < 0.15 * err_before[-1]
    assert err_after.max() < 0.5 * err_before.max()
    R = out[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-9)  # rigid poses out
    assert np.array_equal(optimise_pose_graph(drifted, odo, []), drifted)  # no loop: nothing to do
