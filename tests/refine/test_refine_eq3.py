"""Tests of the log-depth refinement (paper Eq. 3), its baselines and solvers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import refine as R
from jmvps.geometry import normals_to_log_depth_gradients, pixel_rays, safe_normalize

# Tolerances per dtype (one table, see STYLE.md).
TOL = {np.float32: dict(agree=1e-4), np.float64: dict(solve=1e-11, grad=1e-5)}

H, W = 24, 32
K = np.array([[41.0, 0.0, 15.3], [0.0, 37.0, 11.8], [0.0, 0.0, 1.0]])  # fx != fy, cx != cy, H != W


def _rays(K, H, W):
    return np.asarray(pixel_rays(jnp.asarray(K, jnp.float64), H, W)) if jax.config.jax_enable_x64 else \
        np.asarray(pixel_rays(jnp.asarray(K, jnp.float32), H, W), np.float64)


def analytic_sphere(K, H, W, centre=(0.006, -0.004, 0.1), radius=0.045):
    """Exact z-depth, normals and mask of a sphere by ray intersection (plain numpy, float64)."""
    r = _rays(K, H, W)
    c = np.asarray(centre)
    a = np.sum(r * r, -1)
    b = -2.0 * (r @ c)
    cc = c @ c - radius**2
    disc = b * b - 4 * a * cc
    mask = disc > 0
    t = np.where(mask, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    n = np.where(mask[..., None], (t[..., None] * r - c) / radius, 0.0)
    return t, n, mask


def analytic_plane(K, H, W, normal=(0.25, -0.3, -1.0), point=(0.0, 0.0, 0.1)):
    """A tilted plane n.X = n.X0 seen by the camera: exact depth and normals."""
    r = _rays(K, H, W)
    n = np.asarray(normal) / np.linalg.norm(normal)
    z = (n @ np.asarray(point)) / (r @ n)
    return z, np.broadcast_to(n, (H, W, 3)).copy(), np.ones((H, W), bool)


def zero_mean_bias(mask, amp=0.03):
    v, u = np.mgrid[:mask.shape[0], :mask.shape[1]]
    b = amp * np.sin(u / 5.0) + 0.6 * amp * np.cos(v / 4.0 + 0.3)
    return b - b[mask].mean()


def ard(depth, gt, mask):
    return float(np.mean(np.abs(np.asarray(depth)[mask] - gt[mask]) / gt[mask]))


def cfg(method="cg", **kw):
    return R.RefineConfig(solver=R.SolverConfig(method=method, tol=kw.pop("tol", 1e-6), max_steps=5000), **kw)


# Shared configs (each distinct config / shape compiles the solver once; keep them few).
CONFIGS = {"cg": cfg("cg"), "lbfgs": cfg("lbfgs")}
# refine_depth under jit (traced mask: the full-frame solve), one function for all tests so that a
# shape and config compile once (a new `jax.jit(lambda ...)` per call compiled anew each time).
refine_jit = jax.jit(R.refine_depth, static_argnames="config")


# --- plain dense reference of Eq. 3 (no solver, no scaling) -------------------------------------


def dense_eq3(zeta_pd, g, lam, mask, floor):
    """Builds J, T of Eq. 3 pair by pair and solves the normal equations densely (float64)."""
    Hh, Ww = mask.shape
    idx = lambda v, u: v * Ww + u  # noqa: E731
    rows, targets = [], []
    for v in range(Hh):
        for u in range(Ww):
            for dv, du, comp in ((0, 1, 0), (1, 0, 1)):
                v2, u2 = v + dv, u + du
                if v2 >= Hh or u2 >= Ww or not (mask[v, u] and mask[v2, u2]):
                    continue
                w = min(lam[v, u], lam[v2, u2])
                row = np.zeros(Hh * Ww)
                row[idx(v2, u2)] += w
                row[idx(v, u)] -= w
                rows.append(row)
                targets.append(w * 0.5 * (g[v, u, comp] + g[v2, u2, comp]))
    for v in range(Hh):
        for u in range(Ww):
            row = np.zeros(Hh * Ww)
            rho = max(1 - lam[v, u], floor) if mask[v, u] else 1.0
            row[idx(v, u)] = rho
            rows.append(row)
            targets.append(rho * (zeta_pd[v, u] if mask[v, u] else 0.0))
    J, T = np.array(rows), np.array(targets)
    return np.linalg.solve(J.T @ J, J.T @ T).reshape(Hh, Ww)


def test_matches_dense_reference():
    z, n, m = analytic_sphere(K, 10, 13)
    m[4, 5] = False  # a hole
    rng = np.random.default_rng(1)
    lam = np.where(m, rng.uniform(0.2, 0.95, m.shape), 0.0)
    prior = np.where(m, z * np.exp(0.02 * rng.standard_normal(m.shape)), 0.0)
    c = cfg(min_cos=1e-3, grazing_cos=2e-3)
    res = R.refine_depth(prior.astype(np.float32), n.astype(np.float32), lam.astype(np.float32), m, K, c)
    lam_eff = np.asarray(res.confidence, np.float64)
    g = np.asarray(normals_to_log_depth_gradients(jnp.asarray(n, jnp.float32), jnp.asarray(K, jnp.float32), 1e-3)[0], np.float64)
    zeta_ref = dense_eq3(np.log(np.where(m, prior, 1.0)), g, lam_eff, m, c.confidence_floor)
    np.testing.assert_allclose(np.asarray(res.log_depth)[m], zeta_ref[m], atol=2e-5)
    assert np.all(np.asarray(res.depth)[~m] == 0)


def test_channel_gradients_match_geometry():
    """The refinement's per-channel normal -> log-depth-gradient code equals jmvps.geometry's
    (renormalisation, grazing test, clamped n.r), with non-unit, zero, NaN and grazing normals."""
    rng = np.random.default_rng(3)
    Hh, Ww = 9, 11
    n = rng.standard_normal((Hh, Ww, 3)) * rng.uniform(0.5, 2.0, (Hh, Ww, 1))
    n[..., 2] = -np.abs(n[..., 2])
    n[0, 0] = 0.0
    n[1, 2, 1] = np.nan
    r = np.asarray(pixel_rays(jnp.asarray(K), Hh, Ww))
    t = np.cross(r[3, 4], [0.0, 1.0, 0.0])
    n[3, 4] = t / np.linalg.norm(t) + 1e-3 * r[3, 4]  # grazing
    mask = np.ones((Hh, Ww), bool)
    mask[2, 2] = False
    c = cfg()
    (gu, gv), usable, weight = R._refine._normal_gradients(jnp.asarray(n, jnp.float32), jnp.asarray(mask),
                                                           jnp.asarray(K, jnp.float32), c)
    finite = np.all(np.isfinite(n), -1)
    nu = np.asarray(safe_normalize(jnp.asarray(np.where(finite[..., None], n, 0.0), jnp.float32)))
    g, valid = normals_to_log_depth_gradients(jnp.asarray(nu), jnp.asarray(K, jnp.float32), c.min_cos)
    want = mask & finite & (np.linalg.norm(np.where(finite[..., None], n, 0.0), axis=-1) > 1e-6) & np.asarray(valid)
    assert not want[3, 4] and not want[0, 0] and not want[1, 2] and not want[2, 2] and want.sum() > 90
    np.testing.assert_array_equal(np.asarray(usable), want)
    np.testing.assert_allclose(np.asarray(gu), np.where(want, np.asarray(g)[..., 0], 0.0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(gv), np.where(want, np.asarray(g)[..., 1], 0.0), rtol=1e-5, atol=1e-6)
    cos = np.abs(np.sum(nu * r, -1)) / np.linalg.norm(r, axis=-1)
    t = np.clip((cos - c.min_cos) / (c.grazing_cos - c.min_cos), 0, 1)
    np.testing.assert_allclose(np.asarray(weight), np.where(want, t * t * (3 - 2 * t), 0.0), rtol=1e-5, atol=1e-6)


def test_plane_exact_normals_biased_prior_recovers_surface():
    z, n, m = analytic_plane(K, H, W)
    prior = z * np.exp(zero_mean_bias(m))
    for method in ("cg", "lbfgs"):
        res = R.refine_depth(prior.astype(np.float32), n.astype(np.float32), np.ones((H, W), np.float32), m, K,
                             CONFIGS[method])
        assert ard(prior, z, m) > 0.01
        assert ard(res.depth, z, m) < 5e-4, method


def test_cut_pairs_keep_a_depth_step():
    """Two tilted planes side by side with a 2 cm step between them (an occluding edge, exact
    normals and prior): without cuts Eq. 3 integrates the normals across the step and pulls the
    two planes towards each other (the prior weighs 1 - Lambda, small); with the step's pairs cut
    (plain reference: the pairs whose two pixels lie on different planes) the solution is the
    exact depth, and the cuts image matches its definition pair by pair."""
    z1, n1, _ = analytic_plane(K, H, W, point=(0.0, 0.0, 0.1))
    z2, n2, _ = analytic_plane(K, H, W, point=(0.0, 0.0, 0.12))
    right = np.arange(W)[None, :] >= 17
    right = np.broadcast_to(right, (H, W))
    z = np.where(right, z2, z1)
    n = np.where(right[..., None], n2, n1)
    m = np.ones((H, W), bool)
    conf = np.full((H, W), 0.9, np.float32)
    cut_h = right[:, 1:] != right[:, :-1]  # (H, W - 1)
    cut_v = right[1:, :] != right[:-1, :]  # (H - 1, W): none
    cuts = np.asarray(R.pair_cuts(cut_h, cut_v))
    for v in range(H):
        for u in range(W):
            assert cuts[v, u, 0] == (u + 1 < W and right[v, u] != right[v, u + 1])
            assert not cuts[v, u, 1]
    args = (z.astype(np.float32), n.astype(np.float32), conf, m, K, CONFIGS["cg"])
    plain = R.refine_depth(*args)
    cut = R.refine_depth(*args, cuts=cuts)
    assert ard(plain.depth, z, m) > 0.01
    assert ard(cut.depth, z, m) < 1e-4
    with pytest.raises(ValueError, match="cuts"):
        R.refine_depth(*args, cuts=cuts[:, :-1])
    with pytest.raises(ValueError, match="cut_h"):
        R.pair_cuts(cut_h[:, :-1], cut_v)


def test_sphere_exact_normals_biased_prior_recovers_shape():
    z, n, m = analytic_sphere(K, H, W)
    b = zero_mean_bias(m)
    prior = np.where(m, z * np.exp(b), 0.0)
    res = R.refine_depth(prior.astype(np.float32), n.astype(np.float32), m.astype(np.float32), m, K)
    # Exact normals fix the shape up to the one free constant of log-depth, which the prior's
    # weight rho = max(1 - Lambda, floor) sets (large on the grazing, low-confidence pixels).
    inner = m & (np.asarray(res.confidence) > 0.99)
    err = np.asarray(res.log_depth, np.float64)[inner] - np.log(z[inner])
    assert np.std(b[inner]) > 0.015
    assert np.std(err) < 0.05 * np.std(b[inner])


def test_lambda_zero_returns_prior():
    z, n, m = analytic_sphere(K, H, W)
    prior = np.where(m, z * np.exp(zero_mean_bias(m)), 0.0).astype(np.float32)
    for method in ("cg", "lbfgs"):
        res = R.refine_depth(prior, n.astype(np.float32), np.zeros((H, W), np.float32), m, K, CONFIGS[method])
        np.testing.assert_allclose(np.asarray(res.depth), prior, rtol=1e-6, atol=0)


def test_mask_with_holes_and_single_pixel_island_stay_finite():
    z, n, m = analytic_sphere(K, H, W, radius=0.03)
    assert not m[1:4, 1:4].any()
    m = m.copy()
    m[11:14, 14:17] = False  # hole
    m[2, 2] = True          # single-pixel island far from the object (no pairs)
    z[2, 2] = 0.2
    n[2, 2] = [0.0, 0.0, -1.0]
    prior = np.where(m, z * np.exp(zero_mean_bias(m)), 0.0).astype(np.float32)
    lam = np.where(m, 0.99, 0.0).astype(np.float32)
    for method in ("cg", "lbfgs"):
        res = R.refine_depth(prior, n.astype(np.float32), lam, m, K, CONFIGS[method])
        d = np.asarray(res.depth)
        assert np.all(np.isfinite(d)) and np.all(d[m] > 0) and np.all(d[~m] == 0)
        np.testing.assert_allclose(d[2, 2], prior[2, 2], rtol=1e-5)  # island keeps its prior


def test_jit_and_vmap_over_views():
    z, n, m = analytic_sphere(K, H, W)
    priors = np.stack([np.where(m, z * np.exp(s * zero_mean_bias(m)), 0.0) for s in (0.5, 1.0, 1.5)]).astype(np.float32)
    lam = np.where(m, 0.9, 0.0).astype(np.float32)
    c = CONFIGS["cg"]
    f = lambda d: refine_jit(d, n.astype(np.float32), lam, m, K, c).depth  # noqa: E731
    batched = jax.vmap(f)(priors)
    for i in range(3):
        single = R.refine_depth(priors[i], n.astype(np.float32), lam, m, K, c).depth
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single), rtol=2e-5)


def test_cg_and_lbfgs_agree():
    z, n, m = analytic_sphere(K, H, W)
    rng = np.random.default_rng(0)
    prior = np.where(m, z * np.exp(zero_mean_bias(m)), 0.0).astype(np.float32)
    lam = np.where(m, rng.uniform(0.5, 0.99, m.shape), 0.0).astype(np.float32)
    out = {}
    for method in ("cg", "lbfgs"):
        res = R.refine_depth(prior, n.astype(np.float32), lam, m, K, CONFIGS[method])
        assert bool(res.info.successful), method
        out[method] = np.asarray(res.log_depth) - np.log(np.where(m, prior, 1.0)) * m
    rel = np.linalg.norm(out["cg"] - out["lbfgs"]) / np.linalg.norm(out["cg"])
    assert rel < TOL[np.float32]["agree"]


def test_bad_inputs():
    z, n, m = analytic_sphere(K, H, W)
    prior = np.where(m, z, 0.0).astype(np.float32)
    lam = np.where(m, 0.9, 0.0).astype(np.float32)
    nf = n.astype(np.float32)
    v, u = np.argwhere(m)[len(np.argwhere(m)) // 2]
    C = CONFIGS["cg"]
    for bad_value in (np.nan, 0.0, -0.1):
        bad = prior.copy()
        bad[v, u] = bad_value
        with pytest.raises(ValueError, match="depth_prior"):
            R.refine_depth(bad, nf, lam, m, K, C)
        with pytest.raises(Exception, match="depth_prior"):
            jax.block_until_ready(refine_jit(bad, nf, lam, m, K, C).depth)
    # Outside the mask anything goes.
    ok = prior.copy()
    ok[0, 0] = np.nan
    assert np.all(np.isfinite(np.asarray(R.refine_depth(ok, nf, lam, m, K, C).depth)))
    # Non-unit normals are renormalised: same result as unit normals.
    a = R.refine_depth(prior, nf, lam, m, K, C).depth
    b = R.refine_depth(prior, 3.0 * nf, lam, m, K, C).depth
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5)
    # NaN / zero normals and NaN confidence fall back to the prior there, never NaN depth.
    nn = nf.copy()
    nn[v, u] = np.nan
    nn[v, u + 1] = 0.0
    ll = lam.copy()
    ll[v + 1, u] = np.nan
    d = np.asarray(R.refine_depth(prior, nn, ll, m, K, C).depth)
    assert np.all(np.isfinite(d)) and np.all(d[m] > 0)
    # All-zero mask: all zeros, finite.
    d = np.asarray(R.refine_depth(prior, nf, lam, np.zeros_like(m), K, C).depth)
    assert np.all(d == 0)
    # Shape errors name the input.
    with pytest.raises(ValueError, match="normals"):
        R.refine_depth(prior, nf[..., :2], lam, m, K, C)
    with pytest.raises(ValueError, match="confidence"):
        R.refine_depth(prior, nf, lam[:-1], m, K, C)
    with pytest.raises(ValueError, match="confidence_floor"):
        R.RefineConfig(confidence_floor=0.0)


def test_traced_checks_off_leaves_no_host_callback():
    """``RefineConfig(traced_checks=False)``: the jitted refinement holds no host callback (a
    program around it, ``jmvps.step``, can then enter JAX's persistent compilation cache) and
    gives the same depth for a valid prior; by default the runtime check is there."""
    import dataclasses

    z, n, m = analytic_sphere(K, H, W)
    prior = np.where(m, z, 0.0).astype(np.float32)
    lam = np.where(m, 0.9, 0.0).astype(np.float32)
    nf = n.astype(np.float32)
    on = CONFIGS["cg"]
    off = dataclasses.replace(on, traced_checks=False)
    text = lambda c: jax.jit(lambda *a: R.refine_depth(*a, c).depth).lower(prior, nf, lam, m, K).as_text()  # noqa: E731
    assert "callback" in text(on)
    assert "callback" not in text(off)
    np.testing.assert_array_equal(np.asarray(refine_jit(prior, nf, lam, m, K, on).depth),
                                  np.asarray(refine_jit(prior, nf, lam, m, K, off).depth))


def test_grazing_normals_lower_confidence():
    z, n, m = analytic_sphere(K, H, W)
    lam = R.effective_confidence(n.astype(np.float32), np.where(m, 1.0, 0.0), m, K, R.RefineConfig())
    r = _rays(K, H, W)
    cos = np.abs(np.sum(n * r, -1)) / np.linalg.norm(r, axis=-1)
    lam = np.asarray(lam)
    assert np.all(lam[m & (cos < 0.05)] == 0)
    assert np.all(lam[m & (cos > 0.25)] == 1)
    assert np.all((lam[m] >= 0) & (lam[m] <= 1))


def test_baselines_smoke_and_orders():
    z, n, m = analytic_plane(K, H, W)
    prior = (z * np.exp(zero_mean_bias(m))).astype(np.float32)
    nf = n.astype(np.float32)
    e_prior = ard(prior, z, m)
    ones = np.ones((H, W), np.float32)
    e_eq2 = ard(R.refine_depth_eq2(prior, nf, ones, m, K).depth, z, m)
    # value as a float32 scalar, the type of the default (the mask mean): one compilation for the
    # three calls (a Python float is weakly typed and compiled a second program)
    value = np.float32(0.95)
    e_const = ard(R.refine_depth_constant_confidence(prior, nf, ones, m, K, value=value).depth, z, m)
    # Default constant = the mask mean of the confidence: a uniform map gives exactly that value.
    np.testing.assert_allclose(
        np.asarray(R.refine_depth_constant_confidence(prior, nf, 0.95 * ones, m, K).depth),
        np.asarray(R.refine_depth_constant_confidence(prior, nf, ones, m, K, value=value).depth), rtol=2e-5)
    e_int = ard(R.integrate_normals(prior, nf, m, K).depth, z, m)
    e_nehab = ard(R.refine_depth_nehab(prior, nf, m, K).depth, z, m)
    # Exact normals: everything that trusts them more gets closer to the truth.
    assert e_int < e_const < e_eq2 < e_prior
    assert e_nehab < e_prior


def test_nehab_normal_correction_keeps_consistent_normals():
    z, n, m = analytic_sphere(K, H, W)
    nc = np.asarray(R.correct_normals_low_frequency(jnp.asarray(n, jnp.float32), jnp.asarray(z, jnp.float32), m, K, 2.0))
    # Positions and normals agree, so the correction must be small (central differences of the
    # depth are only approximate near the silhouette).
    inner = m & (np.abs(n[..., 2]) > 0.7)
    ang = np.degrees(np.arccos(np.clip(np.sum(nc * n, -1), -1, 1)))
    assert np.median(ang[inner]) < 1.0
    # A low-frequency bias on the normals (a global 10 degree rotation) is removed.
    th = np.radians(10.0)
    Rz = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    nb = np.where(m[..., None], n @ Rz.T, 0.0)
    nc = np.asarray(R.correct_normals_low_frequency(jnp.asarray(nb, jnp.float32), jnp.asarray(z, jnp.float32), m, K, 2.0))
    ang_b = np.degrees(np.arccos(np.clip(np.sum(nb * n, -1), -1, 1)))
    ang_c = np.degrees(np.arccos(np.clip(np.sum(nc * n, -1), -1, 1)))
    assert np.median(ang_c[inner]) < 0.3 * np.median(ang_b[inner])


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("method", ["cg", "lbfgs"])
def test_gradients_match_finite_differences(x64, method):
    Hs, Ws = 7, 9
    Ks = np.array([[12.0, 0.0, 4.3], [0.0, 10.0, 2.9], [0.0, 0.0, 1.0]])
    z, n, m = analytic_sphere(Ks, Hs, Ws, centre=(0.002, 0.0, 0.1), radius=0.06)
    rng = np.random.default_rng(3)
    lam0 = jnp.asarray(np.where(m, rng.uniform(0.3, 0.9, m.shape), 0.0))
    prior0 = jnp.asarray(np.where(m, z * np.exp(0.02 * rng.standard_normal(m.shape)), 0.0))
    wts = jnp.asarray(rng.standard_normal(m.shape))
    c = R.RefineConfig(solver=R.SolverConfig(method=method, tol=TOL[np.float64]["solve"], max_steps=5000,
                                             adjoint_tol=1e-12), min_cos=1e-3, grazing_cos=2e-3)
    nn = jnp.asarray(n)

    @jax.jit  # one compilation for the 4 evaluations per pixel below (eager, each dispatched op by op)
    def loss(prior, lam):
        return jnp.sum(wts * R.refine_depth(prior, nn, lam, m, Ks, c).depth)

    g_prior, g_lam = jax.grad(loss, argnums=(0, 1))(prior0, lam0)
    eps = 1e-6
    pix = [tuple(p) for p in np.argwhere(m)[:: max(1, int(m.sum()) // 6)]]
    for v, u in pix:
        e = jnp.zeros(m.shape).at[v, u].set(eps)
        fd_p = (loss(prior0 + e * 1e-2, lam0) - loss(prior0 - e * 1e-2, lam0)) / (2 * eps * 1e-2)
        fd_l = (loss(prior0, lam0 + e) - loss(prior0, lam0 - e)) / (2 * eps)
        np.testing.assert_allclose(float(g_prior[v, u]), float(fd_p), rtol=TOL[np.float64]["grad"], atol=1e-8)
        np.testing.assert_allclose(float(g_lam[v, u]), float(fd_l), rtol=TOL[np.float64]["grad"], atol=1e-8)
