"""A sparse-light photometric-stereo network of our own (per pixel, set input, MC dropout).

CNN-PS rasterises the lights into a 32 x 32 map, which is 99% empty for our 3-8 LED ring. This
network instead reads the set of ``L`` (observation, light direction) pairs directly and is
invariant to their order (DeepSets, Zaheer et al. 2017; max + mean pooling as in PS-FCN, Chen et
al. 2018). It refines the robust least-squares normal ``n0`` (Woodham 1980) rather than
regressing from scratch, so few parameters and little training are needed.

Per pixel, element features (view frame, ``m~_k = m_k / max_j m_j``)::

    f_k = [m~_k, l_k, m~_k l_k, l_k . n0, m~_k - a~ max(0, l_k . n0)]      (9 values)

``a~`` is the least-squares albedo over ``max_j m_j``, so the last entry is the observation's
residual under the Lambertian fit (large for highlights, negative for cast shadows). Then::

    trunk:  phi = relu(D64(relu(D64(f_k))))  -> [masked mean, masked max] over k (128)
            z   = relu(D96([pool, n0, L_valid / 8 (, log level)]))
    head:   n   = normalise(n0 + D3(Drop(relu(D48(Drop(z))))))

With ``context=True`` the trunk also reads the pixel's *relative brightness*
``level = max_k m_k / q95`` where ``q95`` is the (lower) 95th percentile of ``max_k m_k`` over the
view's pixels (:func:`brightness_level`, ``LEVEL_PERCENTILE``): the one piece of view-level
evidence a per-pixel net lacks. The view's pixels share the exposure and (up to texture) the
albedo, so on a metal a pixel inside the specular lobe (near-frontal normal, level ~1) and one
in the dim diffuse regime (tilted ~30 degrees, level ~0.2) are told apart, while their patterns
``m~_k`` (divided by the maximum) are nearly the same: without it the net (and least squares)
tilts near-frontal metal normals by ~25 degrees (measured on the val split, 8 LEDs, preset
``metallic``). A high quantile, not the median, because the brightest pixels of a curved object
are its near-frontal ones whatever the spread of its other normals (the median shifts with that
spread: training samples hold more grazing normals than views). Training takes it over the
``samples_per_material`` samples that share one material (``_data``); ``estimate_normals`` over
the view's mask pixels. It assumes a view shows a range of normals including near-frontal ones
(an object filling the frame), not e.g. a single tilted plane. The percentile is the net's
``level_percentile`` (default ``LEVEL_PERCENTILE`` = 95; training data:
``TrainDataConfig.level_percentile``). Not shipped (the shipped weights have no context): a
95th-percentile net reached 6.43 deg on the shared meshes' metallic views (8.27 shipped), but
that percentile had been picked by looking at those views. Chosen honestly on 189 rendered
procedural views (``evaluate/choose_level_percentile.py``; random non-preset materials, seeds >=
1e6) among nets fine-tuned with 50 / 75 / 95 / 99, the median wins (family-mean error 4.00 deg,
no context 4.12, 95th 4.47; metallic 9.23 / 9.63 / 10.70) and gives 11.46 deg on the shared
meshes' metallic views (no context 8.27): not shipped. No percentile clearly helps on the
validation metals (per-view change vs no context: 50 -0.40 +- 0.39, 95 +1.06 +- 0.49, 99 +0.41
+- 0.32 deg); the high ones lose on polished metals (roughness < 0.3: 95 +4.3 deg) and even
without those change it by only +0.13 +- 0.51 (95) / -0.37 +- 0.27 (99), far from the -1.8 deg
the 95th-percentile net showed on the shared meshes (session 7).

Dropout (rate ``dropout_rate``) sits only in the head, so an S-sample MC-dropout pass costs one
trunk evaluation plus S small heads (the uncertainty is that of the head's weights, the part that
maps the pooled evidence to a normal).

Convention: inputs and the output normal are in the pixel's view frame (``+z`` to the camera).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ..geometry import safe_normalize
from ._dropout import DropoutContext

__all__ = ["SparsePSNet", "sparse_features", "brightness_level", "level_feature", "LEVEL_PERCENTILE", "lower_quantile_np"]

LEVEL_PERCENTILE = 95


def sparse_features(obs, dirs, valid, n0, albedo):
    """Per-element input features of :class:`SparsePSNet`.

    Args:
        obs: ``(P, L)`` observations over gains; dirs: ``(P, L, 3)`` view-frame light directions;
        valid: ``(P, L)`` bool; n0: ``(P, 3)`` least-squares normals; albedo: ``(P,)`` their albedo.

    Returns:
        ``(P, L, 9)`` features (0 for invalid elements).
    """
    o = jnp.where(valid, obs, 0.0)
    omax = jnp.max(o, axis=-1, keepdims=True)
    scale = jnp.where(omax > 0, omax, 1.0)
    m = o / scale
    a = albedo[:, None] / scale
    ln = jnp.einsum("pki,pi->pk", dirs, n0)
    res = m - a * jnp.maximum(ln, 0.0)
    f = jnp.concatenate([m[..., None], dirs, m[..., None] * dirs, ln[..., None], res[..., None]], -1)
    return jnp.where(valid[..., None], f, 0.0)


def brightness_level(omax, ref):
    """Relative brightness ``omax / ref`` (1 where either is not positive).

    Args:
        omax: ``(P,)`` per-pixel maximum observation ``max_k m_k`` (gains divided out).
        ref: scalar (or broadcastable) reference, the lower ``LEVEL_PERCENTILE``-th percentile of
            ``omax`` over the view's pixels with ``omax > 0`` (``_estimate.masked_lower_quantile``;
            training: :func:`lower_quantile_np` over a material's samples).
    """
    ok = (omax > 0) & (ref > 0)
    return jnp.where(ok, omax / jnp.where(ok, ref, 1.0), 1.0)


def lower_quantile_np(x, percent: int):
    """The ``((n - 1) percent) // 100``-th smallest of the ``n`` positive entries of ``x`` (None
    if none): integer arithmetic, so training and ``_estimate.masked_lower_quantile`` agree."""
    import numpy as np

    s = np.sort(np.asarray(x)[np.asarray(x) > 0])
    return s[((s.size - 1) * int(percent)) // 100] if s.size else None


def level_feature(level):
    """Trunk input from :func:`brightness_level`: ``log(level)`` clipped to ``[-5, 5]``, ``(P, 1)``."""
    return jnp.clip(jnp.log(jnp.maximum(level, 1e-6)), -5.0, 5.0)[:, None]


class SparsePSNet(nn.Module):
    """Set network over (observation, light) pairs; see the module docstring.

    Use ``apply(params, ..., method=SparsePSNet.trunk)`` once and
    ``apply(params, ..., method=SparsePSNet.head)`` per MC sample; ``__call__`` does both.
    ``context``: the trunk also reads ``level`` (see the module docstring; None = level 1).
    ``level_percentile``: the percentile of the view's pixel maxima that ``level`` divides by
    (``estimate_normals`` reads it from here; training data: ``TrainDataConfig.level_percentile``;
    stored in the weights' ``meta["arch"]``; no parameters depend on it).
    """

    width: int = 64
    hidden: int = 96
    head_hidden: int = 48
    context: bool = False
    level_percentile: int = LEVEL_PERCENTILE

    def setup(self):
        self.phi1 = nn.Dense(self.width)
        self.phi2 = nn.Dense(self.width)
        self.rho1 = nn.Dense(self.hidden)
        self.rho2 = nn.Dense(self.head_hidden)
        self.out = nn.Dense(3, kernel_init=nn.initializers.zeros)

    def trunk(self, feats, valid, n0, level=None):
        """``(P, L, 9)`` features, ``(P, L)`` validity, ``(P, 3)`` n0 (and with ``context`` the
        ``(P,)`` relative brightness ``level``) -> ``(P, hidden)``."""
        phi = nn.relu(self.phi2(nn.relu(self.phi1(feats))))
        v = valid[..., None]
        cnt = jnp.sum(valid, axis=-1, keepdims=True).astype(phi.dtype)
        # the masked sum and max over the L elements as L - 1 elementwise steps: XLA's CPU
        # reduction over the middle axis of (P, L, width) took 0.37 / 0.43 ms per 2048 pixels
        # (8 LEDs, width 48, load 6), these 0.15 / 0.12 ms; the same pooling (sum up to its order)
        terms = jnp.where(v, phi, 0.0)
        highs = jnp.where(v, phi, -jnp.inf)
        total, mx = terms[:, 0], highs[:, 0]
        for k in range(1, phi.shape[1]):
            total, mx = total + terms[:, k], jnp.maximum(mx, highs[:, k])
        mean = total / jnp.maximum(cnt, 1.0)
        mx = jnp.where(cnt > 0, mx, 0.0)
        g = [mean, mx, n0, cnt / 8.0]
        if self.context:
            g.append(level_feature(jnp.ones(n0.shape[:1], n0.dtype) if level is None else level))
        g = jnp.concatenate(g, -1)
        return nn.relu(self.rho1(g))

    def head(self, z, n0, drop: DropoutContext):
        """``(P, hidden)`` trunk output -> ``(P, 3)`` unit normals (one dropout sample)."""
        h = nn.relu(self.rho2(drop.apply(z, 0)))
        d = self.out(drop.apply(h, 1))
        return safe_normalize(n0 + d)

    def __call__(self, feats, valid, n0, drop: DropoutContext, level=None):
        return self.head(self.trunk(feats, valid, n0, level), n0, drop)
