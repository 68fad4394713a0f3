"""Uncertainty-weighted depth refinement (the paper's Eq. 3) and its Eq. 2 / constant-confidence /
plain-integration baselines, all in log-depth ``zeta = log z`` (DESIGN.md).

Eq. 3 as solved here, for one view::

    min_zeta  1/2 sum_pairs  L_e^2 (zeta_q - zeta_p - gbar_e)^2  +  1/2 sum_p  rho_p^2 (zeta_p - zeta_pd,p)^2

* pairs ``e = (p, q)`` are horizontal (``q = p + (0, 1)``, the ``u`` derivative) and vertical
  (``q = p + (1, 0)``, the ``v`` derivative) neighbours **both inside the mask**; the forward
  difference ``zeta_q - zeta_p`` is compared with ``gbar_e = (g_p + g_q) / 2``, the mean of the two
  pixels' log-depth gradients from :func:`jmvps.geometry.normals_to_log_depth_gradients`
  (``d zeta/du = -n_x / (f_x n.r)``, ``d zeta/dv = -n_y / (f_y n.r)``), which is second-order
  accurate at the pair's midpoint;
* the pair confidence is ``L_e = min(L_p, L_q)`` (default; ``"mean"`` is an option): a pair is only
  as trustworthy as its worse normal, and an outlier normal cannot leak into its neighbour's term;
* ``rho_p = max(1 - L_p, floor)``: the paper's ``(1 - Lambda)`` with a floor (``RefineConfig``) so
  that the normal equations stay positive definite even where ``Lambda = 1`` or on an island of
  pixels without pairs;
* the effective confidence is the given one times a grazing ramp: 0 where
  ``|n.r| / |r| < min_cos``, rising smoothly to 1 at ``grazing_cos`` (DESIGN.md: never divide by
  ``n.r ~ 0``; lower the confidence instead). Non-unit normals are renormalised; zero, NaN or
  non-finite normals and NaN confidences get confidence 0 (their pixels fall back to the prior).

The problem is solved for the correction ``zeta - zeta_pd`` (see :mod:`._solvers`). Output depth is
``exp(zeta)`` inside the mask and 0 outside. An all-zero mask returns all zeros.

Convention: images ``(H, W)`` indexed ``[v, u]``; OpenCV pinhole ``K``; normals in the camera frame.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_image_shapes, check_positive_in_mask, is_traced
from ._problem import GridLeastSquares
from ._solvers import SolveInfo, SolverConfig, solve_grid_least_squares

__all__ = [
    "RefineConfig",
    "RefineResult",
    "effective_confidence",
    "refine_depth",
    "refine_depth_eq2",
    "refine_depth_constant_confidence",
    "integrate_normals",
    "pair_cuts",
]


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Settings of the log-depth refinement (Eq. 3 and its baselines).

    Attributes:
        confidence_floor: lower bound of the prior weight ``1 - Lambda`` (keeps the problem SPD).
        pair_confidence: ``"min"`` or ``"mean"`` of the two pixels' confidences for a pair term.
        min_cos: below this ``|n.r| / |r|`` a normal is unusable (confidence 0).
        grazing_cos: from ``min_cos`` to this value the confidence ramps (smoothstep) from 0 to 1.
        prior_scale: a global factor ``beta`` on the prior term's weight, ``beta (1 - Lambda)``
            (1 = the paper's Eq. 3 exactly). With a gradient term on pixel differences and a
            value term on the prior, the prior decides every wavelength longer than about
            ``2 pi Lambda / (beta (1 - Lambda))`` pixels, so with ``beta = 1`` and ``Lambda ~ 0.9``
            the prior's low-frequency error (the larger one for a monocular prior) survives;
            ``beta < 1`` lets accurate normals decide the shape and the prior its scale and the
            low-confidence regions.
        solver: the linear / L-BFGS solver settings.
        crop_to_mask: with concrete inputs, solve :func:`refine_depth` on the mask's bounding box
            (a square of side rounded up to 32 px, capped by the frame; each new box size
            compiles once, its position does not). Same minimiser.
        traced_checks: under ``jit`` a NaN / non-positive prior inside the mask raises a runtime
            error (``equinox.error_if``). That check is a host callback, and a program holding
            one is never written to JAX's persistent compilation cache; ``False`` leaves it out
            (the caller guarantees or sanitises the prior: ``jmvps.step`` refines only the mask
            pixels with a valid prior). Concrete inputs are always checked.
    """

    confidence_floor: float = 1e-2
    pair_confidence: Literal["min", "mean"] = "min"
    min_cos: float = 0.05
    grazing_cos: float = 0.25
    prior_scale: float = 1.0
    solver: SolverConfig = SolverConfig()
    crop_to_mask: bool = True
    traced_checks: bool = True

    def __post_init__(self):
        if not 0.0 < self.confidence_floor <= 1.0:
            raise ValueError(f"confidence_floor must be in (0, 1], got {self.confidence_floor}")
        if self.pair_confidence not in ("min", "mean"):
            raise ValueError(f"pair_confidence must be 'min' or 'mean', got {self.pair_confidence!r}")
        if not 0.0 < self.min_cos < self.grazing_cos <= 1.0:
            raise ValueError(f"need 0 < min_cos < grazing_cos <= 1, got {self.min_cos}, {self.grazing_cos}")
        if not self.prior_scale > 0:
            raise ValueError(f"prior_scale must be > 0, got {self.prior_scale}")


