"""Shipped weights of the normal networks: ``jmvps/weights/<name>.msgpack`` (flax
serialisation of the parameter pytree) + ``<name>.json`` (architecture, dropout rate, the
confidence scale ``sigma0``) + ``<name>.md`` (model card with the reproducing command).
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from ._cnnps import CNNPS
from ._sparse import SparsePSNet

__all__ = ["Pretrained", "WEIGHTS_DIR", "PRETRAINED_NAMES", "init_model", "load_pretrained", "save_pretrained"]

WEIGHTS_DIR = pathlib.Path(__file__).resolve().parent.parent / "weights"
PRETRAINED_NAMES = ("cnnps", "sparsenet")


class Pretrained(NamedTuple):
    """A network with its parameters and metadata (``meta`` holds ``dropout_rate``, ``sigma0``)."""

    name: str
    module: Any
    params: Any
    meta: dict


def _module(name: str, arch: dict):
    if name == "cnnps":
        return CNNPS()
    if name == "sparsenet":
        return SparsePSNet(**arch)
    raise ValueError(f"unknown normal network {name!r}; expected one of {PRETRAINED_NAMES}")


def init_model(name: str, key, arch: dict | None = None):
    """Fresh ``(module, params)`` for ``name`` in ``PRETRAINED_NAMES``."""
    from ._dropout import DropoutContext

    arch = dict(arch or {})
    module = _module(name, arch)
    drop = DropoutContext(jnp.zeros((2,), jnp.uint32), jnp.int32(0), None, 0.0)
    if name == "cnnps":
        params = module.init(key, jnp.zeros((1, 32, 32, 1)), drop)
    else:
        params = module.init(key, jnp.zeros((1, 8, 9)), jnp.ones((1, 8), bool), jnp.zeros((1, 3)), drop, jnp.ones((1,)))
    return module, params


def save_pretrained(name: str, params, meta: dict, directory: pathlib.Path | str = WEIGHTS_DIR) -> pathlib.Path:
    """Writes ``<name>.msgpack`` and ``<name>.json`` into ``directory``; returns the msgpack path.

    ``meta["storage_dtype"] == "float16"`` stores the weights in half precision (loaded back as
    float32).
    """
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.msgpack"
    params = jax.device_get(params)
    if meta.get("storage_dtype") == "float16":  # CNN-PS's 2.6 M-weight Dense layer: 5 MB, not 10
        params = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float16), params)
    path.write_bytes(flax.serialization.to_bytes(params))
    (directory / f"{name}.json").write_text(json.dumps(meta, indent=2, sort_keys=True))
    return path


def load_pretrained(name: str, directory: pathlib.Path | str = WEIGHTS_DIR) -> Pretrained:
    """Loads a shipped (or freshly trained) network.

    Args:
        name: ``"cnnps"`` or ``"sparsenet"``.
        directory: where the files are (the package's ``weights`` folder by default).

    Raises:
        ValueError: unknown name; FileNotFoundError: weights missing (train them with
            ``python train/train_normals.py --model <name>``).
    """
    if name not in PRETRAINED_NAMES:
        raise ValueError(f"unknown normal network {name!r}; expected one of {PRETRAINED_NAMES}")
    directory = pathlib.Path(directory)
    path = directory / f"{name}.msgpack"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found; train it with `python train/train_normals.py --model {name}`")
    meta = json.loads((directory / f"{name}.json").read_text())
    module, template = init_model(name, jax.random.PRNGKey(0), meta.get("arch"))
    params = flax.serialization.from_bytes(template, path.read_bytes())
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)
    return Pretrained(name, module, params, meta)
