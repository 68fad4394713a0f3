"""First-view metric alignment of the depth prior from the photometric normals and the stand-off.

A relative inverse-depth prior ``p`` gives metric depth ``z = 1 / (s p + t)`` for unknown
``(s, t)``. Write it as ``z = a / (p + r)`` with ``r = t / s`` and ``a = 1 / s``:

* the *shape* depends on ``r`` only: ``grad log z = -grad p / (p + r)`` does not change with
  ``a``. The photometric normals fix it: with ``g(N)`` the log-depth gradients the normals imply
  (:func:`jmvps.geometry.normals_to_log_depth_gradients`), ``r`` minimises the confidence-weighted
  ``sum Λ |grad log z(r) - g(N)|^2`` over pairs of neighbouring mask pixels (a 1-D search);
* the *scale* ``a`` is fixed by the robot's stand-off: the object's centre, estimated as the point
  nearest to all normal lines of the aligned surface (:func:`jmvps.lights.object_centre`), is put
  at distance ``standoff`` from the camera.

This is what a robot knows at its first stop (its distance to the object) and what the images
say (the normals); the paper aligns with "the rig's known stand-off" and leaves the rest open.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import check_intrinsics, normals_to_log_depth_gradients, pixel_rays

__all__ = ["align_with_normals"]


def _pair_terms(p, mask):
    """Forward differences of ``p`` between horizontally / vertically adjacent mask pixels."""
    mu = mask[:, 1:] & mask[:, :-1]
    mv = mask[1:, :] & mask[:-1, :]
    return mu, mv


_PAIR_BLOCK = 8192


@jax.jit
def _pair_cost(r, dp, pp, gg, ww):
    """Unnormalised cost of every candidate ``r`` (robust: squared misfit capped at 0.01)."""
    def one(rk):
        e = -dp / (pp + rk) - gg
        return jnp.sum(ww * jnp.minimum(e**2, 0.01))
    return jax.lax.map(one, r, batch_size=16)


def align_with_normals(prior_inv_depth, normals, confidence, mask, K, standoff: float = None, *,
                       reference_depth=None, reference_mask=None,
                       num_candidates: int = 400, max_ratio: float = 50.0):
    """Metric depth from a relative inverse-depth prior, photometric normals and the stand-off.

    Args:
        prior_inv_depth: ``(H, W)`` relative inverse depth (positive inside the mask).
        normals: ``(H, W, 3)`` camera-frame unit normals (facing the camera).
        confidence: ``(H, W)`` Λ in [0, 1].
        mask: ``(H, W)`` bool.
        K: ``(3, 3)`` intrinsics.
        standoff: distance (metres) from the camera to the object's centre (first view).
        reference_depth, reference_mask: instead of the stand-off, fix the scale by the median
            ratio to a reference depth (later views: the model rendered at the predicted pose).
        num_candidates: grid size of the 1-D search over ``r`` (log-spaced, then refined).
        max_ratio: search ``r`` in ``(-min p, max_ratio * median p]``.

    Returns:
        ``(depth, info)``: ``(H, W)`` float32 metric depth (0 outside the mask) and a dict with
        ``ratio`` (``t / s``), ``scale`` (``a``), ``residual`` (weighted RMS log-gradient misfit).

    Raises:
        ValueError: empty mask, non-finite or non-positive prior in the mask, bad ``standoff``.
    """
    from ..lights import object_centre

    K = check_intrinsics(K)
    p = np.asarray(prior_inv_depth, np.float64)
    mask = np.asarray(mask, bool)
    if p.shape != mask.shape or p.ndim != 2:
        raise ValueError(f"prior_inv_depth {p.shape} and mask {mask.shape} must be the same (H, W)")
    if not mask.any():
        raise ValueError("align_with_normals: the mask is empty")
    if reference_depth is None and not (standoff is not None and float(standoff) > 0):
        raise ValueError(f"standoff must be > 0 metres, got {standoff}")
    pm = p[mask]
    if not np.all(np.isfinite(pm)):
        raise ValueError("prior_inv_depth has NaN/inf inside the mask")
    g, valid = normals_to_log_depth_gradients(np.asarray(normals, np.float32), np.asarray(K, np.float32))
    g, valid = np.asarray(g, np.float64), np.asarray(valid) & mask
    # grazing pixels (steep log-depth gradients, large finite-difference error) count less
    rays = np.asarray(pixel_rays(np.asarray(K, np.float32), *mask.shape), np.float64)
    cos = np.abs(np.sum(np.asarray(normals, np.float64) * rays, -1)) / np.linalg.norm(rays, axis=-1)
    lam = np.where(valid, np.clip(np.asarray(confidence, np.float64), 0, 1) * cos**2, 0.0)
    mu, mv = _pair_terms(p, valid)
    pmin, pmed = float(pm.min()), float(np.median(pm))
    if pmin + max_ratio * abs(pmed) <= 0:
        raise ValueError("prior_inv_depth must have a positive median inside the mask")
    # the pairs of both directions, padded (weight 0, p = median) to a multiple of _PAIR_BLOCK:
    # few distinct shapes, hence few compilations of the cost
    dp = np.concatenate([(p[:, 1:] - p[:, :-1])[mu], (p[1:, :] - p[:-1, :])[mv]])
    pp = np.concatenate([0.5 * (p[:, 1:] + p[:, :-1])[mu], 0.5 * (p[1:, :] + p[:-1, :])[mv]])
    gg = np.concatenate([0.5 * (g[:, 1:, 0] + g[:, :-1, 0])[mu], 0.5 * (g[1:, :, 1] + g[:-1, :, 1])[mv]])
    ww = np.concatenate([np.minimum(lam[:, 1:], lam[:, :-1])[mu], np.minimum(lam[1:, :], lam[:-1, :])[mv]])
    n = max(-(-len(dp) // _PAIR_BLOCK), 1) * _PAIR_BLOCK
    pad = lambda a, fill: np.concatenate([a, np.full(n - len(a), fill)]).astype(np.float32)  # noqa: E731
    terms = (pad(dp, 0.0), pad(pp, pmed), pad(gg, 0.0), pad(ww, 0.0))
    wsum = max(float(ww.sum()), 1e-12)

    def cost(r):
        # grad log z = -grad p / (p + r) (midpoint value of p for the pair)
        return np.asarray(_pair_cost(jnp.asarray(r, jnp.float32), *terms), np.float64) / wsum

    lo = -pmin + 1e-3 * abs(pmed)
    hi = max_ratio * abs(pmed)
    # log-spaced offsets above the pole at -pmin, then two zooms around the best
    grid = lo + (hi - lo) * np.geomspace(1e-5, 1.0, num_candidates)
    c = cost(grid)
    k = int(np.argmin(c))
    for _ in range(2):
        a0, a1 = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        grid = np.linspace(a0, a1, 64)
        c = cost(grid)
        k = int(np.argmin(c))
    r = float(grid[k])
    z_rel = np.where(mask, 1.0 / np.maximum(p + r, 1e-12), 0.0)
    if reference_depth is not None:
        ref = np.asarray(reference_depth, np.float64)
        rm = mask & np.asarray(reference_mask, bool) & (ref > 0) & np.isfinite(ref)
        if rm.sum() >= 10:
            a = float(np.median(ref[rm] / z_rel[rm]))
            return (a * z_rel).astype(np.float32), dict(ratio=r, scale=a, residual=float(np.sqrt(c[k])))
        if standoff is None:
            raise ValueError("align_with_normals: the reference depth overlaps the mask in fewer than 10 pixels")
    centre = object_centre(z_rel, K, np.asarray(normals, np.float64))
    dist = float(np.linalg.norm(centre))
    if not np.isfinite(dist) or dist <= 0:
        dist = float(np.median(z_rel[mask]))
    a = float(standoff) / dist
    depth = (a * z_rel).astype(np.float32)
    return depth, dict(ratio=r, scale=a, residual=float(np.sqrt(c[k])))