class RefineResult(NamedTuple):
    """Output of a refinement.

    Fields:
        depth: ``(H, W)`` refined z-depth, metres, 0 outside the mask.
        log_depth: ``(H, W)`` refined ``zeta = log z`` inside the mask, 0 outside.
        confidence: ``(H, W)`` the effective per-pixel confidence used (after the grazing ramp and
            the validity checks), 0 outside the mask.
        info: :class:`SolveInfo` of the solve.
    """

    depth: jnp.ndarray
    log_depth: jnp.ndarray
    confidence: jnp.ndarray
    info: SolveInfo


def _validate(depth_prior, normals, mask, K, extra=None):
    """Shape checks (trace time) and, for concrete inputs, the value check of the prior."""
    arrays = {"depth_prior": (depth_prior, ()), "normals": (normals, (3,)), "mask": (mask, ())}
    if extra is not None:
        arrays["confidence"] = (extra, ())
    check_image_shapes(arrays)
    if jnp.shape(K) != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {jnp.shape(K)}")
    if not is_traced(depth_prior, mask):
        check_positive_in_mask(depth_prior, mask, "depth_prior")


def _prepare(depth_prior, normals, mask, K, check: bool = True):
    depth_prior = jnp.asarray(depth_prior)
    if not jnp.issubdtype(depth_prior.dtype, jnp.floating):
        depth_prior = depth_prior.astype(jnp.float32)
    dtype = depth_prior.dtype
    mask = jnp.asarray(mask).astype(bool)
    if check:
        depth_prior = check_positive_in_mask(depth_prior, mask, "depth_prior")
    normals = jnp.asarray(normals, dtype)
    K = jnp.asarray(K, dtype)
    zeta_pd = jnp.log(jnp.where(mask, depth_prior, 1.0))
    return depth_prior, normals, mask, K, zeta_pd


