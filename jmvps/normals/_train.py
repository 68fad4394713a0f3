"""Training and validation of the normal networks on synthetic single-pixel observations.

Loss: the mean angle between predicted and true normals (``atan2(|a x b|, a . b)``, radians),
Adam with a cosine-decayed learning rate (optax). Dropout during training uses per-pixel hash
masks (``_dropout``) with a fresh seed per step. After training, the confidence scale is
calibrated on the validation split: ``sigma0 = median(spread) / ln 2`` so that the median
validation pixel gets ``Lambda = 0.5``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._data import ObservationBatch, TrainDataConfig, sample_observations
from ._dropout import DropoutContext, angle_between, mc_summary, seed_from_key
from ._estimate import estimate_normals_pixels
from ._least_squares import LeastSquaresConfig, least_squares_pixels
from ._obsmap import observation_maps
from ._sparse import sparse_features
from ._weights import Pretrained, init_model

__all__ = ["TrainConfig", "train_network", "validate_network", "default_data_config"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings.

    Attributes:
        steps: optimiser steps (the run also stops after ``max_seconds``).
        batch_size: samples per step.
        learning_rate: peak Adam learning rate (cosine decay to 5% over ``steps``).
        dropout_rate: training dropout rate (also the MC-dropout rate at inference).
        pool_size: pre-drawn training samples (0 = draw every batch afresh).
        max_seconds: wall-clock budget.
        seed: RNG seed.
    """

    steps: int = 20000
    batch_size: int = 1024
    learning_rate: float = 2e-3
    dropout_rate: float = 0.2
    pool_size: int = 1_000_000
    max_seconds: float = 1500.0
    seed: int = 0


def default_data_config(name: str) -> TrainDataConfig:
    """The data the shipped ``name`` network was trained on (CNN-PS: 30% dense, 70% ring)."""
    if name == "cnnps":
        return TrainDataConfig(kind_probs=(0.7, 0.3), samples_per_material=16)
    return TrainDataConfig()


def _forward(name, module, params, batch, drop, ls_config):
    obs, dirs, valid, level = batch
    if name == "cnnps":
        return module.apply(params, observation_maps(obs, dirs, valid), drop)
    n0, albedo, _ = least_squares_pixels(obs, dirs, valid, ls_config)
    feats = sparse_features(obs, dirs, valid, n0, albedo)
    return module.apply(params, feats, valid, n0, drop, level)


def _extend_params(init_params, fresh_params):
    """``init_params`` placed into the (possibly larger) ``fresh_params`` tree: equal shapes are
    copied; a kernel with more input rows (a sparsenet gaining its ``context`` input) gets the
    old rows and zeros for the new ones, so the extended network starts as the old function."""

    def put(old, new):
        old = jnp.asarray(old)
        if old.shape == new.shape:
            return old
        if old.ndim == 2 and new.ndim == 2 and old.shape[1] == new.shape[1] and old.shape[0] < new.shape[0]:
            return jnp.concatenate([old, jnp.zeros((new.shape[0] - old.shape[0], new.shape[1]), old.dtype)], 0)
        raise ValueError(f"cannot extend a parameter of shape {old.shape} to {new.shape}")

    return jax.tree_util.tree_map(put, init_params, fresh_params)


def _take(batch: ObservationBatch, idx):
    return ObservationBatch(*(a[idx] for a in batch))


