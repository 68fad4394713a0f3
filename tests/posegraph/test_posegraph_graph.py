import numpy as np
import pytest

from tolerances import TOL

from jmvps.geometry import look_at
from jmvps.posegraph import (
    PoseGraphConfig,
    edge_residuals,
    incremental_pose_graph,
    make_edges,
    optimize_pose_graph,
    select_pairs,
)

N = 12


def _circle(n=N):
    return np.stack([look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0, 0, 0]) for a in np.linspace(0, 2 * np.pi, n, endpoint=False)])


def _exp(xi):
    v, w = xi[:3], xi[3:]
    th = np.linalg.norm(w)
    A = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    R = np.eye(3) + (np.sin(th) / th) * A + ((1 - np.cos(th)) / th**2) * A @ A if th > 0 else np.eye(3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, v
    return T


def _noise(rng, sigma_t, sigma_r):
    return _exp(np.concatenate([rng.normal(size=3) * sigma_t, rng.normal(size=3) * sigma_r]))


def _pairs(n=N):
    return sorted({(min(i, (i + k) % n), max(i, (i + k) % n)) for i in range(n) for k in (1, 2)})


def _errors(T_est, T_true):
    E = np.einsum("nij,njk->nik", np.linalg.inv(T_true), np.asarray(T_est, np.float64))
    R = E[:, :3, :3]
    skew = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    rot = np.arctan2(0.5 * np.linalg.norm(skew, axis=1), (np.trace(R, axis1=1, axis2=2) - 1) / 2)
    return rot, np.linalg.norm(E[:, :3, 3], axis=1)


def _edges(T_true, pairs, rng=None, sigma_t=0.0, sigma_r=0.0):
    meas = []
    for i, j in pairs:
        M = np.linalg.inv(T_true[i]) @ T_true[j]
        meas.append(M @ _noise(rng, sigma_t, sigma_r) if rng is not None else M)
    return make_edges([p[0] for p in pairs], [p[1] for p in pairs], np.stack(meas))


def test_residuals_vanish_at_truth(x64):
    T = _circle()
    e = _edges(T, _pairs())
    r = np.asarray(edge_residuals(T, e._replace(sqrt_information=np.broadcast_to(np.eye(6), (len(e.i), 6, 6)))))
    np.testing.assert_allclose(r, 0.0, **TOL[np.float64])
    # A known perturbation of pose j shows up as its rotation angle / translation.
    T2 = T.copy()
    T2[1] = T[1] @ _exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.01]))
    r = np.asarray(edge_residuals(T2, e._replace(sqrt_information=np.broadcast_to(np.eye(6), (len(e.i), 6, 6)))))
    np.testing.assert_allclose(np.linalg.norm(r[0, 3:]), 0.01, rtol=1e-6)


def test_loop_with_exact_constraints_returns_truth():
    T_true = _circle()
    rng = np.random.default_rng(0)
    T0 = T_true.copy()
    for k in range(1, N):
        T0[k] = _noise(rng, 0.003, 0.02) @ T_true[k]
    res = optimize_pose_graph(T0.astype(np.float32), _edges(T_true, _pairs()))
    rot, trans = _errors(res.T_world_cam, T_true)
    assert rot.max() < 1e-4 and trans.max() < 1e-5, (rot.max(), trans.max())
    np.testing.assert_array_equal(np.asarray(res.T_world_cam[0]), T0[0].astype(np.float32))
    assert float(res.cost_final) < 1e-6 * float(res.cost_initial)


def test_noisy_loop_beats_dead_reckoning(x64):
    T_true = _circle()
    rng = np.random.default_rng(1)
    sigma_t, sigma_r = 2e-4, 2e-3
    edges = _edges(T_true, _pairs(), rng, sigma_t, sigma_r)
    # Dead reckoning: chain the neighbour measurements.
    chained = [T_true[0]]
    for k in range(1, N):
        e = next(m for m, (i, j) in enumerate(zip(edges.i, edges.j)) if (i, j) == (k - 1, k))
        chained.append(chained[-1] @ np.asarray(edges.T_i_j[e]))
    chained = np.stack(chained)
    res = optimize_pose_graph(chained, edges)
    rot_c, trans_c = _errors(chained, T_true)
    rot, trans = _errors(res.T_world_cam, T_true)
    assert rot.max() < 0.6 * rot_c.max() and trans.max() < 0.6 * trans_c.max()
    assert rot.max() < 3 * sigma_r * np.sqrt(N) and trans.max() < 3 * sigma_t * np.sqrt(N)


def test_incremental_window_recovers_latest_poses():
    T_true = _circle()
    rng = np.random.default_rng(2)
    T0 = T_true.copy()
    cfg = PoseGraphConfig(window=4, max_anchors=4, max_edges=16)
    for k in range(N - 4, N):
        T0[k] = _noise(rng, 0.002, 0.01) @ T_true[k]
    res = incremental_pose_graph(T0.astype(np.float32), _edges(T_true, _pairs()), config=cfg)
    rot, trans = _errors(res.T_world_cam, T_true)
    assert rot.max() < 1e-4 and trans.max() < 1e-5, (rot, trans)
    np.testing.assert_array_equal(np.asarray(res.T_world_cam[: N - 4]), T0[: N - 4].astype(np.float32))
    # Early views (window not yet full) use the same compiled sub-problem and stay finite.
    res = incremental_pose_graph(T0[:3].astype(np.float32), _edges(T_true, [(0, 1), (1, 2), (0, 2)]), config=cfg)
    assert np.all(np.isfinite(res.T_world_cam))


def test_incremental_window_compiles_nothing_as_the_capture_grows():
    """One compiled solve for every view count (the session calls this after every stop; a device
    slice of a growing length or ``jnp.asarray`` of the growing ``(N, 4, 4)`` pose stack used to
    compile a small program per view)."""
    from jmvps.pipeline import CompileCounter

    T_true = _circle()
    rng = np.random.default_rng(3)
    T0 = np.stack([_noise(rng, 0.002, 0.01) @ T for T in T_true]).astype(np.float64)
    cfg = PoseGraphConfig(window=4, max_anchors=4, max_edges=16)
    counts = []
    for n in range(3, N + 1):
        edges = _edges(T_true[:n], [(i, j) for i, j in _pairs(n) if j < n])
        with CompileCounter() as cc:
            res = incremental_pose_graph(T0[:n], edges, config=cfg)
            np.asarray(res.T_world_cam)
        counts.append(cc.count)
        assert res.T_world_cam.shape == (n, 4, 4)
    assert counts[2:] == [0] * (len(counts) - 2), counts  # (the first calls may compile the solve)


def test_select_pairs_finds_neighbours_and_loop_closure():
    T = np.stack([look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0, 0, 0]) for a in np.radians(np.arange(36) * 10.0)])
    pairs = {tuple(p) for p in select_pairs(T)}
    assert {(0, 1), (0, 2), (34, 35)} <= pairs
    assert (0, 35) in pairs and (0, 34) in pairs  # the loop closes across the seam
    assert (0, 18) not in pairs  # opposite views do not overlap


def test_bad_edges_raise():
    T = _circle()
    with pytest.raises(ValueError, match="edge indices"):
        optimize_pose_graph(T, make_edges([0], [N], np.eye(4)[None]))
    with pytest.raises(ValueError, match="sqrt_information"):
        make_edges([0], [1], np.eye(4)[None], np.eye(5))