def _smoothstep(t):
    t = jnp.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _normal_gradients(normals, mask, K, config: RefineConfig):
    """Unit normals' log-depth gradients and a [0, 1] usability weight (grazing ramp x validity).

    The same relation as :func:`jmvps.geometry.normals_to_log_depth_gradients` (and the same
    renormalisation as :func:`jmvps.geometry.safe_normalize`), written on the three ``(H, W)``
    channels instead of ``(H, W, 3)`` arrays: XLA:CPU runs reductions and stacks over a minor axis
    of size 3 element by element (measured on 250x250: ~3 ms against ~0.3 ms; this runs once per
    refinement, inside the fast path's budget).

    Returns:
        ``((gu, gv), usable, weight)``: ``(H, W)`` ``d zeta/du``, ``d zeta/dv`` (0 where not usable),
        the bool usability and the weight.
    """
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    finite = jnp.isfinite(nx) & jnp.isfinite(ny) & jnp.isfinite(nz)
    nx, ny, nz = (jnp.where(finite, c, 0.0) for c in (nx, ny, nz))
    sq = nx * nx + ny * ny + nz * nz
    ok = sq > 1e-24  # safe_normalize's threshold (eps = 1e-12)
    inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, sq, 1.0)), 0.0)
    nx, ny, nz = nx * inv, ny * inv, nz * inv
    H, W = mask.shape
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    ry = (jnp.arange(H, dtype=nx.dtype)[:, None] - cy) / fy
    rx = (jnp.arange(W, dtype=nx.dtype)[None, :] - cx - skew * ry) / fx
    rn = jnp.sqrt(rx * rx + ry * ry + 1.0)
    nr = nx * rx + ny * ry + nz
    cos = jnp.abs(nr) / rn
    valid = jnp.abs(nr) >= config.min_cos * rn
    nr_safe = jnp.where(valid, nr, -config.min_cos * rn)
    usable = mask & finite & (sq > 1e-12) & valid  # |n| > 1e-6
    gu = jnp.where(usable, -nx / (fx * nr_safe), 0.0)
    gv = jnp.where(usable, -ny / (fy * nr_safe), 0.0)
    ramp = _smoothstep((cos - config.min_cos) / (config.grazing_cos - config.min_cos))
    return (gu, gv), usable, jnp.where(usable, ramp, 0.0)


def effective_confidence(normals, confidence, mask, K, config: RefineConfig = RefineConfig()):
    """The confidence Eq. 3 actually uses: ``clip(Lambda, 0, 1)`` x grazing ramp x validity.

    Args:
        normals: ``(H, W, 3)`` camera-frame normals (renormalised here).
        confidence: ``(H, W)`` ``Lambda`` in [0, 1] (NaN -> 0).
        mask: ``(H, W)`` bool.
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(H, W)`` confidence in [0, 1], 0 outside the mask and at unusable normals.
    """
    mask = jnp.asarray(mask).astype(bool)
    normals = jnp.asarray(normals)
    _, _, weight = _normal_gradients(normals, mask, jnp.asarray(K, normals.dtype), config)
    lam = jnp.clip(jnp.nan_to_num(jnp.asarray(confidence, normals.dtype), nan=0.0), 0.0, 1.0)
    return lam * weight


def _pair(a, b, how):
    return jnp.minimum(a, b) if how == "min" else 0.5 * (a + b)


def _log_depth_problem(zeta_pd, g, lam_pair_src, rho, mask, how, cuts=None) -> GridLeastSquares:
    """Eq. 3's grid problem for the correction ``x = zeta - zeta_pd`` (see module docstring);
    ``cuts`` ``(H, W, 2)`` bool removes pairs (see :func:`refine_depth`)."""
    m_h = mask[:, 1:] & mask[:, :-1]
    m_v = mask[1:, :] & mask[:-1, :]
    if cuts is not None:
        m_h = m_h & ~cuts[:, :-1, 0]
        m_v = m_v & ~cuts[:-1, :, 1]
    w_h = jnp.where(m_h, _pair(lam_pair_src[:, 1:], lam_pair_src[:, :-1], how), 0.0)
    w_v = jnp.where(m_v, _pair(lam_pair_src[1:, :], lam_pair_src[:-1, :], how), 0.0)
    gu, gv = g
    gbar_h = 0.5 * (gu[:, 1:] + gu[:, :-1])
    gbar_v = 0.5 * (gv[1:, :] + gv[:-1, :])
    t_h = w_h * (gbar_h - (zeta_pd[:, 1:] - zeta_pd[:, :-1]))
    t_v = w_v * (gbar_v - (zeta_pd[1:, :] - zeta_pd[:-1, :]))
    rho = jnp.where(mask, rho, 1.0)
    return GridLeastSquares(w_h, -w_h, t_h, w_v, -w_v, t_v, rho, jnp.zeros_like(rho))


_BOX_STEP = 32  # crop sides are multiples of this (few distinct shapes, hence few compilations)