def train_network(
    name: str,
    config: TrainConfig = TrainConfig(),
    data: Optional[TrainDataConfig] = None,
    arch: Optional[dict] = None,
    log: Callable[[str], None] = print,
    ls_config: LeastSquaresConfig = LeastSquaresConfig(),
    val_num: Optional[int] = None,
    init: Optional[Pretrained] = None,
    rotations: int = 1,
):
    """Trains ``"cnnps"`` or ``"sparsenet"`` and calibrates its confidence scale.

    Args:
        init: start from this network's parameters (fine-tuning; its ``arch`` must be ``arch``,
            up to a sparsenet gaining ``context`` (and its ``level_percentile``): the new input
            starts with zero weights)
            instead of a fresh initialisation; ``meta["init"]`` then records its steps and wall time.
        rotations: sparsenet only: test-time rotations stored as ``meta["rotations"]`` (the
            default of ``estimate_normals``); validation and ``sigma0`` use them.

    Returns:
        ``(pretrained, history)``: a :class:`Pretrained` with ``meta`` filled (arch, dropout
        rate, sigma0, steps, wall time, validation errors) and a list of ``(step, loss)``.
    """
    data = data or default_data_config(name)
    rng = np.random.default_rng(config.seed)
    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    module, params = init_model(name, k_init, arch)
    if getattr(module, "context", False) and module.level_percentile != data.level_percentile:
        raise ValueError(f"the context net's level_percentile {module.level_percentile} differs from the data's {data.level_percentile}")
    if init is not None:
        strip = lambda a: {k: v for k, v in dict(a or {}).items() if k not in ("context", "level_percentile")}  # noqa: E731
        if init.name != name or strip(init.meta.get("arch")) != strip(arch):
            raise ValueError(f"init network {init.name} {init.meta.get('arch')} does not match {name} {arch}")
        params = _extend_params(init.params, params)
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.steps, alpha=0.05)
    opt = optax.adam(schedule)
    opt_state = opt.init(params)
    rate = config.dropout_rate

    def loss_fn(p, obs, dirs, valid, level, normals, seed, step):
        pid = jnp.arange(obs.shape[0], dtype=jnp.int32) + step * obs.shape[0]
        drop = DropoutContext(seed, jnp.int32(0), pid, rate)
        pred = _forward(name, module, p, (obs, dirs, valid, level), drop, ls_config)
        return jnp.mean(angle_between(pred, normals))

    @jax.jit
    def step_fn(p, s, obs, dirs, valid, level, normals, seed, step):
        loss, g = jax.value_and_grad(loss_fn)(p, obs, dirs, valid, level, normals, seed, step)
        upd, s = opt.update(g, s, p)
        return optax.apply_updates(p, upd), s, loss

    pool = None
    if config.pool_size > 0:
        t0 = time.time()
        pool = sample_observations(rng, config.pool_size, data, "train")
        log(f"drew {config.pool_size} training samples in {time.time() - t0:.1f} s")
    history = []
    t0 = time.time()
    step = 0
    running = None
    for step in range(config.steps):
        if pool is not None:
            batch = _take(pool, rng.integers(0, config.pool_size, config.batch_size))
        else:
            batch = sample_observations(rng, config.batch_size, data, "train")
        key, k = jax.random.split(key)
        params, opt_state, loss = step_fn(
            params, opt_state, batch.obs, batch.dirs, batch.valid, batch.level, batch.normals, seed_from_key(k), jnp.int32(step)
        )
        loss = float(loss)
        running = loss if running is None else 0.98 * running + 0.02 * loss
        if step % 100 == 0:
            history.append((step, running))
            log(f"step {step:6d}  loss {np.degrees(running):6.2f} deg  {time.time() - t0:7.1f} s")
        if time.time() - t0 > config.max_seconds:
            log(f"stopping at step {step}: wall-clock budget {config.max_seconds} s reached")
            break
    wall = time.time() - t0
    meta = {
        "arch": dict(arch or {}),
        "dropout_rate": rate,
        "sigma0": 0.05,
        "steps": step + 1,
        "batch_size": config.batch_size,
        "learning_rate": config.learning_rate,
        "train_seconds": round(wall, 1),
        "seed": config.seed,
        "data": dataclasses.asdict(data),
    }
    if rotations != 1:
        if name != "sparsenet":
            raise ValueError(f"rotations apply to sparsenet only, got {name!r}")
        meta["rotations"] = int(rotations)
    if init is not None:
        meta["init"] = {k: init.meta.get(k) for k in ("steps", "train_seconds", "learning_rate", "data", "init") if k in init.meta}
    net = Pretrained(name, module, params, meta)
    if val_num is None:
        val_num = 2000 if name == "cnnps" else 20000
    val = validate_network(net, data, num=val_num, seed=config.seed + 1, ls_config=ls_config)
    meta["sigma0"] = val["sigma0"]
    meta["validation"] = val
    log(f"validation: {val}")
    return Pretrained(name, module, params, meta), history


def validate_network(net: Pretrained, data: TrainDataConfig, num: int = 20000, seed: int = 1, num_samples: int = 10, ls_config=LeastSquaresConfig()):
    """Held-out-material validation (``val`` split): mean angular error per material family for
    the network (MC mean of ``num_samples``) and least squares, the calibrated ``sigma0`` and the
    Spearman correlation of the MC spread with the error."""
    from scipy.stats import spearmanr

    rng = np.random.default_rng(seed)
    batch = sample_observations(rng, num, data, "val")
    method = "cnnps" if net.name == "cnnps" else "sparse"
    seed_u = jnp.asarray([seed, seed + 1], jnp.uint32)
    pid = jnp.arange(num, dtype=jnp.int32)

    @jax.jit
    def run(obs, dirs, valid, level):
        n, _, spread = estimate_normals_pixels(obs, dirs, valid, pid[: obs.shape[0]], seed_u, method=method, net=net, num_samples=num_samples, sigma0=1.0, ls_config=ls_config, ls_gate=None, level=level)
        n_ls, _, _ = least_squares_pixels(obs, dirs, valid, ls_config)
        return n, spread, n_ls

    chunk = 2000 if method == "cnnps" else num
    outs = [run(*(a[i : i + chunk] for a in (batch.obs, batch.dirs, batch.valid, batch.level))) for i in range(0, num, chunk)]
    n, spread, n_ls = (np.concatenate([np.asarray(o[j]) for o in outs]) for j in range(3))
    err = np.degrees(np.asarray(angle_between(jnp.asarray(n), jnp.asarray(batch.normals))))
    err_ls = np.degrees(np.asarray(angle_between(jnp.asarray(n_ls), jnp.asarray(batch.normals))))
    res = {"num": num}
    for f, fam in enumerate(("diffuse", "glossy", "metallic")):
        s = batch.family == f
        if s.any():
            res[f"mae_{fam}"] = round(float(err[s].mean()), 3)
            res[f"mae_ls_{fam}"] = round(float(err_ls[s].mean()), 3)
    pos = spread[spread > 0]
    res["sigma0"] = float(np.median(pos) / np.log(2.0)) if pos.size else 0.05
    res["spearman_spread_error"] = round(float(spearmanr(spread, err).correlation), 3)
    return res
