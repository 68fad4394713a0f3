"""The room light in a stop's LED images, estimated from the images themselves (no dark frame).

Uncontrolled light that is steady during a stop adds the same image ``a(x)`` to each of its LED
images: ``I_k(x) = rho(x) e_k(x) max(0, n . l_k(x)) + a(x)``. A dark frame (every LED off,
``jmvps.io.CaptureView.ambient``) measures ``a`` directly. Without one, ``a`` is a fourth
unknown of each pixel's Lambertian fit, ``I_k = [e_k l_k, 1] . [b, a]`` (Woodham 1980 with a
constant term). For distant lights on a ring around the lens it cannot be told from ``b_z`` (the
LED directions share one elevation), but the rig's LEDs are near: across the object the
directions towards the LEDs on either side of the ring differ in elevation by 10-20 degrees
(4 cm ring, 10 cm away), which makes the constant observable, if noisily (the 4 x 4 systems'
condition number is ~1e3 against ~10 for the 3 x 3 ones). Hence:

1. per pixel, the 4-unknown least squares on the observations above ``dark`` of the pixel's
   brightest one (cast shadows out), then again on those with shading ``l_k . n > min_shading``
   under the first fit's normal (attached shadows out); at least 5 such observations;
2. ``a`` clipped to ``[0, min_k I_k]`` (light only adds, and no LED image is darker than the
   room light alone), and smoothed by a masked Gaussian of ``sigma`` pixels over the pixels that
   have a fit (normalised convolution; it also fills the mask pixels without one).

Measured on one view of the built-in sculpture (250 px, true near-field lights and depth), mean
error of the default normals (``method="sparse"``) with 0 / 1 / 2 / 3 external lights: 0.67 /
10.4 / 15.1 / 20.9 deg on the raw images, 0.70 / 1.87 / 2.25 / 2.72 deg after subtracting this
estimate, 0.68 / 0.91 / 1.03 / 1.20 deg after a dark frame.

It needs the LED intensities to about 1 %: a constant per pixel is what an intensity error also
looks like where the shading varies little across the ring. With 5 % random intensity errors it
recovers a quarter of the room light (uniform intensities: 15 %), and the self-calibration of
:func:`calibrate_intensities` is itself biased by room light (one external light: 9.5 % off).
Alternating the two converges slowly (4 rounds: ambient error 0.20 -> 0.12 of the mean
observation, intensities 6.7 -> 3.3 %), so the pipeline does not use it (inside ``jmvps.step`` from the LCNet
intensities it took one external light's normals from 14.6 to only 9.2 deg): for a rig whose
intensities are measured (in the dark, or with dark frames) it is usable as is; a joint
calibration of intensities and room light is future work. A dark frame
(``jmvps.io.CaptureView.ambient``) is the reliable way.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..refine._filters import _separable, gaussian_kernel1d
from ._lights import Lights, pixel_lights

__all__ = ["estimate_ambient", "subtract_ambient"]


def _fit4(A, obs, w, ridge: float = 1e-6):
    """Per-pixel weighted least squares ``obs ~ [A, 1] . x``: ``(H, W, 4)`` solution (0 where
    singular) from ``A`` ``(H, W, L, 3)``, ``obs`` / ``w`` ``(H, W, L)``."""
    A4 = jnp.concatenate([A, jnp.ones(A.shape[:-1] + (1,), A.dtype)], -1)
    M = jnp.einsum("hwl,hwli,hwlj->hwij", w, A4, A4)
    r = jnp.einsum("hwl,hwli,hwl->hwi", w, A4, obs)
    scale = jnp.trace(M, axis1=-2, axis2=-1)[..., None, None] / 4.0
    M = M + ridge * jnp.maximum(scale, 1e-30) * jnp.eye(4, dtype=A.dtype)
    x = jnp.linalg.solve(M, r[..., None])[..., 0]
    return jnp.where(jnp.isfinite(x), x, 0.0)


@jax.jit
def _estimate(images, lights, mask, dark, min_shading, sigma_kernel):
    L, H, W = images.shape
    d, gain = pixel_lights(lights, (H, W))
    A = gain[..., None] * d
    obs = jnp.moveaxis(images, 0, -1)
    m = mask[..., None]
    bright = (obs >= dark * jnp.max(obs, -1, keepdims=True)) & m
    x = _fit4(A, obs, bright.astype(obs.dtype))
    n = x[..., :3] / jnp.maximum(jnp.linalg.norm(x[..., :3], axis=-1, keepdims=True), 1e-12)
    lit = bright & (jnp.einsum("hwlc,hwc->hwl", d, n) > min_shading)
    x = _fit4(A, obs, lit.astype(obs.dtype))
    fitted = mask & (jnp.sum(lit, -1) >= 5) & (jnp.linalg.norm(x[..., :3], axis=-1) > 0)
    # no LED image is darker than the room light alone; the sign only after smoothing, so that
    # the fit's noise averages out instead of being rectified into a positive bias
    a = jnp.minimum(x[..., 3], jnp.min(obs, -1))
    a = jnp.where(fitted, a, 0.0)
    # normalised convolution over the fitted pixels, read at every mask pixel
    num = _separable((a * fitted)[..., None], sigma_kernel)[..., 0]
    den = _separable(fitted.astype(a.dtype)[..., None], sigma_kernel)[..., 0]
    smooth = jnp.where(den > 1e-6, num / jnp.where(den > 1e-6, den, 1.0), 0.0)
    return jnp.where(mask, jnp.maximum(smooth, 0.0), 0.0).astype(images.dtype)


def estimate_ambient(images, lights: Lights, mask, *, sigma: float = 2.0, dark: float = 0.05,
                     min_shading: float = 0.05):
    """The steady room light in a stop's LED images (see the module docstring). Jittable.

    Args:
        images: ``(L, H, W)`` linear radiance, ``L >= 4``.
        lights: the LEDs (:class:`NearLights` for a ring around the lens: with
            :class:`DistantLights` on a ring the constant is not observable and the fit only
            returns noise).
        mask: ``(H, W)`` bool object mask.
        sigma: smoothing in pixels (> 0).
        dark: observations below this fraction of the pixel's brightest one are left out.
        min_shading: observations whose shading under the first fit's normal is below this are
            left out of the second fit.

    Returns:
        ``(H, W)`` ambient radiance (same units as ``images``), 0 outside the mask.

    Raises:
        ValueError: fewer than 4 images, a mask of another size, or ``sigma <= 0``.
    """
    images = jnp.asarray(images, jnp.float32)
    mask = jnp.asarray(mask, bool)
    if images.ndim != 3 or images.shape[0] < 4:
        raise ValueError(f"estimate_ambient needs (L, H, W) images with L >= 4 (a 4-unknown fit), got shape {images.shape}")
    if mask.shape != images.shape[1:]:
        raise ValueError(f"mask must have shape {images.shape[1:]}, got {mask.shape}")
    return _estimate(images, lights, mask, jnp.float32(dark), jnp.float32(min_shading), gaussian_kernel1d(sigma))


def subtract_ambient(images, ambient):
    """``max(images - ambient, 0)``: ``(L, H, W)`` minus an ``(H, W)`` ambient image."""
    return jnp.maximum(jnp.asarray(images) - jnp.asarray(ambient)[None], 0.0)
