"""Metric alignment of an affine-ambiguous depth prior (relative inverse depth up to scale and shift).

A MiDaS-style prior ``p`` satisfies ``1 / z ~ s p + t`` for unknown ``s, t`` (Ranftl et al. 2020).
The paper aligns it with the rig's known stand-off for the first view and with the model rendered
at the predicted pose afterwards (DESIGN.md, Eq. 3 paragraph). Both are offered here:

* :func:`align_depth_prior` fits ``(s, t)`` to any reference depth (least squares in inverse depth,
  optionally robust, Tukey IRLS);
* :func:`align_to_standoff` uses only the known distance from the camera to the object (the robot's
  nominal pose) and, optionally, the object's known depth extent.

Both are pure jnp (jittable, differentiable in the prior) and callable inside an outer
``jax.jit`` with every array (and ``distance``) traced. Invalid input raises ``ValueError``
eagerly: NaN/inf in the prior inside the mask, a NaN or negative reference depth. Under a trace
the values are *not* checked (a check there would need a host callback per call, which the
compiled per-stop step avoids): a NaN prior pixel inside the mask then makes the fit NaN, and
reference pixels that are NaN or <= 0 are simply not used (``ref > 0`` selects them).
Aligned inverse depths below ``1 / max_depth`` (behind or too far, which happens when the fit
extrapolates) are clamped to ``1 / max_depth`` — a documented fallback that keeps the output
finite and positive inside the mask.

The robust fit's medians are exact order statistics without a sort (``_order``): the same
numbers; measured on the demo view (250 x 250), old and new back to back at load 10.5:
``align_depth_prior(robust=True)`` 217 -> 51 ms, ``align_to_standoff`` 19 -> 6 ms.
"""

from __future__ import annotations

import functools

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..refine._checks import check_image_shapes, is_traced
from ._order import _masked_median, _masked_quantile

__all__ = ["AlignedPrior", "align_depth_prior", "align_to_standoff", "inverse_depth_to_depth"]


class AlignedPrior(NamedTuple):
    """Metric depth from an aligned prior.

    Fields:
        depth: ``(H, W)`` z-depth, metres, ``1 / (s p + t)`` inside the mask (clamped, see module),
            0 outside.
        scale: ``()`` ``s`` (metres^-1 per prior unit).
        shift: ``()`` ``t`` (metres^-1).
    """

    depth: jnp.ndarray
    scale: jnp.ndarray
    shift: jnp.ndarray


def _check_finite_in_mask(x, mask, name):
    """Raises if ``x`` is NaN/inf at a mask pixel (concrete inputs only; traced: unchecked)."""
    if is_traced(x, mask):
        return x
    bad = np.asarray(mask, bool) & ~np.isfinite(np.asarray(x))
    if bad.any():
        v, u = np.argwhere(np.asarray(bad))[0]
        raise ValueError(f"{name} has {int(bad.sum())} NaN/inf values inside the mask (first at (v, u) = ({v}, {u}))")
    return x


def inverse_depth_to_depth(inv_depth, mask, max_depth: float = 10.0):
    """``1 / inv_depth`` inside the mask with inverse depths below ``1 / max_depth`` clamped; 0 outside."""
    inv = jnp.maximum(inv_depth, 1.0 / max_depth)
    return jnp.where(mask, 1.0 / inv, 0.0)


def _weighted_affine_fit(p, y, w):
    """``argmin_{s,t} sum w (s p + t - y)^2`` in closed form; ``(s, t)``; constant fallback if degenerate."""
    sw = jnp.sum(w)
    sw_safe = jnp.where(sw > 0, sw, 1.0)
    mp = jnp.sum(w * p) / sw_safe
    my = jnp.sum(w * y) / sw_safe
    cov = jnp.sum(w * (p - mp) * (y - my))
    var = jnp.sum(w * (p - mp) ** 2)
    ok = var > 1e-12 * jnp.maximum(jnp.sum(w * p * p), 1e-30)
    s = jnp.where(ok, cov / jnp.where(ok, var, 1.0), 0.0)
    return s, my - s * mp


