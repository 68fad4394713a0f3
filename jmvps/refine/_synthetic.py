"""Synthetic photometric-stereo normals with a confidence that tracks their error, for evaluating
the refinement before (or without) the normal network."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ..geometry import safe_normalize
from ._filters import masked_gaussian_blur

__all__ = ["perturb_normals", "depth_discontinuities"]


def _smooth_field(key, shape, sigma):
    f = masked_gaussian_blur(jax.random.normal(key, shape), jnp.ones(shape, bool), sigma)
    f = (f - jnp.mean(f)) / jnp.maximum(jnp.std(f), 1e-12)
    return jax.nn.sigmoid(2.0 * f)  # roughly uniform in (0, 1)


def _rotate_small(n, axis, angle):
    """Rodrigues rotation of ``n`` about unit ``axis`` by ``angle`` (radians), per pixel."""
    c, s = jnp.cos(angle)[..., None], jnp.sin(angle)[..., None]
    return n * c + jnp.cross(axis, n) * s + axis * jnp.sum(axis * n, -1, keepdims=True) * (1 - c)


@functools.partial(jax.jit, static_argnames=(
    "sigma_min_deg", "sigma_max_deg", "field_sigma", "outlier_fraction", "outlier_deg", "bias_deg",
    "confidence_scale_deg", "confidence_noise", "discontinuity", "discontinuity_confidence"))
def perturb_normals(key, normals, mask, *, sigma_min_deg: float = 1.0, sigma_max_deg: float = 15.0,
                    field_sigma: float = 12.0, outlier_fraction: float = 0.03,
                    outlier_deg: tuple[float, float] = (25.0, 45.0), bias_deg: float = 1.0,
                    confidence_scale_deg: float = 99.0, confidence_noise: float = 0.1, depth=None,
                    discontinuity: float = 0.03, discontinuity_confidence: float = 0.1):
    """Noisy normals and a correlated confidence, imitating an uncertainty-aware PS network.

    * per-pixel angular noise of standard deviation ``sigma(p)`` varying smoothly over the image
      between ``sigma_min_deg`` and ``sigma_max_deg`` (regions that are harder for PS: specular,
      shadowed, textured), about a random axis perpendicular to the normal;
    * ``outlier_fraction`` of the pixels rotated by ``outlier_deg`` (gross failures);
    * a global rotation by ``bias_deg`` about a random axis (PS's low-frequency bias);
    * confidence ``Lambda = c / (c + sigma_eff)`` with ``c = confidence_scale_deg`` and ``sigma_eff``
      the pixel's noise level in degrees (outliers: their angle with probability 0.8, else the base
      level — an imperfect detector), its odds ``Lambda / (1 - Lambda)`` jittered by a factor
      ``exp(confidence_noise * N(0, 1))``, clipped to [0, 0.995]. Then the Eq. 3 weight ratio
      ``Lambda / (1 - Lambda) = c / sigma_eff`` is inversely proportional to the normal's error
      (inverse-standard-deviation weighting; ``c = 99`` gives 0.99 at 1 degree, 0.87 at 15);
    * with ``depth`` given, pixels at a depth discontinuity inside the mask (a neighbour with
      ``|dz| / z > discontinuity``: self-occlusions, where a pixel mixes two surfaces and a PS
      network's normal is ill-defined) get ``Lambda * discontinuity_confidence``.

    Jit-compiled, one program per shape and settings (static): run eagerly, its ~60 operations
    were each dispatched and compiled on their own (one 48x56 view, the refinement notebook's,
    2-core machine: first call 5.8 s eager against 2.9 s compiled at load ~3.5, 22.1 s against
    7.8 s at load ~12).

    Args:
        key: PRNG key.
        normals: ``(H, W, 3)`` ground-truth unit normals (camera frame, 0 outside).
        mask: ``(H, W)`` bool.

    Returns:
        ``(noisy_normals (H, W, 3), confidence (H, W))``, both 0 outside the mask.
    """
    mask = jnp.asarray(mask).astype(bool)
    n = jnp.asarray(normals, jnp.float32)
    H, W = mask.shape
    ks = jax.random.split(key, 8)
    level = _smooth_field(ks[0], (H, W), field_sigma)
    sigma = jnp.radians(sigma_min_deg + (sigma_max_deg - sigma_min_deg) * level)
    axis = safe_normalize(jnp.cross(n, jax.random.normal(ks[1], (H, W, 3))))
    angle = sigma * jax.random.normal(ks[2], (H, W))
    out = jax.random.uniform(ks[3], (H, W)) < outlier_fraction
    out_angle = jnp.radians(jax.random.uniform(ks[4], (H, W), minval=outlier_deg[0], maxval=outlier_deg[1]))
    angle = jnp.where(out, out_angle, angle)
    noisy = _rotate_small(n, axis, angle)
    g_axis = safe_normalize(jax.random.normal(ks[5], (3,)))
    noisy = _rotate_small(noisy, jnp.broadcast_to(g_axis, noisy.shape), jnp.full((H, W), jnp.radians(bias_deg)))
    # Keep the normals facing the camera (the rotation may tip grazing ones over).
    noisy = safe_normalize(jnp.where(noisy[..., 2:3] > 0, noisy * jnp.array([1.0, 1.0, -1.0]), noisy))
    detected = jax.random.uniform(ks[6], (H, W)) < 0.8
    sig_eff = jnp.degrees(jnp.where(out & detected, out_angle, sigma))
    odds = confidence_scale_deg / sig_eff * jnp.exp(confidence_noise * jax.random.normal(ks[7], (H, W)))
    lam = jnp.clip(odds / (1.0 + odds), 0.0, 0.995)
    if depth is not None:
        lam = jnp.where(depth_discontinuities(depth, mask, discontinuity), lam * discontinuity_confidence, lam)
    return jnp.where(mask[..., None], noisy, 0.0), jnp.where(mask, lam, 0.0)


def depth_discontinuities(depth, mask, threshold: float = 0.03):
    """Mask pixels with a 4-neighbour in the mask whose depth differs by more than ``threshold``
    relative (``|z_q - z_p| / min(z_p, z_q)``), or a neighbour outside the mask is not counted.

    Returns:
        ``(H, W)`` bool.
    """
    z = jnp.asarray(depth)
    m = jnp.asarray(mask).astype(bool)
    out = jnp.zeros(m.shape, bool)
    for axis in (0, 1):
        a = jax.lax.slice_in_dim(z, 0, z.shape[axis] - 1, axis=axis)
        b = jax.lax.slice_in_dim(z, 1, z.shape[axis], axis=axis)
        ma = jax.lax.slice_in_dim(m, 0, m.shape[axis] - 1, axis=axis)
        mb = jax.lax.slice_in_dim(m, 1, m.shape[axis], axis=axis)
        jump = ma & mb & (jnp.abs(a - b) > threshold * jnp.maximum(jnp.minimum(a, b), 1e-9))
        pad_lo = [(0, 0), (0, 0)]
        pad_hi = [(0, 0), (0, 0)]
        pad_lo[axis] = (1, 0)
        pad_hi[axis] = (0, 1)
        out = out | jnp.pad(jump, pad_lo) | jnp.pad(jump, pad_hi)
    return out & m
