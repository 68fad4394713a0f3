"""First-view metric alignment of the depth prior from the photometric normals and the stand-off.

A relative inverse-depth prior ``p`` gives metric depth ``z = 1 / (s p + t)`` for unknown
``(s, t)``. Write it as ``z = a / (p + r)`` with ``r = t / s`` and ``a = 1 / s``:

* the *shape* depends on ``r`` only: ``grad log z = -grad p / (p + r)`` does not change with
  ``a``. The photometric normals fix it: with ``g(N)`` the log-depth gradients the normals imply
  (:func:`jmvps.geometry.normals_to_log_depth_gradients`), ``r`` minimises the confidence-weighted
  ``sum Λ |grad log z(r) - g(N)|^2`` over pairs of neighbouring mask pixels (a 1-D search);
* the *scale* ``a`` is fixed by the robot's stand-off: the object's centre, estimated as the point
  nearest to all normal lines of the aligned surface (as :func:`jmvps.lights.object_centre`), is
  put at distance ``standoff`` from the camera.

This is what a robot knows at its first stop (its distance to the object) and what the images
say (the normals); the paper aligns with "the rig's known stand-off" and leaves the rest open.

The whole alignment is one compiled float32 program whose shapes depend on the image size and a
static pair capacity only (the valid pairs are packed by a fixed-size ``jnp.nonzero``), so it runs
inside an outer ``jax.jit`` with every array traced (``max_pairs``).
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import check_intrinsics, normals_to_log_depth_gradients, pixel_rays
from ..refine._checks import is_traced
from ..lights._nearfield import object_centre_traced
from ._order import _masked_median

__all__ = ["align_with_normals"]

_MIN_PAIRS = 8192  # the smallest eager pair capacity
_RIDGE = 1e-2  # jmvps.lights.object_centre's default
_ZOOMS, _ZOOM_POINTS = 2, 64
_PAIR_CHUNK = 2048  # pair slots per step of the cost's loop (x 400 candidates: 3.3 MB of float32)




def _pair_cost(r, dp, pp, gg, ww, count, cap):
    """Unnormalised cost of every candidate ``r`` (robust: Geman-McClure of the misfit with scale ``cap``).

    Only the first ``count`` pair slots hold pairs (the rest weight 0): a ``fori_loop`` with a
    traced trip count over chunks of ``_PAIR_CHUNK`` slots, every candidate at once in a chunk,
    so the cost follows the mask's pair count, not the slot capacity (every pair of the image
    in the pipeline). Measured on the demo view (250 x 250, 53.6k of 124.5k slots used, 400 + 128
    candidates, with a reference), the former candidate-by-candidate ``lax.map`` over all slots
    and this back to back at load 4.7: 77 -> 37 ms CPU (chunks of 512-2048 slots within 3 ms of
    each other, 4096 slower). The summation order differs: the cost is flat at its minimum, so the
    ratio moved by 3.5e-4 (120.427 -> 120.469), the depth by at most 6.7e-6 (relative). Then each
    chunk's weighted sum as a matrix-vector product (and 2048-slot chunks): the whole alignment
    of a demo-size view (true depth as prior, 3 views, load ~1) 32 -> 18 ms, of which ~11 ms are
    outside this loop (chunks of 512 / 1024 / 4096 slots: 24 / 23 / 21 ms); fitted ratios within
    3e-3 relative (the summation order again)."""
    def body(i, acc):
        s0 = i * _PAIR_CHUNK
        d, p_, g, w = (jax.lax.dynamic_slice_in_dim(a, s0, _PAIR_CHUNK) for a in (dp, pp, gg, ww))
        e = -d[None] / (p_[None] + r[:, None]) - g[None]
        e2 = e**2
        # the weighted sum over the chunk's pairs as a matrix-vector product: XLA:CPU's row
        # reduction of this fusion ran ~2.3x slower than the fusion written out and a GEMV
        return acc + jnp.dot(cap * e2 / (e2 + cap), w, precision=jax.lax.Precision.HIGHEST)

    n_chunks = (count + _PAIR_CHUNK - 1) // _PAIR_CHUNK
    return jax.lax.fori_loop(0, n_chunks, body, jnp.zeros(r.shape, dp.dtype))


@functools.partial(jax.jit, static_argnames=("num_candidates", "max_ratio", "max_pairs", "use_reference", "max_misfit"))
def _align(p, normals, confidence, mask, K, standoff, reference_depth, reference_mask, *, num_candidates, max_ratio,
           max_pairs, use_reference, max_misfit):
    """:func:`align_with_normals` after the host checks: ``(depth, info)`` (info of arrays)."""
    H, W = mask.shape
    f32 = p.dtype
    g, valid = normals_to_log_depth_gradients(normals, K)
    valid = valid & mask
    # grazing pixels (steep log-depth gradients, large finite-difference error) count less
    rays = pixel_rays(K, H, W)
    cos = jnp.abs(jnp.sum(normals * rays, -1)) / jnp.linalg.norm(rays, axis=-1)
    lam = jnp.where(valid, jnp.clip(confidence, 0.0, 1.0) * cos**2, 0.0)
    # the pairs of both directions (horizontal then vertical, raster order), packed
    ok = jnp.concatenate([(valid[:, 1:] & valid[:, :-1]).ravel(), (valid[1:, :] & valid[:-1, :]).ravel()])
    dp = jnp.concatenate([(p[:, 1:] - p[:, :-1]).ravel(), (p[1:, :] - p[:-1, :]).ravel()])
    pp = jnp.concatenate([(0.5 * (p[:, 1:] + p[:, :-1])).ravel(), (0.5 * (p[1:, :] + p[:-1, :])).ravel()])
    gg = jnp.concatenate([(0.5 * (g[:, 1:, 0] + g[:, :-1, 0])).ravel(), (0.5 * (g[1:, :, 1] + g[:-1, :, 1])).ravel()])
    ww = jnp.concatenate([jnp.minimum(lam[:, 1:], lam[:, :-1]).ravel(), jnp.minimum(lam[1:, :], lam[:-1, :]).ravel()])
    count = jnp.sum(ok, dtype=jnp.int32)
    cap = ok.size if max_pairs is None else int(min(max_pairs, ok.size))
    slots = -(-cap // _PAIR_CHUNK) * _PAIR_CHUNK  # whole chunks; the slots beyond cap weigh 0
    idx = jnp.nonzero(ok, size=slots, fill_value=0)[0]
    n_used = jnp.minimum(count, cap)
    used = jnp.arange(slots) < n_used
    pmed = _masked_median(p, mask)
    pmin = jnp.min(jnp.where(mask, p, jnp.inf))
    terms = (jnp.where(used, dp[idx], 0.0), jnp.where(used, pp[idx], pmed), jnp.where(used, gg[idx], 0.0),
             jnp.where(used, ww[idx], 0.0))
    wsum = jnp.maximum(jnp.sum(terms[3]), 1e-12)
    # the misfit scale per pixel: max_misfit is per unit of normalised image coordinate
    misfit_scale = (max_misfit / jnp.sqrt(jnp.abs(K[0, 0] * K[1, 1]))) ** 2

    def cost(r):
        # grad log z = -grad p / (p + r) (midpoint value of p for the pair)
        return _pair_cost(r, *terms, n_used, misfit_scale) / wsum

    lo = -pmin + 1e-3 * jnp.abs(pmed)
    hi = max_ratio * jnp.abs(pmed)
    # log-spaced offsets above the pole at -pmin, then zooms around the best
    grid = lo + (hi - lo) * jnp.asarray(np.geomspace(1e-5, 1.0, num_candidates), f32)
    c = cost(grid)
    k = jnp.argmin(c)
    t = jnp.asarray(np.linspace(0.0, 1.0, _ZOOM_POINTS), f32)
    for _ in range(_ZOOMS):
        a0, a1 = grid[jnp.maximum(k - 1, 0)], grid[jnp.minimum(k + 1, grid.size - 1)]
        grid = a0 + (a1 - a0) * t
        c = cost(grid)
        k = jnp.argmin(c)
    r = grid[k]
    z_rel = jnp.where(mask, 1.0 / jnp.maximum(p + r, 1e-12), 0.0)
    centre = object_centre_traced(z_rel, K, normals, ridge=_RIDGE)
    dist = jnp.linalg.norm(centre)
    dist = jnp.where(jnp.isfinite(dist) & (dist > 0), dist, _masked_median(z_rel, mask))
    a = standoff / dist
    from_reference = jnp.asarray(False)
    if use_reference:
        rm = mask & reference_mask & (reference_depth > 0) & jnp.isfinite(reference_depth)
        from_reference = jnp.sum(rm) >= 10
        a_ref = _masked_median(jnp.where(rm, reference_depth / jnp.where(rm, z_rel, 1.0), 0.0), rm)
        a = jnp.where(from_reference, a_ref, a)
    depth = (a * z_rel).astype(jnp.float32)
    info = dict(ratio=r, scale=a, residual=jnp.sqrt(c[k]), from_reference=from_reference, num_pairs=jnp.minimum(count, cap),
                dropped_pairs=count - jnp.minimum(count, cap))
    return depth, info


def align_with_normals(prior_inv_depth, normals, confidence, mask, K, standoff: Optional[float] = None, *,
                       reference_depth=None, reference_mask=None,
                       num_candidates: int = 400, max_ratio: float = 50.0, max_pairs: Optional[int] = None,
                       max_misfit: float = 2.4):
    """Metric depth from a relative inverse-depth prior, photometric normals and the stand-off.

    Traceable: inside an outer ``jax.jit`` every array (and ``standoff``) may be traced; then only
    shapes are checked, ``info`` holds JAX scalars, and a view without valid data gives a
    meaningless (possibly non-finite) depth instead of an error. Whether a reference is given is
    static. One float32 program per (image size, ``max_pairs``, options). Measured on the demo
    view (250 x 250, ~54k pairs), old (host float64 NumPy around a compiled cost) and new back to
    back at load 10.5: 130 -> 57 ms (stand-off), 137 -> 66 ms (reference); the results differ by
    float32 rounding of the cost (ratio 6e-5, depth 1.3e-5 relative; depth ARD vs ground truth
    0.01431 both).

    Args:
        prior_inv_depth: ``(H, W)`` relative inverse depth (positive inside the mask).
        normals: ``(H, W, 3)`` camera-frame unit normals (facing the camera).
        confidence: ``(H, W)`` Λ in [0, 1].
        mask: ``(H, W)`` bool.
        K: ``(3, 3)`` intrinsics.
        standoff: distance (metres) from the camera to the object's centre (first view).
        reference_depth, reference_mask: instead of the stand-off, fix the scale by the median
            ratio to a reference depth (later views: the model rendered at the predicted pose);
            with fewer than 10 overlapping pixels the stand-off is used (``info["from_reference"]``
            says which). Traced, ``standoff`` must then be given (the fallback).
        num_candidates: grid size of the 1-D search over ``r`` (log-spaced, then refined).
        max_ratio: search ``r`` in ``(-min p, max_ratio * median p]``.
        max_pairs: static capacity of neighbouring valid pixel pairs in the fit (None: every
            pair of the image, ``2 H W - H - W`` slots; eagerly the default is the mask's pair
            count rounded up to a power of two, few distinct programs). Pairs beyond it (raster
            order, vertical pairs last) are left out of the fit and counted in
            ``info["dropped_pairs"]``; the cost grows with the capacity.
        max_misfit: robust scale of one pair's log-depth-gradient misfit ``e``, per unit of
            normalised image coordinate (``e`` per pixel times the focal length, so the same
            setting at every resolution): a pair costs ``c e^2 / (e^2 + c)`` (Geman-McClure),
            ``c = (max_misfit / f)^2``. It must stay well below the log-depth step of an
            occlusion edge: a pair across an edge fits better the more ``r`` compresses the
            depth range (the step shrinks as ``1 / (p + r)``), and with thousands of them a loose
            scale makes the fit flatten the whole view. Measured on 4 views of the Stanford bunny
            (f = 240 px) with its ground-truth inverse depth: the former hard cap at 0.1 per
            pixel (24 here) fitted ``r`` = 22-88 instead of 0 (ears 10 mm too near, scaled ARD
            7.5-8.9 %); 2.4 (0.01 per pixel at f = 240, about 1 mm of depth per pixel at 10 cm):
            ``r`` = 0.10-0.21 and ARD 0.11-0.16 % with the ground-truth normals, 0.02-0.55 % with
            the pipeline's. A hard cap at 0.01 per pixel did as well on the bunny but made the fit
            jumpy: a resumed run of the 64 px test capture (tests/pipeline/test_step.py) moved its
            poses by 3e-4 (this kernel at 0.01 per pixel: 9e-5; at 2.4 normalised, 0.039 per
            pixel there: within the test's 2e-5).

    Returns:
        ``(depth, info)``: ``(H, W)`` float32 metric depth (0 outside the mask) and a dict with
        ``ratio`` (``t / s``), ``scale`` (``a``), ``residual`` (weighted RMS log-gradient misfit),
        ``from_reference``, ``num_pairs`` and ``dropped_pairs`` -- Python numbers eagerly, JAX
        scalars when traced.

    Raises:
        ValueError: empty mask, non-finite or non-positive prior in the mask, bad ``standoff``
            (eagerly); bad shapes; traced with a reference but without ``standoff``.
    """
    traced = is_traced(prior_inv_depth, normals, confidence, mask, K, standoff, reference_depth, reference_mask)
    p = jnp.asarray(prior_inv_depth, jnp.float32)
    H, W = jnp.shape(mask)
    if p.shape != (H, W) or p.ndim != 2 or jnp.shape(normals) != (H, W, 3) or jnp.shape(confidence) != (H, W):
        raise ValueError(f"prior_inv_depth {p.shape}, normals {jnp.shape(normals)}, confidence {jnp.shape(confidence)} "
                         f"and mask {jnp.shape(mask)} must be (H, W), (H, W, 3), (H, W), (H, W)")
    use_reference = reference_depth is not None
    if use_reference and (jnp.shape(reference_depth) != (H, W) or jnp.shape(reference_mask) != (H, W)):
        raise ValueError(f"reference_depth {jnp.shape(reference_depth)} and reference_mask {jnp.shape(reference_mask)} "
                         f"must be (H, W) = {(H, W)}")
    if max_pairs is not None and not (isinstance(max_pairs, (int, np.integer)) and max_pairs >= 1):
        raise ValueError(f"max_pairs must be a static int >= 1 or None, got {max_pairs!r}")
    if traced:
        if jnp.shape(K) != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {jnp.shape(K)}")
        if standoff is None:
            raise ValueError("align_with_normals under a trace needs standoff (also the fallback of a reference)")
    else:
        K = check_intrinsics(K)
        m = np.asarray(mask, bool)
        if not m.any():
            raise ValueError("align_with_normals: the mask is empty")
        if not use_reference and not (standoff is not None and float(standoff) > 0):
            raise ValueError(f"standoff must be > 0 metres, got {standoff}")
        pm = np.asarray(p)[m]
        if not np.all(np.isfinite(pm)):
            raise ValueError("prior_inv_depth has NaN/inf inside the mask")
        if float(pm.min()) + max_ratio * abs(float(np.median(pm))) <= 0:
            raise ValueError("prior_inv_depth must have a positive median inside the mask")
        if max_pairs is None:
            # a power of two >= the mask's pairs (which bound the valid ones), at most every slot:
            # few distinct programs over a capture whose masks grow and shrink
            n = int((m[:, 1:] & m[:, :-1]).sum() + (m[1:, :] & m[:-1, :]).sum())
            max_pairs = min(max(_MIN_PAIRS, 1 << (n - 1).bit_length()), 2 * H * W - H - W)
    depth, info = _align(
        p, jnp.asarray(normals, jnp.float32), jnp.asarray(confidence, jnp.float32), jnp.asarray(mask, bool),
        jnp.asarray(K, jnp.float32), jnp.asarray(jnp.nan if standoff is None else standoff, jnp.float32),
        jnp.asarray(reference_depth, jnp.float32) if use_reference else None,
        jnp.asarray(reference_mask, bool) if use_reference else None,
        num_candidates=int(num_candidates), max_ratio=float(max_ratio), max_pairs=None if max_pairs is None else int(max_pairs),
        use_reference=use_reference, max_misfit=float(max_misfit))
    if traced:
        return depth, info
    if use_reference and not bool(info["from_reference"]) and standoff is None:
        raise ValueError("align_with_normals: the reference depth overlaps the mask in fewer than 10 pixels")
    info = {k: (bool(v) if k == "from_reference" else int(v) if k.endswith("pairs") else float(v)) for k, v in info.items()}
    return np.asarray(depth), info