def align_depth_prior(prior_inv_depth, reference_depth, mask, *, robust: bool = False, iterations: int = 10,
                      tukey_c: float = 4.685, max_depth: float = 10.0) -> AlignedPrior:
    """Fits ``1 / z_ref ~ s p + t`` over the mask pixels with a reference depth, returns metric depth.

    Least squares in inverse depth (the space the prior is affine in). With ``robust=True``, a
    median/MAD initial fit (``s = MAD(y) / MAD(p)`` with the sign of the rank correlation) followed
    by iteratively reweighted least squares with Tukey's biweight on ``u = r / (c sigma)``,
    ``sigma = 1.4826 median |r|``: ``rho(u) = c^2/6 (1 - (1 - u^2)^3)`` for ``|u| < 1``, ``c^2/6``
    beyond; weight ``w(u) = (1 - u^2)^2`` for ``|u| < 1``, 0 beyond. A redescending kernel, because
    a wrong region of the prior is a *leverage* outlier (far off in ``p``) that a monotone kernel
    (Huber) does not reject.

    Args:
        prior_inv_depth: ``(H, W)`` relative inverse depth (any affine scale), finite in the mask.
        reference_depth: ``(H, W)`` metric z-depth (e.g. the TSDF rendered at the predicted pose),
            metres, 0 = no data; NaN or negative values inside the mask are an error.
        mask: ``(H, W)`` bool object mask.
        robust: use the robust fit (``iterations`` reweightings).
        tukey_c: Tukey threshold in units of the robust residual scale.
        max_depth: clamp for the output (see module docstring), metres.

    Returns:
        :class:`AlignedPrior`. With fewer than two reference pixels or a constant prior the fit
        degenerates to ``s = 0`` and ``t`` = mean reference inverse depth (a fronto-parallel plane);
        with no reference pixel at all the depth is ``max_depth`` everywhere in the mask.
    """
    check_image_shapes({"prior_inv_depth": (prior_inv_depth, ()), "reference_depth": (reference_depth, ()),
                        "mask": (mask, ())})
    p = jnp.asarray(prior_inv_depth)
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(jnp.float32)
    ref = jnp.asarray(reference_depth, p.dtype)
    mask = jnp.asarray(mask).astype(bool)
    p = _check_finite_in_mask(p, mask, "prior_inv_depth")
    if not is_traced(ref, mask):
        r_np = np.asarray(ref)
        bad_ref = np.asarray(mask) & (~np.isfinite(r_np) | (r_np < 0))
        if bad_ref.any():
            raise ValueError(f"reference_depth has {int(bad_ref.sum())} NaN or negative values inside the mask")
    return _fit_prior(p, ref, mask, robust=bool(robust), iterations=int(iterations), tukey_c=float(tukey_c),
                      max_depth=float(max_depth))


@functools.partial(jax.jit, static_argnames=("robust", "iterations", "tukey_c", "max_depth"))
def _fit_prior(p, ref, mask, *, robust, iterations, tukey_c, max_depth):
    """The fit of :func:`align_depth_prior` in one compiled call (inputs validated)."""
    valid = mask & (ref > 0)
    y = jnp.where(valid, 1.0 / jnp.where(valid, ref, 1.0), 0.0)
    p0 = jnp.where(mask, p, 0.0)
    w = valid.astype(p.dtype)
    s, t = _weighted_affine_fit(p0, y, w)
    if robust:
        # Start from a median / MAD fit (robust to < 50% outliers), not from the least squares.
        mp, my = _masked_median(p0, valid), _masked_median(y, valid)
        sp = _masked_median(jnp.abs(p0 - mp), valid)
        sy = _masked_median(jnp.abs(y - my), valid)
        sign = jnp.sign(jnp.sum(jnp.where(valid, jnp.sign(p0 - mp) * jnp.sign(y - my), 0.0)))
        s = jnp.where(sp > 0, sign * sy / jnp.where(sp > 0, sp, 1.0), 0.0)
        t = my - s * mp

        def reweight(_, st):
            s, t = st
            r = jnp.where(valid, s * p0 + t - y, 0.0)
            sigma = 1.4826 * _masked_median(jnp.abs(r), valid)
            u = r / (tukey_c * jnp.maximum(sigma, 1e-12))
            wr = jnp.where(valid & (jnp.abs(u) < 1.0), (1.0 - u * u) ** 2, 0.0)
            s_new, t_new = _weighted_affine_fit(p0, y, wr)
            enough = jnp.sum(wr > 0) >= 2
            return jnp.where(enough, s_new, s), jnp.where(enough, t_new, t)

        # a loop, not unrolled: the reweightings' order statistics are ~200 of the per-view step's
        # 2450 compiled kernels when written out ten times
        s, t = jax.lax.fori_loop(0, iterations, reweight, (s, t))
    any_ref = jnp.any(valid)
    t = jnp.where(any_ref, t, 1.0 / max_depth)
    s = jnp.where(any_ref, s, 0.0)
    depth = inverse_depth_to_depth(s * p0 + t, mask, max_depth)
    return AlignedPrior(depth, s, t)


