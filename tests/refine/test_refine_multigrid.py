"""Tests of the multigrid preconditioner and of the solvers against a float64 sparse direct solve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from tolerances import TOL

from jmvps import refine as R
from jmvps.refine import _multigrid as MG
from jmvps.refine import _problem as P
from jmvps.refine import _solvers as S

# Agreement of a float32 solve with the float64 reference (issue 5: "agree to 1e-4 relative").
AGREE32 = 1e-4

# The functions under test, compiled once per shape and config and shared by the tests (the
# library runs them under jit: refine_depth's solve is jitted). Called eagerly, every operation of
# the hierarchy is dispatched and compiled on its own for each level's shape: the eager 37x45
# float64 CG solve took 22.5 s to its first result against 7.4 s jitted, and 2.9 s against 5 ms
# for a second call (same process, loaded 2-core machine).
solve = jax.jit(S.solve_grid_least_squares, static_argnames="config")
hierarchy_of = jax.jit(lambda p: MG.build_hierarchy(MG.stencil_from_problem(p)))
# Under jit the mask is traced, so refine_depth solves on the full frame (its reference here).
refine_full_frame = jax.jit(R.refine_depth, static_argnames="config")


def sparse_normal_equations(p):
    """``J`` and ``T`` of a GridLeastSquares assembled pair by pair (scipy, float64)."""
    a_h, c_h, t_h, a_v, c_v, t_v, rho, t_d = (np.asarray(v, np.float64) for v in p)
    H, W = rho.shape
    idx = np.arange(H * W).reshape(H, W)
    rows, cols, vals, T = [], [], [], []
    k = 0
    for a, c, t, q, pp in ((a_h, c_h, t_h, idx[:, 1:], idx[:, :-1]), (a_v, c_v, t_v, idx[1:, :], idx[:-1, :])):
        n = a.size
        r = k + np.arange(n)
        rows += [r, r]
        cols += [q.ravel(), pp.ravel()]
        vals += [a.ravel(), c.ravel()]
        T.append(t.ravel())
        k += n
    r = k + np.arange(H * W)
    rows.append(r)
    cols.append(idx.ravel())
    vals.append(rho.ravel())
    T.append(t_d.ravel())
    J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(k + H * W, H * W))
    return J, np.concatenate(T)


def sparse_solve(p):
    J, T = sparse_normal_equations(p)
    return spla.spsolve((J.T @ J).tocsc(), J.T @ T).reshape(np.shape(p.rho))


def eq3_problem(H, W, seed, dtype=np.float32, lam_low=0.3):
    """An Eq. 3 problem on a blob mask with a hole and a single-pixel island, random confidences
    (some near 1, so the prior weight hits its floor) and rough targets."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[:H, :W]
    mask = ((v - 0.45 * H) / (0.4 * H)) ** 2 + ((u - 0.5 * W) / (0.42 * W)) ** 2 < 1
    mask[H // 2 - 2:H // 2 + 1, W // 2:W // 2 + 3] = False  # hole
    mask[1, 1] = True  # island
    lam = np.where(mask, rng.uniform(lam_low, 0.999, (H, W)), 0.0)
    lam[rng.uniform(size=(H, W)) < 0.05] *= 0.1  # outliers
    rho = np.where(mask, np.maximum(1 - lam, 1e-2), 1.0)
    m_h, m_v = mask[:, 1:] & mask[:, :-1], mask[1:] & mask[:-1]
    w_h = np.where(m_h, np.minimum(lam[:, 1:], lam[:, :-1]), 0.0)
    w_v = np.where(m_v, np.minimum(lam[1:], lam[:-1]), 0.0)
    g_h = 0.05 * np.sin(u[:, 1:] / 7.0) + 0.01 * rng.standard_normal(w_h.shape)
    g_v = 0.04 * np.cos(v[1:] / 5.0) + 0.01 * rng.standard_normal(w_v.shape)
    p = P.GridLeastSquares(w_h, -w_h, w_h * g_h, w_v, -w_v, w_v * g_v, rho,
                           rho * np.where(mask, 0.02 * rng.standard_normal((H, W)), 0.0))
    return P.GridLeastSquares(*(jnp.asarray(x, dtype) for x in p)), mask


def test_galerkin_coarse_operator_equals_PtAP(x64):
    p, _ = eq3_problem(13, 18, 0, np.float64)  # odd height: padded aggregation
    A = jax.jit(MG.stencil_from_problem)(p)
    dense_A = np.asarray(jax.jit(MG._dense)(A))
    J, _ = sparse_normal_equations(p)
    np.testing.assert_allclose(dense_A, (J.T @ J).toarray(), **TOL[np.float64])
    np.testing.assert_allclose(np.asarray(A.m).ravel(), dense_A.sum(1), **TOL[np.float64])
    # Tentative prolongation: coarse (I, J) -> active fine pixels of block (2I.., 2J..).
    H, W = A.d.shape
    Hc, Wc = (H + 1) // 2, (W + 1) // 2
    act = np.asarray(A.active)
    Pm = np.zeros((H * W, Hc * Wc))
    for v in range(H):
        for u in range(W):
            if act[v, u]:
                Pm[v * W + u, (v // 2) * Wc + u // 2] = 1.0
    Ac = (Pm.T @ dense_A @ Pm)
    Ac[np.diag_indices_from(Ac)] = np.where(Pm.sum(0) > 0, np.diag(Ac), 1.0)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda A: MG._dense(MG._coarsen(A)))(A)), Ac, **TOL[np.float64])


