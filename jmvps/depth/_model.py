"""A compact DPT/MiDaS-like monocular depth network (flax.linen) and its inference interface.

Architecture (Ranftl et al. 2021 "Vision Transformers for Dense Prediction", scaled down to a
convolutional encoder so it runs in well under 100 ms per view on a CPU):

* the input (median image, mask) is resized to ``input_size`` x ``input_size`` — as MiDaS resizes
  to its network resolution — and normalised per image (divided by its 99th mask percentile);
* encoder: four stages of (strided 3x3 conv, GroupNorm, GELU, residual 3x3 block), features at
  1/2, 1/4, 1/8, 1/16 of the input ("multi-scale features", DPT's reassemble stage);
* decoder: DPT's fusion blocks — start from the coarsest feature, at every level add the
  projected skip feature, refine with a residual conv unit, upsample by 2 (bilinear);
* head: conv, upsample to the input size, conv to one channel, softplus: a **positive relative
  inverse depth** (affine-ambiguous, like MiDaS' output), resized back to the image size and set to
  0 outside the mask.

Interface: :class:`DepthModel` (module + config) and :func:`predict_inverse_depth` (pure function
of ``params``). A converted MiDaS v3.1 checkpoint plugs in by providing any callable with the same
signature ``(params, image (H, W), mask (H, W)) -> inverse depth (H, W)`` (see
:class:`InverseDepthPredictor`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp

from ._order import _masked_order_statistics, median_over_axis

__all__ = ["DepthNetConfig", "DepthNet", "DepthModel", "InverseDepthPredictor", "normalize_image",
           "predict_inverse_depth", "median_image"]


@dataclasses.dataclass(frozen=True)
class DepthNetConfig:
    """Shape-defining settings of :class:`DepthNet` (static).

    Attributes:
        input_size: network resolution (square), pixels; a multiple of 16.
        widths: channels of the four encoder stages.
        decoder_width: channels of the fusion decoder.
        groups: GroupNorm groups.
    """

    input_size: int = 128
    widths: tuple[int, int, int, int] = (16, 24, 32, 48)
    decoder_width: int = 24
    groups: int = 8

    def __post_init__(self):
        if self.input_size % 16:
            raise ValueError(f"DepthNetConfig.input_size must be a multiple of 16, got {self.input_size}")


class _ResidualUnit(nn.Module):
    width: int
    groups: int

    @nn.compact
    def __call__(self, x):
        y = nn.gelu(nn.GroupNorm(num_groups=self.groups)(x))
        y = nn.Conv(self.width, (3, 3))(y)
        y = nn.gelu(nn.GroupNorm(num_groups=self.groups)(y))
        y = nn.Conv(self.width, (3, 3))(y)
        return x + y


def _upsample2(x):
    n, h, w, c = x.shape
    return jax.image.resize(x, (n, 2 * h, 2 * w, c), "bilinear")


class DepthNet(nn.Module):
    """Encoder-decoder; input ``(N, S, S, 2)`` (normalised image, mask), output ``(N, S, S)``."""

    config: DepthNetConfig = DepthNetConfig()

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        feats = []
        for width in cfg.widths:
            x = nn.Conv(width, (3, 3), strides=(2, 2))(x)
            x = nn.gelu(nn.GroupNorm(num_groups=cfg.groups)(x))
            x = _ResidualUnit(width, cfg.groups)(x)
            feats.append(x)
        d = cfg.decoder_width
        y = nn.Conv(d, (1, 1))(feats[-1])
        y = _ResidualUnit(d, cfg.groups)(y)
        for f in reversed(feats[:-1]):
            y = _upsample2(y)
            y = y + _ResidualUnit(d, cfg.groups)(nn.Conv(d, (1, 1))(f))
            y = _ResidualUnit(d, cfg.groups)(y)
        y = nn.gelu(nn.Conv(d // 2, (3, 3))(y))
        y = _upsample2(y)
        y = nn.Conv(1, (3, 3))(y)
        return nn.softplus(y[..., 0])


def median_image(images):
    """``I_si = median(I_1..I_L)`` over the light axis (paper §3.2, after Li et al. 2020).

    Args:
        images: ``(..., L, H, W)`` one image per LED.

    Returns:
        ``(..., H, W)``; the numbers of ``jnp.median`` from a min/max sorting network over the
        ``L`` images instead of a sort (8 x 250 x 250, load 10.5: 28.8 -> 11.9 ms).
    """
    return _median_images(jnp.asarray(images))


@jax.jit
def _median_images(images):
    return median_over_axis(images, axis=-3)


def normalize_image(image, mask):
    """Divides by the 99th percentile of the mask pixels (exposure invariance); 0 outside the mask.

    The percentile is ``jnp.nanpercentile``'s (linear interpolation) from exact order statistics
    (``_order``), not a sort of the whole image."""
    image = jnp.asarray(image, jnp.float32)
    mask = jnp.asarray(mask).astype(bool)
    p99 = _masked_percentile(image, mask & ~jnp.isnan(image), 99.0)
    p99 = jnp.where(jnp.isfinite(p99) & (p99 > 0), p99, 1.0)
    return jnp.where(mask, image / p99, 0.0)


def _masked_percentile(x, mask, q: float):
    """``jnp.nanpercentile(where(mask, x, nan), q)`` (linear interpolation between the two order
    statistics around ``q / 100 (n - 1)``) from exact order statistics instead of a sort; NaN for
    an empty mask, as ``nanpercentile``."""
    n = jnp.sum(mask).astype(x.dtype)
    pos = jnp.asarray(q / 100.0, x.dtype) * (n - 1)
    lo, hi = jnp.floor(pos), jnp.ceil(pos)
    w_hi = pos - lo
    w_lo = 1 - w_hi
    v = _masked_order_statistics(x, mask, jnp.stack([lo, hi]).astype(jnp.int32))
    return jnp.where(n > 0, v[0] * w_lo + v[1] * w_hi, jnp.nan)


def _network_input(image, mask, size: int):
    x = jnp.stack([normalize_image(image, mask), jnp.asarray(mask, jnp.float32)], axis=-1)
    return jax.image.resize(x, (size, size, 2), "linear")


@functools.lru_cache(maxsize=None)
def _jitted_init(config: DepthNetConfig):
    # jit (cached per config): flax's eager init dispatches and compiles every layer separately.
    s = config.input_size
    return jax.jit(lambda key: DepthNet(config).init(key, jnp.zeros((1, s, s, 2), jnp.float32)))


class InverseDepthPredictor(Protocol):
    """Anything that maps ``(params, image (H, W), mask (H, W))`` to a relative inverse depth."""

    def __call__(self, params, image, mask) -> jnp.ndarray: ...


@dataclasses.dataclass(frozen=True)
class DepthModel:
    """The depth prior: a network config plus its pure prediction function.

    Attributes:
        config: :class:`DepthNetConfig`.
    """

    config: DepthNetConfig = DepthNetConfig()

    @property
    def net(self) -> DepthNet:
        return DepthNet(self.config)

    def init(self, key):
        """Initial parameters (``key`` first, as every random function here)."""
        return _jitted_init(self.config)(key)

    def apply_batch(self, params, x):
        """Network output on a prepared batch ``(N, S, S, 2)`` -> ``(N, S, S)``."""
        return self.net.apply(params, x)

    def predict(self, params, image, mask):
        """See :func:`predict_inverse_depth`."""
        return predict_inverse_depth(params, image, mask, config=self.config)


@functools.partial(jax.jit, static_argnames="config")
def predict_inverse_depth(params, image, mask, *, config: DepthNetConfig = DepthNetConfig()):
    """Relative inverse depth of one view from its median image.

    Args:
        params: :class:`DepthNet` parameters (``jmvps.depth.load_depth_params()`` for the shipped ones).
        image: ``(H, W)`` median image (linear radiance, any exposure).
        mask: ``(H, W)`` bool object mask.
        config: the network config the parameters belong to.

    Returns:
        ``(H, W)`` positive relative inverse depth inside the mask (affine-ambiguous: align with
        :func:`jmvps.depth.align_depth_prior`), 0 outside.
    """
    image = jnp.asarray(image)
    if image.ndim != 2 or jnp.shape(mask) != image.shape:
        raise ValueError(f"image and mask must both be (H, W), got {image.shape} and {jnp.shape(mask)}")
    H, W = image.shape
    x = _network_input(image, mask, config.input_size)[None]
    y = DepthNet(config).apply(params, x)[0]
    y = jax.image.resize(y, (H, W), "linear")
    return jnp.where(jnp.asarray(mask, bool), y, 0.0)
