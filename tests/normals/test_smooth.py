"""Bilateral smoothing of normal maps (jmvps.normals.smooth_normals) against a plain loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps.normals import DEFAULT_SMOOTHING, NearLights, NormalSmoothing, estimate_normals, smooth_normals
from sphere_view import matte_sphere_view


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _reference(n, mask, sigma, tau, keep_edges):
    """The filter written as a double loop over pixels and window offsets (float64)."""
    H, W, _ = n.shape
    r = int(np.ceil(2 * sigma))
    valid = mask & (np.sum(n * n, -1) > 0)
    out = n.astype(np.float64).copy()
    for v in range(H):
        for u in range(W):
            if not valid[v, u]:
                continue
            acc = np.zeros(3)
            full = True
            for dv in range(-r, r + 1):
                for du in range(-r, r + 1):
                    q, p = v + dv, u + du
                    g = np.exp(-(du * du + dv * dv) / (2 * sigma * sigma))
                    if g < 1e-4:
                        continue
                    if not (0 <= q < H and 0 <= p < W) or not valid[q, p]:
                        full = False
                        continue
                    acc += g * np.exp((n[v, u] @ n[q, p] - 1.0) / tau) * n[q, p]
            if full or not keep_edges:
                out[v, u] = acc / np.linalg.norm(acc)
    return out


def _noisy_plane(rng, H=14, W=17, noise=0.15):
    n = _unit(np.array([0.3, -0.2, -1.0]) + noise * rng.normal(size=(H, W, 3)))
    mask = np.ones((H, W), bool)
    mask[:3, :4] = False
    mask[-1] = False
    return n.astype(np.float32), mask


@pytest.mark.parametrize("sigma, tau, keep_edges", [(1.0, 0.1, True), (0.7, 0.1, False), (1.3, 0.02, True), (0.5, np.inf, False)])
def test_smooth_normals_equals_the_plain_loop(sigma, tau, keep_edges):
    rng = np.random.default_rng(0)
    n, mask = _noisy_plane(rng)
    n[5, 6] = 0.0  # a mask pixel without a normal: neither contributes nor changes
    out = np.asarray(smooth_normals(n, mask, NormalSmoothing(sigma, tau, keep_edges)))
    ref = _reference(n, mask, sigma, tau, keep_edges)
    if keep_edges:  # the pixels next to the mask's edge (and to the hole) keep their estimate
        assert np.array_equal(out[mask][np.all(ref[mask] == n[mask], -1)], n[mask][np.all(ref[mask] == n[mask], -1)])
        assert 0 < np.sum(np.all(out == n, -1) & mask) < mask.sum() - 20
    np.testing.assert_allclose(out[mask], ref[mask], atol=2e-6)
    np.testing.assert_array_equal(out[~mask], n[~mask])  # outside the mask: untouched
    np.testing.assert_array_equal(out[5, 6], 0.0)
    assert np.allclose(np.linalg.norm(out[mask & (np.sum(n * n, -1) > 0)], axis=-1), 1.0, atol=1e-5)


def test_smoothing_reduces_noise_and_keeps_a_crease():
    rng = np.random.default_rng(1)
    H, W = 30, 30
    left, right = _unit(np.array([-0.7, 0.0, -0.7])), _unit(np.array([0.7, 0.0, -0.7]))  # 90 degrees apart
    truth = np.where((np.arange(W) < W // 2)[None, :, None], left, right) * np.ones((H, 1, 1))
    noisy = _unit(truth + 0.05 * rng.normal(size=truth.shape)).astype(np.float32)
    mask = np.ones((H, W), bool)
    out = np.asarray(smooth_normals(noisy, mask))
    err = lambda a: np.degrees(np.arccos(np.clip(np.sum(a * truth, -1), -1, 1)))  # noqa: E731
    assert err(out).mean() < 0.6 * err(noisy).mean()
    # the columns next to the crease stay on their own plane (a Gaussian would mix them)
    crease = slice(W // 2 - 1, W // 2 + 1)
    assert err(out)[:, crease].mean() < err(noisy)[:, crease].mean()
    plain = np.asarray(smooth_normals(noisy, mask, NormalSmoothing(1.0, np.inf)))
    assert err(plain)[:, crease].mean() > 3.0 > err(out)[:, crease].mean()


def test_smoothing_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    n, mask = _noisy_plane(rng, H=6, W=7)
    w = jnp.asarray(rng.normal(size=n.shape), jnp.float32)
    f = lambda x: jnp.sum(w * smooth_normals(x, mask))  # noqa: E731
    g = np.asarray(jax.grad(f)(jnp.asarray(n)))
    d = rng.normal(size=n.shape).astype(np.float32)
    d *= mask[..., None]
    h = 1e-3
    fd = (float(f(jnp.asarray(n + h * d))) - float(f(jnp.asarray(n - h * d)))) / (2 * h)
    assert abs(fd - float(np.sum(g * d))) < 2e-2 * max(1.0, abs(fd))


def test_bad_inputs_are_rejected():
    n = np.zeros((4, 5, 3), np.float32)
    with pytest.raises(ValueError, match="normals must be"):
        smooth_normals(n, np.ones((4, 6), bool))
    with pytest.raises(ValueError, match="normals must be"):
        smooth_normals(n[..., :2], np.ones((4, 5), bool))
    with pytest.raises(ValueError, match="sigma"):
        NormalSmoothing(sigma=0.0)
    with pytest.raises(ValueError, match="tau"):
        NormalSmoothing(tau=-1.0)


def test_estimate_normals_smooths_by_default():
    images, mask, depth, positions, K, intensities, cfg = matte_sphere_view((48, 40), 50.0, 46.0, 20.3, 23.6)
    lights = NearLights(positions, intensities, cfg.ring.mu, depth, K)
    key = jax.random.PRNGKey(0)
    raw, conf_raw = estimate_normals(images, lights, mask, key=key, method="least_squares", K=K, smoothing=None)
    smooth, conf = estimate_normals(images, lights, mask, key=key, method="least_squares", K=K)
    np.testing.assert_array_equal(conf, conf_raw)  # the confidence is the per-pixel estimator's
    np.testing.assert_allclose(smooth, np.asarray(smooth_normals(raw, mask, DEFAULT_SMOOTHING)), atol=1e-6)
    assert np.abs(smooth - raw)[mask].max() > 0
