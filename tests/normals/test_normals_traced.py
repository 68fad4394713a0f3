"""The normal estimators and the intensity calibration called inside an outer ``jax.jit`` with
every array traced (images, mask, lights, K, key, network parameters): same numbers as the eager
call, static shapes, ``max_pixels`` capacity honoured and its overflow counted."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps.normals import calibrate_intensities, estimate_normals
from tolerances import TOL

from test_compile_once import _masks, _net, _view


@pytest.mark.parametrize("method", ["sparse", "least_squares"])
def test_estimate_normals_under_outer_jit_matches_eager(method):
    images, lights = _view(seed=6)
    H, W = images.shape[1:]
    mask = _masks(H, W, (0.7,), seed=7)[0]
    net = _net() if method == "sparse" else None
    K = np.asarray(lights.K)
    key = jax.random.PRNGKey(3)
    kw = dict(method=method, num_samples=4, chunk_size=128)
    n0, c0, s0 = estimate_normals(images, lights, mask, key=key, K=K, net=net, return_spread=True, **kw)
    cap = int(mask.sum()) + 50

    @jax.jit
    def step(images, lights, mask, K, key, params):
        nt = None if net is None else net._replace(params=params)
        return estimate_normals(images, lights, mask, key=key, K=K, net=nt, return_spread=True, return_dropped=True,
                                max_pixels=cap, **kw)

    n1, c1, s1, dropped = step(jnp.asarray(images), lights, jnp.asarray(mask), jnp.asarray(K), key,
                               None if net is None else net.params)
    assert isinstance(n1, jax.Array) and n1.shape == (H, W, 3) and int(dropped) == 0
    np.testing.assert_allclose(np.asarray(n1), n0, **TOL[np.float32])
    np.testing.assert_allclose(np.asarray(c1), c0, **TOL[np.float32])
    np.testing.assert_allclose(np.asarray(s1), s0, **TOL[np.float32])


def test_max_pixels_overflow_is_reported_and_left_out():
    """Beyond the capacity the last mask pixels (raster order) get normal 0 and confidence 0; the
    others are those of the eager call on the mask cut to its first ``max_pixels`` pixels."""
    images, lights = _view(seed=8)
    H, W = images.shape[1:]
    mask = _masks(H, W, (0.8,), seed=9)[0]
    net = _net()
    key = jax.random.PRNGKey(5)
    cap = int(mask.sum()) - 150
    kept = mask.copy()
    kept.flat[np.flatnonzero(mask)[cap:]] = False
    n0, c0 = estimate_normals(images, lights, kept, key=key, net=net, num_samples=3, chunk_size=100)
    f = jax.jit(lambda im, m, k: estimate_normals(im, lights, m, key=k, net=net, num_samples=3, chunk_size=100,
                                                  max_pixels=cap, return_dropped=True))
    n1, c1, dropped = f(jnp.asarray(images), jnp.asarray(mask), key)
    assert int(dropped) == 150
    np.testing.assert_allclose(np.asarray(n1), n0, **TOL[np.float32])
    np.testing.assert_allclose(np.asarray(c1), c0, **TOL[np.float32])
    left_out = mask & ~kept
    assert np.all(np.asarray(c1)[left_out] == 0) and np.all(np.asarray(n1)[left_out] == 0)
    # eagerly, the same capacity gives the same maps and a Python int count (least squares: cheap)
    n3, _ = estimate_normals(images, lights, kept, key=key, method="least_squares", chunk_size=100)
    n2, c2, d2 = estimate_normals(images, lights, mask, key=key, method="least_squares", chunk_size=100, max_pixels=cap,
                                  return_dropped=True)
    assert d2 == 150 and isinstance(n2, np.ndarray)
    np.testing.assert_allclose(n2, n3, **TOL[np.float32])


def test_max_pixels_must_be_a_static_int():
    images, lights = _view()
    mask = np.ones(images.shape[1:], bool)
    with pytest.raises(ValueError, match="max_pixels"):
        estimate_normals(images, lights, mask, key=jax.random.PRNGKey(0), method="least_squares", max_pixels=0)


def test_calibrate_intensities_under_outer_jit_matches_eager():
    images, lights = _view(seed=10)
    lights = lights._replace(intensities=jnp.asarray(np.linspace(0.8, 1.2, 8), jnp.float32))
    mask = _masks(*images.shape[1:], (0.8,), seed=11)[0]
    cal0 = calibrate_intensities(images, lights, mask)
    cal1 = jax.jit(lambda im, lt, m: calibrate_intensities(im, lt, m))(jnp.asarray(images), lights, jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(cal1.intensities), np.asarray(cal0.intensities), **TOL[np.float32])
    np.testing.assert_allclose(np.asarray(cal1.residual), np.asarray(cal0.residual), **TOL[np.float32])
    assert int(cal1.num_used) == int(cal0.num_used)


def test_calibration_jacobian_is_that_of_jacfwd():
    """The closed-form Jacobian of the variable-projection residual equals ``jax.jacfwd`` through
    the per-pixel solves (float64, a random well-posed problem, some pixels with < 3 weights)."""
    from jmvps.normals._calibrate import _residual_and_jacobian, _solve_b

    rng = np.random.default_rng(0)
    H, W, L = 5, 7, 6
    with jax.enable_x64(True):
        d = rng.normal(size=(H, W, L, 3)) + np.array([0, 0, 2.0])
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        gain = rng.uniform(0.5, 2.0, (H, W, L))
        obs = rng.uniform(0.1, 1.0, (H, W, L))
        w = (rng.uniform(size=(H, W, L)) < 0.8).astype(np.float64)
        w[0, 0, 2:] = 0.0  # fewer than three weights: b = 0 there
        log_e = jnp.asarray(rng.normal(scale=0.1, size=L))

        def residual(le):
            b, A = _solve_b(le, w, obs, gain, d)[:2]
            return (jnp.sqrt(w) * (obs - jnp.einsum("hwli,hwi->hwl", A, b))).reshape(-1)

        r, J = jax.jit(_residual_and_jacobian)(log_e, w, obs, gain, d)
        np.testing.assert_allclose(np.asarray(r), np.asarray(jax.jit(residual)(log_e)), **TOL[np.float64])
        np.testing.assert_allclose(np.asarray(J), np.asarray(jax.jit(jax.jacfwd(residual))(log_e)), rtol=1e-9, atol=1e-12)


def test_calibration_stride_equals_subsampled_inputs():
    images, lights = _view(seed=12)
    mask = _masks(*images.shape[1:], (0.8,), seed=13)[0]
    K = np.asarray(lights.K, np.float32).copy()
    K[:2] /= 2
    sub = lights._replace(depth=jnp.asarray(np.asarray(lights.depth)[::2, ::2]), K=jnp.asarray(K))
    cal0 = calibrate_intensities(images[:, ::2, ::2], sub, mask[::2, ::2])
    cal1 = jax.jit(lambda im, lt, m: calibrate_intensities(im, lt, m, stride=2))(jnp.asarray(images), lights, jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(cal1.intensities), np.asarray(cal0.intensities), **TOL[np.float32])
    assert cal1.lights.depth.shape == images.shape[1:]  # the full-size light model comes back
