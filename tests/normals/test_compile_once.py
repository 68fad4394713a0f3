"""A new mask each view must not recompile: estimate_normals and calibrate_intensities compile once
per (image size, light count, method, options), whatever the mask; the packed chunks give the
same result as the per-pixel core, whatever the chunk size."""

import jax
import jax.numpy as jnp
import numpy as np

from jmvps import sim
from jmvps.normals import (
    LeastSquaresConfig,
    NearLights,
    Pretrained,
    calibrate_intensities,
    estimate_normals,
    estimate_normals_pixels,
    init_model,
    least_squares_pixels,
    pixel_lights,
    prepare_pixels,
)
from jmvps.normals import _calibrate, _estimate
from jmvps.normals._dropout import seed_from_key
from tolerances import TOL


def _net():
    """A fresh SparsePSNet with a randomised output layer (so the MC samples differ)."""
    module, params = init_model("sparsenet", jax.random.PRNGKey(0))
    out = params["params"]["out"]
    out["kernel"] = 0.3 * jax.random.normal(jax.random.PRNGKey(1), out["kernel"].shape)
    return Pretrained("sparsenet", module, params, {"dropout_rate": 0.2, "sigma0": 0.05})


def _view(H=36, W=44, L=8, seed=0):
    """A hemisphere-ish bump under near-field ring LEDs, half of it non-Lambertian."""
    rng = np.random.default_rng(seed)
    K = np.array([[40.0, 0, W / 2], [0, 42.0, H / 2], [0, 0, 1]], np.float32)
    yy, xx = np.mgrid[:H, :W]
    r2 = ((xx - W / 2) / (0.5 * W)) ** 2 + ((yy - H / 2) / (0.5 * H)) ** 2
    depth = (0.1 - 0.01 * np.sqrt(np.clip(1 - r2, 0, 1))).astype(np.float32)
    a = 2 * np.pi * np.arange(L) / L
    pos = np.stack([0.04 * np.cos(a), 0.04 * np.sin(a), np.zeros(L)], -1).astype(np.float32)
    n = np.stack([(xx - W / 2) / W, (yy - H / 2) / H, -np.ones_like(xx, float)], -1)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    lights = NearLights(jnp.asarray(pos), jnp.ones(L, jnp.float32), 1.0, jnp.asarray(depth), jnp.asarray(K), 0.1)
    d, g = (np.asarray(x) for x in pixel_lights(lights, (H, W)))
    images = g * np.clip(np.einsum("hwc,hwlc->hwl", n, d), 0, None) * 0.7
    images = np.where(rng.uniform(size=(H, W, 1)) < 0.5, images * rng.uniform(0.3, 1.7, images.shape), images)
    return np.moveaxis(images, -1, 0).astype(np.float32), lights


def _masks(H, W, fractions, seed=1):
    """Masks of different pixel counts (and positions) covering the given fractions of the frame."""
    rng = np.random.default_rng(seed)
    return [rng.uniform(size=(H, W)) < f for f in fractions]


def test_estimate_normals_compiles_once_over_masks():
    images, lights = _view()
    H, W = images.shape[1:]
    net = _net()
    key = jax.random.PRNGKey(0)
    fn = _estimate._estimate_view
    for method, kw in (("sparse", dict(net=net)), ("least_squares", {})):
        # (the first mask may find the program compiled by another test of the same process —
        # pytest-xdist workers run several files — so count from the first call on)
        before = fn._cache_size()
        for i, mask in enumerate(_masks(H, W, (0.05, 0.4, 0.95))):
            # chunk_size 128 < H W: the masks occupy 1, ~5 and ~12 chunks
            lt = lights._replace(mu=np.float32(lights.mu)) if i == 1 else lights  # a numpy scalar field
            n, c = estimate_normals(images, lt, mask, key=key, method=method, chunk_size=128, num_samples=3, **kw)
            assert np.all(c[~mask] == 0) and np.all(np.isfinite(n))
            if i == 0:
                first = fn._cache_size()
                assert first - before <= 1
        assert fn._cache_size() == first, f"{method}: {fn._cache_size() - first} compilations for 2 new masks"


def test_calibrate_compiles_once_over_masks():
    images, lights = _view(seed=2)
    H, W = images.shape[1:]
    fn = _calibrate._calibrate
    before = fn._cache_size()
    for i, mask in enumerate(_masks(H, W, (0.3, 0.7))):
        lt = lights._replace(mu=np.float32(lights.mu), reference_distance=np.float64(0.1)) if i else lights
        cal = calibrate_intensities(images, lt, mask)
        assert np.all(np.isfinite(np.asarray(cal.intensities)))
        if i == 0:  # (may have been compiled by another test of the same xdist worker)
            first = fn._cache_size()
            assert first - before <= 1
    assert fn._cache_size() == first


def test_packed_chunks_match_the_per_pixel_core():
    """The gated estimator on packed chunks (several chunk sizes, LS and net chunks partly
    filled) equals estimate_normals_pixels on the gathered pixels (one-pass gate)."""
    images, lights = _view(seed=3)
    H, W = images.shape[1:]
    net = _net()
    key = jax.random.PRNGKey(4)
    mask = _masks(H, W, (0.6,), seed=5)[0]
    idx, obs, dirs, valid, R = prepare_pixels(images, lights, mask)
    core = jax.jit(lambda *a: estimate_normals_pixels(*a, method="sparse", net=net, num_samples=4, shared_masks=False, ls_gate=0.7))
    n1, c1, s1 = core(obs, dirs, valid, jnp.asarray(idx, jnp.int32), seed_from_key(key))
    n1 = np.einsum("pji,pj->pi", np.asarray(R), np.asarray(n1))
    keep = np.asarray(jax.jit(lambda o, d, v: _estimate._keeps_least_squares(o, v, least_squares_pixels(o, d, v)[2], 0.7, LeastSquaresConfig()))(
        obs, dirs, valid))
    assert 0 < keep.sum() < keep.size  # both branches are exercised
    for chunk in (37,):  # many partly filled chunks (the default size: test_two_pass_gate_matches_one_pass_gate)
        n2, c2, s2 = estimate_normals(images, lights, mask, key=key, method="sparse", net=net, num_samples=4, shared_masks=False,
                                      chunk_size=chunk, return_spread=True, smoothing=None)
        np.testing.assert_allclose(n2.reshape(-1, 3)[idx], n1, **TOL[np.float32])
        np.testing.assert_allclose(c2.reshape(-1)[idx], np.asarray(c1), **TOL[np.float32])
        s2 = s2.reshape(-1)[idx]  # the MC spread: 0 where least squares is kept, the net's elsewhere
        np.testing.assert_allclose(s2[~keep], np.asarray(s1)[~keep], **TOL[np.float32])
        assert np.all(s2[keep] == 0)
        assert np.all(n2[~mask] == 0) and np.all(c2[~mask] == 0)