def _mask_box(mask, shape):
    """Crop ``(v0, u0, h, w)`` covering the mask (square, sides rounded up to ``_BOX_STEP``, capped
    by the frame), or None when that would not be smaller than the frame."""
    H, W = shape
    m = np.asarray(mask).astype(bool)
    if not m.any():
        return None
    vs, us = np.nonzero(m.any(axis=1))[0], np.nonzero(m.any(axis=0))[0]
    # square sides on a ladder of multiples of _BOX_STEP (each side capped by the frame): a
    # capture's views then share a handful of box sizes, i.e. of compilations
    side = -(-max(int(vs[-1]) - int(vs[0]) + 1, int(us[-1]) - int(us[0]) + 1) // _BOX_STEP) * _BOX_STEP
    h, w = min(H, side), min(W, side)
    if h * w >= H * W:
        return None
    return min(int(vs[0]), H - h), min(int(us[0]), W - w), h, w


def _on_mask_box(fn, arrays, **static):
    """Runs ``fn(depth_prior, normals, confidence, mask, K, **static)`` on the mask's bounding box.

    Pixels outside the mask are decoupled from the problem (no pair term, correction exactly 0),
    so solving on any crop that contains the mask gives the full-frame minimiser; only the
    iterates differ (within the solver tolerance). Used when the mask is concrete (the per-view
    call of the pipeline); under an outer jit/vmap/grad the mask is traced and the full frame is
    solved. The crop is padded back to the frame (0 outside the mask, as always).
    """
    depth_prior, normals, confidence, mask, K, cuts = arrays
    if not static["config"].crop_to_mask or is_traced(*[a for a in arrays if a is not None]):
        return fn(*arrays, **static)
    H, W = np.shape(mask)
    box = _mask_box(mask, (H, W))
    if box is None:
        return fn(*arrays, **static)
    v0, u0, h, w = box
    return _solve_on_box(*arrays, np.int32(v0), np.int32(u0), fn=fn, size=(h, w), static=tuple(sorted(static.items())))


@functools.partial(jax.jit, static_argnames=("fn", "size", "static"))
def _solve_on_box(depth_prior, normals, confidence, mask, K, cuts, v0, u0, *, fn, size, static):
    """Crop, solve and pad back in one compiled call (no per-array dispatches on the host). The
    box's offset ``(v0, u0)`` is traced, so one compilation serves every box of the same size."""
    H, W = mask.shape
    h, w = size

    def crop(a):
        if a is None:
            return None
        a = jnp.asarray(a)
        return jax.lax.dynamic_slice(a, (v0, u0) + (0,) * (a.ndim - 2), (h, w) + a.shape[2:])

    K = jnp.asarray(K)
    Kc = K.at[0, 2].add(-u0 * K[2, 2]).at[1, 2].add(-v0 * K[2, 2])
    out = fn(crop(depth_prior), crop(normals), crop(confidence), crop(mask), Kc, crop(cuts), **dict(static))
    pad = lambda a: jax.lax.dynamic_update_slice(jnp.zeros((H, W), a.dtype), a, (v0, u0))  # noqa: E731
    return out._replace(depth=pad(out.depth), log_depth=pad(out.log_depth), confidence=pad(out.confidence))


def _finish(zeta_pd, x, mask, lam, info) -> RefineResult:
    zeta = jnp.where(mask, zeta_pd + x, 0.0)
    depth = jnp.where(mask, jnp.exp(zeta), 0.0)
    return RefineResult(depth, zeta, jnp.where(mask, lam, 0.0), info)


def refine_depth(depth_prior, normals, confidence, mask, K, config: RefineConfig = RefineConfig(), *,
                 cuts=None) -> RefineResult:
    """Refines an aligned metric depth prior with normals and their confidence (paper Eq. 3).

    Pure, jittable (``config`` static), vmappable over views, and differentiable w.r.t.
    ``depth_prior``, ``normals``, ``confidence`` (implicit adjoint). See the module docstring for
    the exact discretisation. Called with concrete arrays (not under jit/vmap/grad), it solves on
    the mask's bounding box (a square, side rounded up to 32 pixels) and pads the result back to
    the frame:
    the same minimiser, ~1.5-2x faster for a typical object (:func:`_on_mask_box`).

    Args:
        depth_prior: ``(H, W)`` metric z-depth prior (already scale/shift aligned, see
            :func:`jmvps.depth.align_depth_prior`), metres, > 0 and finite inside the mask (else
            ``ValueError`` / a runtime error under jit).
        normals: ``(H, W, 3)`` camera-frame normals (``N_ps``).
        confidence: ``(H, W)`` ``Lambda_ps`` in [0, 1].
        mask: ``(H, W)`` bool object mask.
        K: ``(3, 3)`` intrinsics.
        config: :class:`RefineConfig`.
        cuts: optional ``(H, W, 2)`` bool: pairs left out of the normal term,
            ``cuts[v, u, 0]`` the pair ``(v, u)-(v, u+1)``, ``cuts[v, u, 1]`` the pair
            ``(v, u)-(v+1, u)`` -- occluding depth edges (:func:`pair_cuts` of
            :func:`jmvps.refine.shadow_edges`), across which integrating the normals would pull
            the far surface to the near one. A region cut off on every side keeps the prior's
            offset (the prior term alone places it). Not used by the pipeline: with the LED ring's
            cuts the Stanford bunny's 36-view reconstruction did not improve (F 0.142 -> 0.136
            with the depth network's prior, 0.139 either way with the true inverse depth as the
            prior; its depth errors come from normals integrated along thin parts, not from
            pairs across the cut edges). Known issue (measured, bunny view 30 of a 36-view run,
            true normals with confidence 1, the true depth as prior, the LED ring's cuts): the
            default multigrid-preconditioned CG reported success (relative residual 8e-6) with
            a cut-off region at 2.3e6 m, held only by the prior's floor weight
            (``prior_scale * confidence_floor``); ``SolverConfig(preconditioner="jacobi")`` (930
            CG steps instead of 108) and ``method="lbfgs"`` solved it (largest depth 0.12 m).
            Check the result, or use one of those, with cuts until the multigrid handles them.
            (``evaluate/eval_refine_oracle.py`` measures what cuts would give: with the true
            occluding edges the bunny's per-view error falls from 3.8-11 mm to 0.2-0.9 mm RMS
            when the prior is right.)

    Returns:
        :class:`RefineResult` (depth 0 outside the mask).
    """
    _validate(depth_prior, normals, mask, K, confidence)
    if cuts is not None and jnp.shape(cuts) != jnp.shape(mask) + (2,):
        raise ValueError(f"cuts must have shape (H, W, 2) = {jnp.shape(mask) + (2,)}, got {jnp.shape(cuts)}")
    cuts = None if cuts is None else jnp.asarray(cuts, bool)
    return _on_mask_box(_refine_depth, (depth_prior, normals, confidence, mask, K, cuts), config=config)


def pair_cuts(cut_h, cut_v):
    """``(H, W, 2)`` bool of :func:`refine_depth`'s ``cuts`` from the horizontal ``(H, W - 1)``
    and vertical ``(H - 1, W)`` pair arrays of :func:`jmvps.refine.shadow_edges`."""
    cut_h, cut_v = jnp.asarray(cut_h, bool), jnp.asarray(cut_v, bool)
    H, W = cut_h.shape[0], cut_v.shape[1]
    if cut_h.shape != (H, W - 1) or cut_v.shape != (H - 1, W):
        raise ValueError(f"cut_h {cut_h.shape} and cut_v {cut_v.shape} must be (H, W - 1) and (H - 1, W)")
    return jnp.stack([jnp.pad(cut_h, ((0, 0), (0, 1))), jnp.pad(cut_v, ((0, 1), (0, 0)))], axis=-1)


@functools.partial(jax.jit, static_argnames="config")
def _refine_depth(depth_prior, normals, confidence, mask, K, cuts, config):
    depth_prior, normals, mask, K, zeta_pd = _prepare(depth_prior, normals, mask, K, config.traced_checks)
    g, _, weight = _normal_gradients(normals, mask, K, config)
    lam = jnp.clip(jnp.nan_to_num(jnp.asarray(confidence, zeta_pd.dtype), nan=0.0), 0.0, 1.0) * weight
    rho = config.prior_scale * jnp.maximum(1.0 - lam, config.confidence_floor)
    p = _log_depth_problem(zeta_pd, g, lam, rho, mask, config.pair_confidence, cuts)
    x, info = solve_grid_least_squares(p, config.solver)
    return _finish(zeta_pd, x, mask, lam, info)


def refine_depth_eq2(depth_prior, normals, confidence, mask, K, config: RefineConfig = RefineConfig()) -> RefineResult:
    """The paper's Eq. 2 in the same log-depth form: unit weight on every usable normal pair and
    unit weight on the prior (no confidence). Normals below ``min_cos`` are still dropped.

    Same signature as :func:`refine_depth` so the ablation variants are interchangeable;
    ``confidence`` is only shape-checked, Eq. 2 does not use it.
    """
    _validate(depth_prior, normals, mask, K, confidence)
    return _refine_depth_eq2(depth_prior, normals, mask, K, config)


@functools.partial(jax.jit, static_argnames="config")
def _refine_depth_eq2(depth_prior, normals, mask, K, config):
    depth_prior, normals, mask, K, zeta_pd = _prepare(depth_prior, normals, mask, K, config.traced_checks)
    g, usable, _ = _normal_gradients(normals, mask, K, config)
    w = usable.astype(zeta_pd.dtype)
    p = _log_depth_problem(zeta_pd, g, w, jnp.ones_like(zeta_pd), mask, "min")
    x, info = solve_grid_least_squares(p, config.solver)
    return _finish(zeta_pd, x, mask, w, info)


def refine_depth_constant_confidence(depth_prior, normals, confidence, mask, K, config: RefineConfig = RefineConfig(),
                                     *, value=None) -> RefineResult:
    """Eq. 3 with one confidence for every usable normal (the grazing ramp still applies, as it
    does in :func:`refine_depth`).

    Same signature as :func:`refine_depth`. The constant is ``value`` (in [0, 1]) when given, else
    the mean of ``clip(confidence, 0, 1)`` over the mask (NaN counted as 0): the same overall
    trust in the normals as Eq. 3, without its per-pixel distribution.
    """
    _validate(depth_prior, normals, mask, K, confidence)
    if value is None:
        m = jnp.asarray(mask).astype(bool)
        lam = jnp.clip(jnp.nan_to_num(jnp.asarray(confidence, jnp.float32), nan=0.0), 0.0, 1.0)
        value = jnp.sum(jnp.where(m, lam, 0.0)) / jnp.maximum(jnp.sum(m), 1)
    return _refine_depth_constant(depth_prior, normals, mask, K, value, config)


@functools.partial(jax.jit, static_argnames="config")
def _refine_depth_constant(depth_prior, normals, mask, K, value, config):
    depth_prior, normals, mask, K, zeta_pd = _prepare(depth_prior, normals, mask, K, config.traced_checks)
    g, _, weight = _normal_gradients(normals, mask, K, config)
    lam = jnp.clip(jnp.asarray(value, zeta_pd.dtype), 0.0, 1.0) * weight
    rho = config.prior_scale * jnp.maximum(1.0 - lam, config.confidence_floor)
    p = _log_depth_problem(zeta_pd, g, lam, rho, mask, config.pair_confidence)
    x, info = solve_grid_least_squares(p, config.solver)
    return _finish(zeta_pd, x, mask, lam, info)


def integrate_normals(depth_prior, normals, mask, K, prior_weight: float = 1e-2,
                      config: RefineConfig = RefineConfig()) -> RefineResult:
    """Plain normal integration: unit weight on every usable normal pair and a tiny prior weight
    ``prior_weight`` (the limit ``Lambda -> 1`` of Eq. 3) that only fixes the unknown scale
    (the mean log-depth) of each connected region."""
    if not prior_weight > 0:
        raise ValueError(f"prior_weight must be > 0, got {prior_weight}")
    _validate(depth_prior, normals, mask, K)
    return _integrate_normals(depth_prior, normals, mask, K, prior_weight, config)


@functools.partial(jax.jit, static_argnames=("prior_weight", "config"))
def _integrate_normals(depth_prior, normals, mask, K, prior_weight, config):
    depth_prior, normals, mask, K, zeta_pd = _prepare(depth_prior, normals, mask, K, config.traced_checks)
    g, usable, _ = _normal_gradients(normals, mask, K, config)
    w = usable.astype(zeta_pd.dtype)
    p = _log_depth_problem(zeta_pd, g, w, jnp.full_like(zeta_pd, prior_weight), mask, "min")
    x, info = solve_grid_least_squares(p, config.solver)
    return _finish(zeta_pd, x, mask, w, info)