def align_to_standoff(prior_inv_depth, mask, distance, *, depth_extent=None, quantiles=(0.05, 0.95),
                      max_depth: float = 10.0) -> AlignedPrior:
    """Aligns the prior for the first view from the rig's known stand-off (no reference depth).

    Assumption: the robot's nominal pose puts the object's **median** mask depth at ``distance``
    (the stand-off of the trajectory; the object is centred on the optical axis). One number fixes
    one unknown:

    * ``depth_extent=None``: zero shift (``1 / z = s p``); ``s = (1 / distance) / median(p)``. The
      prior must then be proportional to inverse depth (our depth network is trained to output a
      positive inverse depth; a MiDaS output can be handled the same way after its own shift);
    * ``depth_extent=e`` (metres, e.g. ~1.5 x the object radius for the depth range of the visible
      surface): the spread of the mask's inverse depth between the two ``quantiles`` is mapped to
      ``1 / (distance - e/2) - 1 / (distance + e/2)`` (fixing ``s``) and the median to
      ``1 / distance`` (fixing ``t``).

    Traceable (an outer ``jax.jit`` may trace the arrays, ``distance`` and ``depth_extent``;
    whether ``depth_extent`` is None is static).

    Args:
        prior_inv_depth: ``(H, W)`` relative inverse depth, finite in the mask (positive median
            when ``depth_extent`` is None, else ``ValueError``).
        mask: ``(H, W)`` bool.
        distance: stand-off, metres (> 0).
        depth_extent: optional known depth range of the visible surface, metres (< 2 distance).
        quantiles: the inverse-depth quantiles matched to the extent.
        max_depth: output clamp, metres.

    Returns:
        :class:`AlignedPrior`.
    """
    check_image_shapes({"prior_inv_depth": (prior_inv_depth, ()), "mask": (mask, ())})
    if not is_traced(distance, depth_extent):
        if not float(distance) > 0:
            raise ValueError(f"distance must be > 0 metres, got {distance}")
        if depth_extent is not None and not 0 < float(depth_extent) < 2 * float(distance):
            raise ValueError(f"depth_extent must be in (0, 2 * distance), got {depth_extent} (distance {distance})")
    p = jnp.asarray(prior_inv_depth)
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(jnp.float32)
    mask = jnp.asarray(mask).astype(bool)
    p = _check_finite_in_mask(p, mask, "prior_inv_depth")
    fit, med = _fit_standoff(p, mask, jnp.asarray(distance, p.dtype),
                             None if depth_extent is None else jnp.asarray(depth_extent, p.dtype),
                             quantiles=tuple(float(q) for q in quantiles), max_depth=float(max_depth))
    if depth_extent is None and not is_traced(p, mask, distance) and bool(np.any(np.asarray(mask))) and not float(med) > 0:
        raise ValueError(f"align_to_standoff without depth_extent needs a positive median prior, got {float(med)}")
    return fit


@functools.partial(jax.jit, static_argnames=("quantiles", "max_depth"))
def _fit_standoff(p, mask, distance, depth_extent, *, quantiles, max_depth):
    """The fit of :func:`align_to_standoff` in one compiled call: ``(AlignedPrior, median prior)``."""
    p0 = jnp.where(mask, p, 0.0)
    med = _masked_median(p0, mask)
    if depth_extent is None:
        s = jnp.where(med > 0, (1.0 / distance) / jnp.where(med > 0, med, 1.0), 0.0)
        t = jnp.where(med > 0, 0.0, 1.0 / distance)
    else:
        lo = _masked_quantile(p0, mask, quantiles[0])
        hi = _masked_quantile(p0, mask, quantiles[1])
        far, near = 1.0 / (distance + 0.5 * depth_extent), 1.0 / (distance - 0.5 * depth_extent)
        spread = hi - lo
        s = jnp.where(spread > 0, (near - far) / jnp.where(spread > 0, spread, 1.0), 0.0)
        t = 1.0 / distance - s * med
    depth = inverse_depth_to_depth(s * p0 + t, mask, max_depth)
    return AlignedPrior(depth, jnp.asarray(s), jnp.asarray(t)), med
