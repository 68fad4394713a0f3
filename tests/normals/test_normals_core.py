"""Normals: light models, view frames, observation maps, robust least squares, dropout hash,
MC summary and bad input. Small synthetic scenes only (no shared data)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tolerances import FD_EPS, TOL
from jmvps.geometry import intrinsics, pixel_rays
from jmvps.normals import (
    DistantLights,
    LeastSquaresConfig,
    NearLights,
    Pretrained,
    dropout_keep_mask,
    estimate_normals,
    init_model,
    least_squares_pixels,
    mc_summary,
    observation_maps,
    pixel_lights,
    spread_to_confidence,
    view_rotations,
)

ANGLE_TOL_DEG = {np.float32: 0.05, np.float64: 1e-6}
SPREAD_ATOL = 1e-6  # radians: float32 rounding of a normalised mean of identical unit vectors


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle_deg(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def _scene(rng, K, H, W, max_tilt_deg=35.0):
    """Random camera-facing normals (within max_tilt of the direction to the camera)."""
    r = np.asarray(pixel_rays(K, H, W), np.float64)
    to_cam = _unit(-r)
    n = _unit(to_cam + np.tan(np.deg2rad(max_tilt_deg)) * 0.7 * _unit(rng.normal(size=(H, W, 3))))
    n = np.where(np.sum(n * to_cam, -1, keepdims=True) > 0.2, n, to_cam)
    return n


def _ring_dirs(L, elev_deg=30.0, phase=0.3):
    a = phase + 2 * np.pi * np.arange(L) / L
    s = np.sin(np.deg2rad(elev_deg))
    return _unit(np.stack([s * np.cos(a), s * np.sin(a), -np.cos(np.deg2rad(elev_deg)) * np.ones(L)], -1))


def test_observation_map_matches_plain_loop():
    rng = np.random.default_rng(0)
    P, L, w = 5, 40, 32
    dirs = _unit(rng.normal(size=(P, L, 3)))
    dirs[..., 2] = np.abs(dirs[..., 2])
    dirs[0, 1, 2] = -0.2  # a light below the horizon is left out
    obs = rng.uniform(0, 2, (P, L)).astype(np.float32)
    valid = rng.uniform(size=(P, L)) > 0.2
    got = np.asarray(observation_maps(jnp.asarray(obs), jnp.asarray(dirs, jnp.float32), jnp.asarray(valid), w))
    want = np.zeros((P, w, w, 1), np.float32)
    for p in range(P):
        ok = [k for k in range(L) if valid[p, k] and dirs[p, k, 2] > 0]
        mx = max(obs[p, k] for k in ok)
        for k in ok:
            col = int(0.5 * (dirs[p, k, 0] + 1) * (w - 1))
            row = int(0.5 * (dirs[p, k, 1] + 1) * (w - 1))
            want[p, row, col, 0] = max(want[p, row, col, 0], obs[p, k] / mx)
    np.testing.assert_allclose(got, want, **TOL[np.float32])


def test_view_rotations_are_proper_and_map_view_direction_to_z(asym_camera):
    K, H, W = asym_camera
    R = np.asarray(view_rotations((H, W), K), np.float64)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    to_cam = _unit(-np.asarray(pixel_rays(K, H, W), np.float64))
    np.testing.assert_allclose(np.einsum("hwij,hwj->hwi", R, to_cam), np.broadcast_to([0, 0, 1.0], (H, W, 3)), atol=1e-5)
    R0 = np.asarray(view_rotations((H, W), None))
    np.testing.assert_allclose(R0, np.broadcast_to(np.diag([1.0, -1.0, -1.0]), (H, W, 3, 3)))


def test_near_lights_match_plain_formula(asym_camera):
    K, H, W = asym_camera
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.08, 0.12, (H, W))
    pos = np.array([[0.04, 0.0, 0.0], [0.0, 0.04, 0.0], [-0.03, -0.02, 0.0]])
    e = np.array([1.0, 0.8, 1.2])
    lights = NearLights(pos, e, 1.5, depth, K, reference_distance=0.1)
    d, g = (np.asarray(a) for a in pixel_lights(lights, (H, W)))
    Kn = np.asarray(K, np.float64)
    for v, u in [(0, 0), (H - 1, 3), (7, W - 2)]:
        X = depth[v, u] * np.linalg.solve(Kn, [u, v, 1.0])
        for k in range(3):
            t = pos[k] - X
            dist = np.linalg.norm(t)
            np.testing.assert_allclose(d[v, u, k], t / dist, atol=1e-5)
            cos = (X - pos[k])[2] / dist
            np.testing.assert_allclose(g[v, u, k], e[k] * cos**1.5 * (0.1 / dist) ** 2, rtol=1e-4)


@pytest.mark.parametrize("near", [False, True])
def test_least_squares_exact_lambertian(asym_camera, near):
    K, H, W = asym_camera
    rng = np.random.default_rng(2)
    n = _scene(rng, K, H, W)
    albedo = rng.uniform(0.3, 0.9, (H, W))
    L = 8
    e = rng.uniform(0.8, 1.2, L)
    if near:
        depth = np.full((H, W), 0.1)
        pos = np.concatenate([0.05 * _ring_dirs(L)[:, :2], np.zeros((L, 1))], 1)
        lights = NearLights(pos, e, 1.0, depth, K)
        d, g = (np.asarray(a, np.float64) for a in pixel_lights(lights, (H, W)))
    else:
        lights = DistantLights(_ring_dirs(L), e)
        d = np.broadcast_to(_ring_dirs(L), (H, W, L, 3))
        g = np.broadcast_to(e, (H, W, L))
    shading = np.einsum("hwc,hwkc->khw", n, d)
    assert shading.min() > 0.05  # every light lights every pixel: no rejection needed
    images = (albedo[None] * shading * np.moveaxis(g, -1, 0)).astype(np.float32)
    mask = np.ones((H, W), bool)
    mask[0, :5] = False
    cfg = LeastSquaresConfig(num_brightest=0)
    est, conf = estimate_normals(images, lights, mask, key=jax.random.PRNGKey(0), method="least_squares", K=K, ls_config=cfg,
                                smoothing=None)
    est = np.asarray(est)
    assert _angle_deg(est[mask], n[mask]).max() < ANGLE_TOL_DEG[np.float32]
    assert np.all(est[~mask] == 0) and np.all(np.asarray(conf)[~mask] == 0)
    assert np.all(np.asarray(conf)[mask] > 0.5)
    r = np.asarray(pixel_rays(K, H, W))
    assert np.all(np.sum(est[mask] * r[mask], -1) < 0)  # facing the camera


def test_least_squares_rejects_highlight_and_shadow():
    rng = np.random.default_rng(3)
    P, L = 200, 8
    n = _unit(np.array([0.2, -0.1, 1.0]) + 0.3 * rng.normal(size=(P, 3)))
    n[:, 2] = np.abs(n[:, 2])
    d = np.broadcast_to(_unit(np.concatenate([_ring_dirs(L)[:, :2], np.full((L, 1), 0.9)], 1)), (P, L, 3))
    m = np.clip(np.einsum("pc,pkc->pk", n, d), 0, None)
    corrupt = m.copy()
    corrupt[:, 0] += 3.0  # a highlight on light 0
    corrupt[:, 1] = 0.0  # a cast shadow on light 1
    valid = np.ones((P, L), bool)
    est, _, conf = least_squares_pixels(jnp.asarray(corrupt, jnp.float32), jnp.asarray(d, jnp.float32), jnp.asarray(valid))
    plain, _, _ = least_squares_pixels(jnp.asarray(corrupt, jnp.float32), jnp.asarray(d, jnp.float32), jnp.asarray(valid), LeastSquaresConfig(num_brightest=0, shadow_ratio=0.0, irls_iterations=0))
    err = _angle_deg(np.asarray(est), n)
    err_plain = _angle_deg(np.asarray(plain), n)
    assert np.median(err) < 1.0 < np.median(err_plain)


def test_least_squares_jit_matches_eager_and_gradient_matches_fd(x64):
    rng = np.random.default_rng(4)
    P, L = 3, 6
    d = jnp.asarray(np.broadcast_to(_unit(np.concatenate([_ring_dirs(L)[:, :2], np.full((L, 1), 0.8)], 1)), (P, L, 3)))
    n = _unit(np.array([[0.1, 0.2, 1.0], [-0.3, 0.1, 1.0], [0.0, -0.2, 1.0]]))
    m = jnp.asarray(np.einsum("pc,pkc->pk", n, d) * 0.7 + 0.01 * rng.normal(size=(P, L)))
    valid = jnp.ones((P, L), bool)
    cfg = LeastSquaresConfig(num_brightest=0, irls_iterations=2)
    f = lambda m: least_squares_pixels(m, d, valid, cfg)[0]  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.jit(f)(m)), np.asarray(f(m)), **TOL[np.float64])
    w = jnp.asarray(rng.normal(size=(P, 3)))
    loss = jax.jit(lambda m: jnp.sum(f(m) * w))
    g = np.asarray(jax.jit(jax.grad(lambda m: jnp.sum(f(m) * w)))(m))
    dm = np.zeros((P, L))
    dm[1, 2] = 1.0
    fd = (loss(m + FD_EPS * dm) - loss(m - FD_EPS * dm)) / (2 * FD_EPS)
    np.testing.assert_allclose(g[1, 2], float(fd), rtol=1e-5, atol=1e-7)


def test_dropout_mask_rate_and_schemes():
    seed = jnp.asarray([7, 11], jnp.uint32)
    m = np.asarray(dropout_keep_mask(seed, 0, 0, jnp.arange(500), (64,), 0.2))
    assert set(np.unique(m)) == {0.0, np.float32(1 / 0.8)}
    assert abs((m == 0).mean() - 0.2) < 0.01
    assert not np.all(m[0] == m[1])  # per-pixel masks differ
    shared = np.asarray(dropout_keep_mask(seed, 0, 0, None, (64,), 0.2))
    assert shared.shape == (1, 64)
    other = np.asarray(dropout_keep_mask(seed, 1, 0, None, (64,), 0.2))
    assert not np.all(shared == other)  # samples differ
    np.testing.assert_array_equal(np.asarray(dropout_keep_mask(seed, 0, 0, jnp.arange(3, 8), (64,), 0.2)), m[3:8])


def test_mc_summary_mapping():
    a = np.deg2rad(4.0)
    s = np.stack([[np.sin(a), 0, np.cos(a)], [-np.sin(a), 0, np.cos(a)]])[:, None, :]
    n, conf, spread = mc_summary(jnp.asarray(s, jnp.float32), sigma0=0.1)
    np.testing.assert_allclose(np.asarray(n)[0], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(float(spread[0]), a, rtol=1e-5)
    np.testing.assert_allclose(float(conf[0]), np.exp(-a / 0.1), rtol=1e-5)
    same = jnp.asarray(np.repeat(s[:1], 5, axis=0), jnp.float32)
    _, conf1, spread1 = mc_summary(same, sigma0=0.1)
    np.testing.assert_allclose(float(spread1[0]), 0.0, atol=SPREAD_ATOL)
    np.testing.assert_allclose(float(conf1[0]), 1.0, atol=SPREAD_ATOL)
    assert float(spread_to_confidence(jnp.float32(0.0), 0.3)) == 1.0


def test_bad_input_raises():
    H, W, L = 6, 9, 4
    images = np.ones((L, H, W), np.float32)
    mask = np.ones((H, W), bool)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="one per image"):
        estimate_normals(images, DistantLights(_ring_dirs(L + 1), np.ones(L + 1)), mask, key=key, method="least_squares")
    with pytest.raises(ValueError, match="intensities"):
        estimate_normals(images, DistantLights(_ring_dirs(L), np.ones(L + 1)), mask, key=key, method="least_squares")
    with pytest.raises(ValueError, match="mask"):
        estimate_normals(images, DistantLights(_ring_dirs(L), np.ones(L)), mask[:, :-1], key=key, method="least_squares")
    with pytest.raises(ValueError, match="images"):
        estimate_normals(images[0], DistantLights(_ring_dirs(L), np.ones(L)), mask, key=key, method="least_squares")
    with pytest.raises(ValueError, match="method"):
        estimate_normals(images, DistantLights(_ring_dirs(L), np.ones(L)), mask, key=key, method="magic")
    with pytest.raises(ValueError, match="NearLights.depth"):
        estimate_normals(images, NearLights(np.zeros((L, 3)), np.ones(L), 1.0, np.ones((H, W + 1)), intrinsics(50.0, 40.0, 4.0, 3.0)), mask, key=key, method="least_squares")


@pytest.mark.parametrize("method", ["least_squares", "sparse"])
def test_non_finite_and_dark_pixels_give_zero_confidence(method):
    H, W, L = 5, 7, 8
    d = _ring_dirs(L)
    n = np.broadcast_to(_unit(np.array([0.1, 0.0, -1.0])), (H, W, 3))
    images = (0.6 * np.clip(np.einsum("hwc,kc->khw", n, d), 0, None)).astype(np.float32)
    images[:, 0, 0] = 0.0  # all dark
    images[:, 1, 1] = np.nan  # all non-finite
    images[:6, 2, 2] = np.inf  # only two finite observations left
    images[3, 3, 3] = np.nan  # one bad observation: still estimable
    mask = np.ones((H, W), bool)
    net = None
    if method == "sparse":  # a fresh network: bad-input handling must not depend on trained weights
        module, params = init_model("sparsenet", jax.random.PRNGKey(0))
        net = Pretrained("sparsenet", module, params, {"dropout_rate": 0.2, "sigma0": 0.05})
    est, conf = estimate_normals(images, DistantLights(d, np.ones(L)), mask, key=jax.random.PRNGKey(1), method=method, net=net)
    est, conf = np.asarray(est), np.asarray(conf)
    assert np.all(np.isfinite(est)) and np.all(np.isfinite(conf))
    assert conf[0, 0] == 0 and conf[1, 1] == 0 and conf[2, 2] == 0
    assert conf[3, 3] > 0 and conf[4, 4] > 0
    np.testing.assert_allclose(np.linalg.norm(est, axis=-1), 1.0, atol=1e-5)
    assert np.all(est[..., 2] < 0)  # facing the camera (orthographic: -z)
