"""The sparse net's view context (relative brightness ``level``): its training-data definition,
the view reference ``estimate_normals`` computes, and fine-tuning from a net without it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps.normals import DistantLights, Pretrained, estimate_normals, estimate_normals_pixels, init_model, prepare_pixels
from jmvps.normals._data import TrainDataConfig, sample_observations
from jmvps.normals._dropout import seed_from_key
from jmvps.normals._estimate import masked_lower_quantile
from jmvps.normals._sparse import LEVEL_PERCENTILE
from jmvps.normals._train import _extend_params


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _plain_lower_quantile(x, percent=LEVEL_PERCENTILE):
    s = sorted(float(v) for v in x)
    return s[((len(s) - 1) * percent) // 100]


def _context_net(seed=0, percentile=LEVEL_PERCENTILE):
    """A fresh context SparsePSNet with random output and level weights (so both act)."""
    arch = {"context": True, "level_percentile": percentile}
    module, params = init_model("sparsenet", jax.random.PRNGKey(seed), arch)
    p = params["params"]
    p["out"]["kernel"] = 0.3 * jax.random.normal(jax.random.PRNGKey(seed + 1), p["out"]["kernel"].shape)
    k = p["rho1"]["kernel"]
    p["rho1"]["kernel"] = k.at[-1].set(2.0 * jax.random.normal(jax.random.PRNGKey(seed + 2), k.shape[1:]))
    return Pretrained("sparsenet", module, params, {"dropout_rate": 0.2, "sigma0": 0.05, "arch": arch})


@pytest.mark.parametrize("q", [50, LEVEL_PERCENTILE])
def test_masked_lower_quantile_matches_plain_sort(q):
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 50):
        x = rng.uniform(size=64).astype(np.float32)
        ok = np.zeros(64, bool)
        ok[rng.choice(64, n, replace=False)] = True
        assert float(masked_lower_quantile(jnp.asarray(x), jnp.asarray(ok), q)) == pytest.approx(_plain_lower_quantile(x[ok], q))
    assert float(masked_lower_quantile(jnp.zeros(5), jnp.zeros(5, bool), q)) == 1.0


@pytest.mark.parametrize("q", [50, LEVEL_PERCENTILE])
def test_training_level_is_max_over_group_quantile(q):
    cfg = TrainDataConfig(use_sim=False, samples_per_material=16, level_percentile=q)
    b = sample_observations(np.random.default_rng(3), 48, cfg)
    for g in range(3):
        sl = slice(16 * g, 16 * (g + 1))
        omax = [max(o for o, v in zip(row, ok) if v) for row, ok in zip(b.obs[sl], b.valid[sl])]
        ref = _plain_lower_quantile([m for m in omax if m > 0], q)
        np.testing.assert_allclose(b.level[sl], [m / ref if m > 0 else 1.0 for m in omax], rtol=1e-6)


@pytest.mark.parametrize("gate,q", [(None, LEVEL_PERCENTILE), (0.7, LEVEL_PERCENTILE), (0.7, 50)])
def test_view_level_reference_is_the_mask_quantile(gate, q):
    """estimate_normals feeds the context net ``max_k m_k / its level_percentile-th percentile over
    the mask``; equal to the per-pixel core given that level from plain code, and different from
    level 1 (so the check is not vacuous)."""
    net = _context_net(percentile=q)
    H, W, L = 7, 9, 8
    rng = np.random.default_rng(4)
    a = 0.3 + 2 * np.pi * np.arange(L) / L
    d = _unit(np.stack([0.4 * np.cos(a), 0.4 * np.sin(a), -np.ones(L)], -1))
    n = _unit(np.array([0.0, 0.0, -1.0]) + 0.4 * rng.normal(size=(H, W, 3)))
    albedo = rng.uniform(0.2, 1.0, (H, W))
    images = (albedo * np.clip(np.einsum("hwc,kc->khw", n, d), 0, None)).astype(np.float32)
    images = np.where(rng.uniform(size=(H, W)) < 0.4, images * rng.uniform(0.3, 1.7, images.shape), images).astype(np.float32)
    mask = rng.uniform(size=(H, W)) < 0.8
    key = jax.random.PRNGKey(1)
    lights = DistantLights(d, np.ones(L))
    n2, c2 = estimate_normals(images, lights, mask, key=key, net=net, ls_gate=gate, chunk_size=16, smoothing=None)
    idx, obs, dirs, valid, R = prepare_pixels(images, lights, mask)
    omax = np.max(np.where(np.asarray(valid), np.asarray(obs), 0.0), -1)
    level = omax / _plain_lower_quantile(omax[omax > 0], q)
    pid, seed = jnp.asarray(idx, jnp.int32), seed_from_key(key)
    n1, c1, _ = estimate_normals_pixels(obs, dirs, valid, pid, seed, net=net, ls_gate=gate, level=jnp.asarray(level, jnp.float32))
    n0, _, _ = estimate_normals_pixels(obs, dirs, valid, pid, seed, net=net, ls_gate=gate)
    cam = lambda v: np.einsum("pji,pj->pi", np.asarray(R), np.asarray(v))  # noqa: E731
    np.testing.assert_allclose(n2.reshape(-1, 3)[idx], cam(n1), atol=1e-5)
    np.testing.assert_allclose(c2.reshape(-1)[idx], np.asarray(c1), atol=1e-5)
    assert np.max(np.abs(cam(n0) - cam(n1))) > 1e-2


def test_extended_params_keep_the_old_function():
    """Fine-tuning a net without context into one with it starts from the same predictions."""
    module0, params0 = init_model("sparsenet", jax.random.PRNGKey(0))
    params0["params"]["out"]["kernel"] = 0.3 * jax.random.normal(jax.random.PRNGKey(1), params0["params"]["out"]["kernel"].shape)
    module1, fresh = init_model("sparsenet", jax.random.PRNGKey(5), {"context": True})
    params1 = _extend_params(params0, fresh)
    rng = np.random.default_rng(2)
    b = sample_observations(rng, 32, TrainDataConfig(use_sim=False))
    args = (jnp.asarray(b.obs), jnp.asarray(b.dirs), jnp.asarray(b.valid), jnp.arange(32, dtype=jnp.int32), jnp.asarray([1, 2], jnp.uint32))
    net0 = Pretrained("sparsenet", module0, params0, {"dropout_rate": 0.2, "sigma0": 0.05})
    net1 = Pretrained("sparsenet", module1, params1, {"dropout_rate": 0.2, "sigma0": 0.05})
    n0, _, _ = estimate_normals_pixels(*args, net=net0, ls_gate=None)
    n1, _, _ = estimate_normals_pixels(*args, net=net1, ls_gate=None, level=jnp.asarray(rng.uniform(0.1, 10.0, 32), jnp.float32))
    np.testing.assert_allclose(np.asarray(n0), np.asarray(n1), atol=1e-6)
    assert fresh["params"]["rho1"]["kernel"].shape[0] == params0["params"]["rho1"]["kernel"].shape[0] + 1


def test_training_rejects_a_level_percentile_the_data_does_not_use():
    from jmvps.normals import TrainConfig, train_network

    with pytest.raises(ValueError, match="level_percentile"):
        train_network("sparsenet", TrainConfig(steps=1, pool_size=0, batch_size=8), TrainDataConfig(use_sim=False),
                      arch={"context": True, "level_percentile": 50}, log=lambda s: None, val_num=8)
