"""Edge padding and ahead-of-time compilation of the global pose-graph solve (the end stage pads
the edges to the candidate pair count and compiles the solve while the pairs are registered)."""

import numpy as np

from tolerances import TOL

from jmvps.geometry import look_at
from jmvps.pipeline import CompileCounter
from jmvps.posegraph import make_edges, optimize_pose_graph, pad_edges, precompile_optimize

N = 10


def _loop(n=N, seed=0):
    """A circle of cameras, noisy starting poses and exact relative poses of neighbour pairs."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    T = np.stack([look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0, 0, 0]) for a in angles])
    pairs = sorted({(min(i, (i + k) % n), max(i, (i + k) % n)) for i in range(n) for k in (1, 2)})
    edges = make_edges([p[0] for p in pairs], [p[1] for p in pairs], np.stack([np.linalg.inv(T[i]) @ T[j] for i, j in pairs]))
    T0 = T.copy()
    for k in range(1, n):
        T0[k, :3, 3] += rng.normal(size=3) * 0.002
    return T, T0, edges


def test_padded_edges_are_unused():
    T, T0, edges = _loop()
    E = len(edges.i)
    padded = pad_edges(edges, E + 7)
    assert len(padded.i) == E + 7
    np.testing.assert_array_equal(np.asarray(padded.sqrt_information[E:]), 0.0)
    np.testing.assert_array_equal(np.asarray(padded.i[:E]), np.asarray(edges.i))
    plain = optimize_pose_graph(T0, edges)
    res = optimize_pose_graph(T0, edges, num_edges=E + 7)
    np.testing.assert_allclose(np.asarray(res.T_world_cam), np.asarray(plain.T_world_cam), **TOL[np.float32])
    np.testing.assert_allclose(float(res.cost_final), float(plain.cost_final), rtol=1e-5, atol=1e-9)
    # the solve moved the poses (so the comparison above is not between two copies of T0)
    assert np.abs(np.asarray(plain.T_world_cam) - T0).max() > 1e-3
    # an edge with information is not padding: the same count with a wrong measurement differs
    bogus = make_edges(np.r_[edges.i, 0], np.r_[edges.j, 1], np.concatenate([edges.T_i_j, np.eye(4)[None]]))
    other = optimize_pose_graph(T0, bogus, num_edges=E + 7)
    assert np.abs(np.asarray(other.T_world_cam) - np.asarray(plain.T_world_cam)).max() > 1e-4


def test_precompiled_solve_is_not_compiled_again():
    T, T0, edges = _loop(n=N + 1, seed=1)  # shapes no other test uses
    E = len(edges.i) + 3
    with CompileCounter() as first:
        precompile_optimize(N + 1, E)
    assert first.count >= 2  # the cost and the solve
    with CompileCounter() as cc:
        res = optimize_pose_graph(T0, edges, num_edges=E)
        np.asarray(res.T_world_cam)
    assert cc.count == 0, cc.count
    # without padding to the precompiled count the call compiles (the check above can fail)
    with CompileCounter() as cc:
        np.asarray(optimize_pose_graph(T0, edges, num_edges=E + 1).T_world_cam)
    assert cc.count >= 1