def test_v_cycle_is_symmetric_positive_definite_and_contracts(x64):
    p, _ = eq3_problem(14, 19, 1, np.float64)
    h = hierarchy_of(p)
    assert len(h.levels) >= 2
    n = 14 * 19
    M = np.asarray(jax.jit(jax.vmap(lambda h, e: MG.v_cycle(h, e.reshape(14, 19)).ravel(), (None, 0)))(h, jnp.eye(n)))
    np.testing.assert_allclose(M, M.T, atol=1e-12 * np.abs(M).max())
    A = np.asarray(jax.jit(MG._dense)(h.levels[0]))
    # Eigenvalues of M A (similar to the symmetric A^1/2 M A^1/2): positive, and the error
    # propagation I - M A of one cycle is a contraction (||I - MA||_A < 1).
    ev = np.linalg.eigvals(M @ A).real
    assert ev.min() > 0.05 and ev.max() < 2.0


@pytest.mark.parametrize("method", ["cg", "lbfgs"])
def test_multigrid_solvers_match_sparse_direct_float64(x64, method):
    p, mask = eq3_problem(37, 45, 2, np.float64)
    x_ref = sparse_solve(p)
    x, info = solve(p, R.SolverConfig(method=method, tol=1e-12, max_steps=2000))
    assert bool(info.successful)
    np.testing.assert_allclose(np.asarray(x), x_ref, rtol=0, atol=1e-9 * np.abs(x_ref).max())
    # Outside the mask the correction is exactly 0 (rho = 1, t = 0, no pairs), island included.
    assert np.all(np.asarray(x)[~mask] == 0)


@pytest.mark.parametrize("method", ["cg", "lbfgs"])
@pytest.mark.parametrize("preconditioner", ["multigrid", "jacobi"])
def test_float32_solvers_agree_with_float64_reference(method, preconditioner):
    p, mask = eq3_problem(60, 75, 3)
    with jax.enable_x64(True):
        x_ref = sparse_solve(jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), p))
    x, info = solve(p, R.SolverConfig(method=method, preconditioner=preconditioner,
                                      tol=1e-6 if method == "cg" else 1e-5))
    assert bool(info.successful), (method, preconditioner)
    rel = np.linalg.norm(np.asarray(x, np.float64) - x_ref) / np.linalg.norm(x_ref)
    assert rel < AGREE32, (method, preconditioner, rel)


def test_multigrid_needs_far_fewer_iterations_than_jacobi():
    p, _ = eq3_problem(96, 110, 4, lam_low=0.97)  # prior weights near their floor: ill-conditioned
    _, mg = solve(p, R.SolverConfig(method="cg", tol=1e-5))
    _, jac = solve(p, R.SolverConfig(method="cg", tol=1e-5, preconditioner="jacobi"))
    assert bool(mg.successful) and bool(jac.successful)
    assert int(mg.num_steps) * 4 < int(jac.num_steps), (int(mg.num_steps), int(jac.num_steps))


