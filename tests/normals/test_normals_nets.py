"""Normal networks: permutation invariance, MC dropout spread, chunking, shipped weights,
and the confidence's rank correlation with the error on a small held-out case."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps.normals import (
    PRETRAINED_NAMES,
    WEIGHTS_DIR,
    DistantLights,
    Pretrained,
    estimate_normals,
    estimate_normals_pixels,
    init_model,
    load_pretrained,
)
from jmvps.normals._data import TrainDataConfig, sample_observations

SPREAD_ATOL = 1e-6  # radians


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_sparse_net(seed=0):
    """A fresh SparsePSNet whose (zero-initialised) output layer is randomised, so dropout acts."""
    module, params = init_model("sparsenet", jax.random.PRNGKey(seed))
    params = jax.tree_util.tree_map(lambda p: p, params)
    out = params["params"]["out"]
    out["kernel"] = 0.3 * jax.random.normal(jax.random.PRNGKey(seed + 1), out["kernel"].shape)
    return Pretrained("sparsenet", module, params, {"dropout_rate": 0.2, "sigma0": 0.05})


def _batch(n=64, seed=0, max_lights=8):
    cfg = TrainDataConfig(use_sim=False, min_lights=3, max_lights=max_lights)
    b = sample_observations(np.random.default_rng(seed), n, cfg)
    return jnp.asarray(b.obs), jnp.asarray(b.dirs), jnp.asarray(b.valid), b


def test_sparse_net_is_permutation_invariant():
    net = _random_sparse_net()
    obs, dirs, valid, _ = _batch()
    seed = jnp.asarray([1, 2], jnp.uint32)
    pid = jnp.arange(obs.shape[0], dtype=jnp.int32)
    run = jax.jit(lambda o, d, v: estimate_normals_pixels(o, d, v, pid, seed, method="sparse", net=net, num_samples=4, ls_gate=None))
    n1, c1, s1 = run(obs, dirs, valid)
    perm = np.random.default_rng(5).permutation(obs.shape[1])
    n2, c2, s2 = run(obs[:, perm], dirs[:, perm], valid[:, perm])
    np.testing.assert_allclose(np.asarray(n1), np.asarray(n2), atol=1e-5)
    np.testing.assert_allclose(np.asarray(s1), np.asarray(s2), atol=1e-5)
    assert float(jnp.mean(s1)) > 1e-3  # dropout is active, so the check is not vacuous


@pytest.mark.parametrize("shared", [True, False])
def test_mc_dropout_off_gives_zero_spread(shared):
    net = _random_sparse_net()
    obs, dirs, valid, _ = _batch()
    seed = jnp.asarray([3, 4], jnp.uint32)
    pid = jnp.arange(obs.shape[0], dtype=jnp.int32)
    run = jax.jit(
        lambda rate: estimate_normals_pixels(obs, dirs, valid, pid, seed, method="sparse", net=net, num_samples=6, dropout_rate=rate, shared_masks=shared, ls_gate=None),
        static_argnums=0,
    )
    _, conf0, s0 = run(0.0)
    _, _, s1 = run(0.2)
    ok = np.asarray(conf0) > 0
    np.testing.assert_allclose(np.asarray(s0), 0.0, atol=SPREAD_ATOL)
    np.testing.assert_allclose(np.asarray(conf0)[ok], 1.0, atol=SPREAD_ATOL / net.meta["sigma0"])
    assert np.all(np.asarray(s1)[ok] > SPREAD_ATOL)


def test_per_pixel_masks_do_not_depend_on_chunking():
    net = _random_sparse_net()
    H, W, L = 6, 11, 8
    rng = np.random.default_rng(6)
    a = 0.3 + 2 * np.pi * np.arange(L) / L
    d = _unit(np.stack([0.4 * np.cos(a), 0.4 * np.sin(a), -np.ones(L)], -1))
    n = _unit(np.array([0.0, 0.0, -1.0]) + 0.3 * rng.normal(size=(H, W, 3)))
    images = (0.7 * np.clip(np.einsum("hwc,kc->khw", n, d), 0, None)).astype(np.float32)
    mask = np.ones((H, W), bool)
    key = jax.random.PRNGKey(3)
    kw = dict(key=key, method="sparse", net=net, shared_masks=False, num_samples=3, ls_gate=None)
    n1, c1 = estimate_normals(images, DistantLights(d, np.ones(L)), mask, chunk_size=7, **kw)
    n2, c2 = estimate_normals(images, DistantLights(d, np.ones(L)), mask, chunk_size=64, **kw)
    np.testing.assert_allclose(np.asarray(n1), np.asarray(n2), atol=1e-6)
    np.testing.assert_allclose(np.asarray(c1), np.asarray(c2), atol=1e-6)


def test_cnnps_runs_with_rotations_and_dropout_off():
    module, params = init_model("cnnps", jax.random.PRNGKey(0))
    net = Pretrained("cnnps", module, params, {"dropout_rate": 0.2, "sigma0": 0.05})
    obs, dirs, valid, _ = _batch(n=4)
    seed = jnp.asarray([1, 2], jnp.uint32)
    pid = jnp.arange(4, dtype=jnp.int32)

    @functools.partial(jax.jit, static_argnames=("rotations", "rate"))
    def run(rotations, rate):
        return estimate_normals_pixels(obs, dirs, valid, pid, seed, method="cnnps", net=net, num_samples=2, rotations=rotations, dropout_rate=rate)

    n, conf, s = run(2, 0.0)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(n), axis=-1), 1.0, atol=1e-5)
    assert np.all(np.asarray(n)[:, 2] > 0) and np.all(np.isfinite(np.asarray(conf)))
    # dropout off and no rotations: identical passes, zero spread; dropout on: spread
    _, c1, s1 = run(1, 0.0)
    np.testing.assert_allclose(np.asarray(s1), 0.0, atol=SPREAD_ATOL)
    _, _, s2 = run(1, 0.5)
    ok = np.asarray(c1) > 0  # pixels with >= 3 lit observations (others get spread 0 by design)
    assert ok.any() and np.all(np.asarray(s2)[ok] > SPREAD_ATOL)


@pytest.mark.parametrize("name", PRETRAINED_NAMES)
def test_shipped_weights_load_and_predict(name):
    if not (WEIGHTS_DIR / f"{name}.msgpack").exists():
        pytest.skip(f"{name} weights not shipped")
    net = load_pretrained(name)
    assert 0.0 < net.meta["dropout_rate"] < 1.0 and net.meta["sigma0"] > 0
    assert (WEIGHTS_DIR / f"{name}.md").exists()
    obs, dirs, valid, b = _batch(n=32, seed=9)
    n, conf, _ = estimate_normals_pixels(obs, dirs, valid, jnp.arange(32, dtype=jnp.int32), jnp.asarray([0, 1], jnp.uint32), method="cnnps" if name == "cnnps" else "sparse", net=net, num_samples=2)
    n, conf = np.asarray(n), np.asarray(conf)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    assert np.all((conf >= 0) & (conf <= 1))


def test_shipped_sparse_net_confidence_ranks_errors():
    """Spearman(1 - Lambda_MC, error) >= 0.4 on held-out (preset) materials, small case (the
    network's MC-dropout confidence, without the least-squares gate)."""
    if not (WEIGHTS_DIR / "sparsenet.msgpack").exists():
        pytest.skip("sparsenet weights not shipped")
    from jmvps.metrics import confidence_error_spearman, normal_angular_error

    net = load_pretrained("sparsenet")
    b = sample_observations(np.random.default_rng(11), 3000, TrainDataConfig(), "val")
    n, conf, _ = estimate_normals_pixels(
        jnp.asarray(b.obs), jnp.asarray(b.dirs), jnp.asarray(b.valid), jnp.arange(3000, dtype=jnp.int32), jnp.asarray([5, 6], jnp.uint32), method="sparse", net=net, ls_gate=None,
        level=jnp.asarray(b.level),  # the view context of a context net (ignored otherwise)
    )
    err = normal_angular_error(np.asarray(n), b.normals)
    assert confidence_error_spearman(np.asarray(conf), err) >= 0.4


def test_two_pass_gate_matches_one_pass_gate():
    """estimate_normals runs the net only where least squares is not kept; same result as the
    one-pass gate of estimate_normals_pixels."""
    from jmvps.normals import prepare_pixels
    from jmvps.normals._dropout import seed_from_key

    net = _random_sparse_net()
    H, W, L = 7, 10, 8
    rng = np.random.default_rng(8)
    a = 0.3 + 2 * np.pi * np.arange(L) / L
    d = _unit(np.stack([0.4 * np.cos(a), 0.4 * np.sin(a), -np.ones(L)], -1))
    n = _unit(np.array([0.0, 0.0, -1.0]) + 0.3 * rng.normal(size=(H, W, 3)))
    images = (0.7 * np.clip(np.einsum("hwc,kc->khw", n, d), 0, None)).astype(np.float32)
    noisy = rng.uniform(size=(H, W)) < 0.5  # non-Lambertian pixels: least squares is not kept there
    images = np.where(noisy[None], images * rng.uniform(0.3, 1.7, images.shape), images).astype(np.float32)
    mask = np.ones((H, W), bool)
    mask[0, 0] = False
    key = jax.random.PRNGKey(2)
    lights = DistantLights(d, np.ones(L))
    n2, c2 = (np.asarray(x) for x in estimate_normals(images, lights, mask, key=key, method="sparse", net=net, ls_gate=0.7,
                                                                smoothing=None))
    idx, obs, dirs, valid, R = prepare_pixels(images, lights, mask)
    n1, c1, _ = estimate_normals_pixels(obs, dirs, valid, jnp.asarray(idx, jnp.int32), seed_from_key(key), method="sparse", net=net, ls_gate=0.7)
    n1 = np.einsum("pji,pj->pi", np.asarray(R), np.asarray(n1))
    gated = np.asarray(c1) >= 0.7
    assert 0 < gated.sum() < gated.size  # both branches are exercised
    np.testing.assert_allclose(n2.reshape(-1, 3)[idx], n1, atol=1e-5)
    np.testing.assert_allclose(c2.reshape(-1)[idx], np.asarray(c1), atol=1e-5)


def test_sparse_rotation_averaging_is_equivariant():
    """With K test-time rotations (dropout off, K samples), turning the input lights by 2 pi / K
    about the view axis turns the averaged normal by the same angle (the K passes permute);
    a single pass (K = 1) is not equivariant, so the check is not vacuous."""
    from jmvps.normals import angle_between, rotate_about_view_axis

    net = _random_sparse_net()
    obs, dirs, valid, _ = _batch(n=128, seed=4)
    seed = jnp.asarray([1, 2], jnp.uint32)
    pid = jnp.arange(obs.shape[0], dtype=jnp.int32)
    run = jax.jit(
        lambda d, K: estimate_normals_pixels(obs, d, valid, pid, seed, method="sparse", net=net, num_samples=K, rotations=K, dropout_rate=0.0, ls_gate=None),
        static_argnums=1,
    )
    ok = np.asarray(run(dirs, 1)[1]) > 0
    for K in (1, 2, 3):
        theta = 2 * np.pi / K
        n1 = np.asarray(rotate_about_view_axis(run(dirs, K)[0], theta))
        n2 = np.asarray(run(rotate_about_view_axis(dirs, theta), K)[0])
        dev = np.degrees(np.asarray(angle_between(jnp.asarray(n1), jnp.asarray(n2))))[ok]
        if K == 1:  # a full turn: trivially equivariant; a quarter turn shows the net itself is not
            n3 = np.asarray(rotate_about_view_axis(run(dirs, 1)[0], np.pi / 2))
            n4 = np.asarray(run(rotate_about_view_axis(dirs, np.pi / 2), 1)[0])
            assert np.max(np.degrees(np.asarray(angle_between(jnp.asarray(n3), jnp.asarray(n4))))[ok]) > 0.5
        assert np.max(dev) < 1e-2, f"K={K}: {np.max(dev)} deg"