def test_multigrid_solve_vmaps_and_handles_zero_rhs():
    p, _ = eq3_problem(20, 26, 5)
    p2 = p._replace(t_h=0 * p.t_h, t_v=0 * p.t_v, t_d=0 * p.t_d)  # zero right-hand side
    batch = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), p, p2)
    f = jax.jit(jax.vmap(lambda q: S.solve_grid_least_squares(q, R.SolverConfig(tol=1e-6))[0]))
    xb = np.asarray(f(batch))
    x0, _ = solve(p, R.SolverConfig(tol=1e-6))
    np.testing.assert_allclose(xb[0], np.asarray(x0), rtol=1e-5, atol=1e-7)
    assert np.all(xb[1] == 0)


def test_bad_preconditioner_name():
    with pytest.raises(ValueError, match="preconditioner"):
        R.SolverConfig(preconditioner="ilu")


def test_concrete_mask_solves_on_its_box_and_matches_full_frame():
    from jmvps.geometry import intrinsics
    H, W = 70, 90
    K = np.asarray(intrinsics(80.0, 75.0, 44.3, 36.1))
    v, u = np.mgrid[:H, :W]
    mask = ((v - 20) / 14.0) ** 2 + ((u - 70) / 17.0) ** 2 < 1  # near the top-right corner
    assert R._refine._mask_box(mask, (H, W)) is not None
    rng = np.random.default_rng(6)
    n = np.stack([0.2 * np.sin(u / 9.0), 0.15 * np.cos(v / 7.0), -np.ones((H, W))], -1)
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    prior = np.where(mask, 0.3 * np.exp(0.02 * rng.standard_normal((H, W))), 0.0).astype(np.float32)
    lam = np.where(mask, rng.uniform(0.5, 0.99, (H, W)), 0.0).astype(np.float32)
    c = R.RefineConfig(solver=R.SolverConfig(tol=1e-6))
    boxed = R.refine_depth(prior, n, lam, mask, K, c)  # concrete: cropped solve
    full = refine_full_frame(prior, n, lam, mask, K, c)  # traced: full frame
    assert boxed.depth.shape == (H, W)
    zpd = np.log(np.where(mask, prior, 1.0))
    d_b, d_f = np.asarray(boxed.log_depth) - zpd * mask, np.asarray(full.log_depth) - zpd * mask
    assert np.linalg.norm(d_b - d_f) / np.linalg.norm(d_f) < AGREE32
    assert np.all(np.asarray(boxed.depth)[~mask] == 0)
    np.testing.assert_allclose(np.asarray(boxed.confidence), np.asarray(full.confidence), **TOL[np.float32])


def test_mask_box_moving_object_compiles_once():
    """The box's position is traced: the same object at another place in the frame reuses the
    compiled solve (the pipeline's masks move from view to view)."""
    from jmvps.geometry import intrinsics
    H, W = 70, 90  # the frame of the test above: their full-frame reference compiles once for both
    K = np.asarray(intrinsics(70.0, 66.0, 40.3, 31.7))
    v, u = np.mgrid[:H, :W]
    n = np.broadcast_to(np.asarray([0.1, -0.05, -1.0], np.float32) / np.float32(np.sqrt(1.0125)), (H, W, 3))
    c = R.RefineConfig(solver=R.SolverConfig(tol=1e-6))
    outs = []
    for cv, cu in [(20, 25), (40, 52), (22, 50)]:
        mask = ((v - cv) / 11.0) ** 2 + ((u - cu) / 13.0) ** 2 < 1
        box = R._refine._mask_box(mask, (H, W))
        assert box is not None and box[2:] == (32, 32)
        prior = np.where(mask, 0.3, 0.0).astype(np.float32)
        lam = np.where(mask, 0.9, 0.0).astype(np.float32)
        before = R._refine._solve_on_box._cache_size()
        out = R.refine_depth(prior, n, lam, mask, K, c)
        outs.append((mask, np.asarray(out.depth)))
        if len(outs) > 1:
            assert R._refine._solve_on_box._cache_size() == before, "a moved box recompiled"
        # same minimiser as the full-frame (traced) solve, at every position
        full = refine_full_frame(prior, n, lam, mask, K, c)  # one compilation for the three positions
        np.testing.assert_allclose(np.asarray(out.depth), np.asarray(full.depth), rtol=1e-4, atol=1e-6)
        assert np.all(np.asarray(out.depth)[~mask] == 0)
