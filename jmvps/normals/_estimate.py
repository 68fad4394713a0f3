"""One interface for the three normal estimators: ``estimate_normals``.

Pipeline per view (paper Sec. 3.2 (i); DESIGN.md "MC dropout"):

1. per-pixel light directions and gains from the light model (:func:`pixel_lights`), and the
   per-pixel view frame (:func:`view_rotations`, camera rays from ``K`` when known);
2. observations ``m_k = I_k / e_k(x)`` of the mask's pixels, non-finite ones flagged invalid;
3. the estimator on chunks of ``chunk_size`` pixels: steps 1-4 are one ``jax.jit`` program
   whose shapes depend only on the image size and the light count, not on the mask (the mask's
   pixels are packed into ``ceil(H W / chunk_size)`` fixed-size chunk slots by a fixed-size
   ``jnp.nonzero``; a ``fori_loop`` with a traced trip count runs only the occupied chunks), so
   memory stays bounded and a new mask each view does not recompile: one compilation per
   (image size, light count, light-model type, method, ``num_samples`` and the other options):

   * ``"least_squares"`` -- robust Woodham (``_least_squares``);
   * ``"cnnps"`` -- CNN-PS on observation maps, ``num_samples`` MC-dropout passes times
     ``rotations`` test-time rotations about the view axis (Ikehata 2018 Sec. 3.2);
   * ``"sparse"`` -- the sparse-light set network (``_sparse``), ``num_samples`` heads, gated
     by least squares (``ls_gate``): where the Lambertian fit is excellent (``Lambda_LS >=
     ls_gate`` with at least four lit observations) its normal is kept, since on such pixels
     least squares is the more precise of the two (measured: ``evaluate/eval_normals.py``);
     elsewhere (highlights, metals, shadows, three lights) the network's MC mean;

4. normals rotated back to the camera frame, scattered into ``(H, W, 3)``;
5. by default an edge-preserving bilateral smoothing inside the mask (``_smooth``, 1 px): the
   per-pixel estimators' errors are nearly independent between pixels, the surface is not.

A sparse net with ``context`` (``SparsePSNet.context``; an option, the shipped weights have none) also reads each pixel's
brightness relative to the view: ``max_k m_k`` over its lower ``net.module.level_percentile``-th
percentile (default 95) among the mask's pixels (``masked_lower_quantile``), taken in the least-squares pass (gated) or in a cheap first
pass over the chunks (ungated), so the program's shapes still do not depend on the mask.

Confidence of the networks: ``Lambda = exp(-mean_s angle(n_s, n_mean) / sigma0)`` (``sigma0``
from the model's metadata, calibrated on held-out data), set to 0 where fewer than three lit
observations exist (the least-squares validity test); for the gated sparse estimator, pixels kept
by least squares get ``Lambda_LS`` and the others ``exp(-spread / sigma0) * Lambda_LS``. Confidence of least squares: residual and
conditioning (``_least_squares``).
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import backproject, pixel_rays, safe_normalize
from ._dropout import DropoutContext, mc_summary, seed_from_key
from ._least_squares import LeastSquaresConfig, least_squares_pixels
from ._lights import (DistantLights, Lights, NearLights, _fill_depth, _lights_at, _rotations_from_rays, check_lights,
                      pixel_lights, view_rotations)
from ._obsmap import observation_maps, rotate_about_view_axis
from ._smooth import DEFAULT_SMOOTHING, NormalSmoothing, smooth_normals
from ._sparse import LEVEL_PERCENTILE, brightness_level, sparse_features
from ._weights import Pretrained, _module, load_pretrained

__all__ = [
    "METHODS",
    "DEFAULT_METHOD",
    "DEFAULT_LS_GATE",
    "estimate_normals",
    "estimate_normals_pixels",
    "prepare_pixels",
    "masked_lower_quantile",
]

METHODS = ("least_squares", "cnnps", "sparse")
DEFAULT_METHOD = "sparse"
DEFAULT_LS_GATE = 0.7
_NET_NAME = {"cnnps": "cnnps", "sparse": "sparsenet"}
_MIN_FACING = 1e-3


@functools.lru_cache(maxsize=4)
def _cached_pretrained(name: str) -> Pretrained:
    return load_pretrained(name)


def _is_traced(*trees) -> bool:
    """Whether any leaf of the arguments is a JAX tracer (inside an outer jit/vmap/grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def _check_inputs(images, mask, lights, K):
    """Validates ``(L, H, W)`` images, the mask and the light model; ``(L, H, W, mask, K)`` with
    ``K`` taken from near-field lights when not given. Traced inputs: shapes only (the mask stays
    a JAX array; light values are not checked, see :func:`check_lights`)."""
    if images.ndim != 3:
        raise ValueError(f"images must have shape (L, H, W), got {images.shape}")
    L, H, W = images.shape
    mask = jnp.asarray(mask) if _is_traced(mask) else np.asarray(mask)
    if mask.shape != (H, W):
        raise ValueError(f"mask must have shape ({H}, {W}) like the images, got {mask.shape}")
    check_lights(lights, L, (H, W))
    if K is None and isinstance(lights, NearLights):
        K = lights.K
    return L, H, W, mask, K


def masked_lower_quantile(x, ok, percent: int):
    """Lower ``percent``-th percentile of the ``n`` entries ``x[ok]``: the
    ``((n - 1) percent) // 100``-th smallest, as ``_sparse.lower_quantile_np`` (1 when nothing
    is ``ok``), with static shapes (a sort of the whole array); ``x``, ``ok``: ``(N,)``."""
    n = jnp.sum(ok, dtype=jnp.int32)
    srt = jnp.sort(jnp.where(ok, x, jnp.inf))
    k = (jnp.maximum(n - 1, 0) * int(percent)) // 100
    return jnp.where(n > 0, srt[k], 1.0)


def _obs_max(obs, valid):
    """``(P,)`` maximum valid observation (0 where none)."""
    return jnp.max(jnp.where(valid, obs, 0.0), axis=-1)


def _face_viewer(n):
    """Clamps view-frame normals to ``n_z >= _MIN_FACING`` (visible side), renormalised."""
    nz = jnp.maximum(n[..., 2], _MIN_FACING)
    return safe_normalize(jnp.concatenate([n[..., :2], nz[..., None]], -1))


def _keeps_least_squares(obs, valid, c_ls, ls_gate, ls_config):
    """Pixels where the gated sparse estimator keeps least squares: ``Lambda_LS >= ls_gate`` and
    more lit observations than unknowns (with exactly three the residual is 0 and tells nothing)."""
    o = jnp.where(valid, obs, 0.0)
    lit = valid & (o > ls_config.shadow_ratio * jnp.max(o, axis=-1, keepdims=True)) & (o > 0)
    return (c_ls >= ls_gate) & (jnp.sum(lit, axis=-1) > ls_config.min_lights)


def _sparse_pixels(net: Pretrained, obs, dirs, valid, pixel_ids, seed, *, num_samples, rate, shared, rotations, ls_config, level=None):
    n0, albedo, c_ls = least_squares_pixels(obs, dirs, valid, ls_config)
    pid = None if shared else pixel_ids
    M = type(net.module)
    parts = []
    for r in range(min(rotations, num_samples)):
        # rotation r about the view axis for the MC samples s = r, r + K, ...: one trunk per
        # rotation, the samples' heads on it, the normals rotated back (least squares commutes
        # with the rotation, so n0 is rotated rather than refitted)
        theta = 2.0 * np.pi * r / rotations
        d_r, n0_r = (dirs, n0) if r == 0 else (rotate_about_view_axis(dirs, theta), rotate_about_view_axis(n0, theta))
        z = net.module.apply(net.params, sparse_features(obs, d_r, valid, n0_r, albedo), valid, n0_r, level, method=M.trunk)

        def one(s, z=z, n0_r=n0_r):
            return net.module.apply(net.params, z, n0_r, DropoutContext(seed, s, pid, rate), method=M.head)

        n = jax.vmap(one)(jnp.arange(r, num_samples, rotations, dtype=jnp.int32))
        parts.append(n if r == 0 else rotate_about_view_axis(n, -theta))
    samples = jnp.concatenate(parts, 0)
    return samples, c_ls > 0, n0, c_ls


def _cnnps_pixels(net: Pretrained, obs, dirs, valid, pixel_ids, seed, *, num_samples, rate, shared, rotations, ls_config):
    _, _, c_ls = least_squares_pixels(obs, dirs, valid, ls_config)
    pid = None if shared else pixel_ids
    thetas = 2.0 * jnp.pi * jnp.arange(rotations, dtype=jnp.float32) / rotations

    def one(i):
        s, r = i // rotations, i % rotations
        maps = observation_maps(obs, rotate_about_view_axis(dirs, thetas[r]), valid)
        drop = DropoutContext(seed, s * rotations + r, pid, rate)
        n = net.module.apply(net.params, maps, drop)
        return rotate_about_view_axis(n, -thetas[r])

    samples = jax.lax.map(one, jnp.arange(num_samples * rotations, dtype=jnp.int32))
    return samples, c_ls > 0, None, c_ls


def estimate_normals_pixels(
    obs,
    dirs,
    valid,
    pixel_ids,
    seed,
    *,
    method: str = DEFAULT_METHOD,
    net: Optional[Pretrained] = None,
    num_samples: int = 10,
    dropout_rate: Optional[float] = None,
    shared_masks: bool = True,
    rotations: Optional[int] = None,
    sigma0: Optional[float] = None,
    ls_config: LeastSquaresConfig = LeastSquaresConfig(),
    ls_gate: Optional[float] = DEFAULT_LS_GATE,
    level=None,
):
    """Per-pixel core of :func:`estimate_normals` (pure; jit it with the keyword args static).

    Args:
        obs: ``(P, L)`` observations over gains; dirs: ``(P, L, 3)`` view-frame light directions;
        valid: ``(P, L)`` bool; pixel_ids: ``(P,)`` int32 global pixel ids (dropout hash);
        seed: ``(2,)`` uint32 dropout seed. Keyword arguments as in :func:`estimate_normals`.
        level: ``(P,)`` relative brightness (``_sparse.brightness_level``) for a sparse net with
            ``context``; None = 1 (ignored by the other estimators).

    Returns:
        ``(normals (P, 3) view frame, confidence (P,), spread (P,) radians)``; ``spread`` is the
        MC mean angular deviation (0 for least squares; for CNN-PS with ``rotations > 1`` it
        includes the disagreement between the rotated passes).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "least_squares":
        n, _, conf = least_squares_pixels(obs, dirs, valid, ls_config)
        return _face_viewer(n), conf, jnp.zeros_like(conf)
    if net is None:
        raise ValueError(f"method {method!r} needs a network (net=load_pretrained(...))")
    rate = float(net.meta["dropout_rate"] if dropout_rate is None else dropout_rate)
    sigma0 = float(net.meta["sigma0"] if sigma0 is None else sigma0)
    if rotations is None:
        rotations = int(net.meta.get("rotations", 1)) if method == "sparse" else 1
    kw = dict(num_samples=num_samples, rate=rate, shared=shared_masks, ls_config=ls_config)
    if method == "sparse":
        samples, ok, n_ls, c_ls = _sparse_pixels(net, obs, dirs, valid, pixel_ids, seed, rotations=rotations, level=level, **kw)
    else:
        samples, ok, n_ls, c_ls = _cnnps_pixels(net, obs, dirs, valid, pixel_ids, seed, rotations=rotations, **kw)
    n, conf, spread = mc_summary(samples, sigma0)
    if method == "sparse" and ls_gate is not None:
        # Lambertian-consistent, well-conditioned pixels keep the least-squares normal (the net is
        # less precise there); elsewhere the net's MC mean, its confidence discounted by the LS one.
        use_ls = _keeps_least_squares(obs, valid, c_ls, ls_gate, ls_config)
        n = jnp.where(use_ls[:, None], n_ls, n)
        conf = jnp.where(use_ls, c_ls, conf * c_ls)
    n = _face_viewer(n)
    ok = ok & jnp.all(jnp.isfinite(n), -1) & jnp.isfinite(conf)
    n = jnp.where(ok[:, None], n, jnp.array([0.0, 0.0, 1.0]))
    conf = jnp.where(ok, conf, 0.0)
    return n, conf, jnp.where(ok, spread, 0.0)


def _rotate_lights(R, d):
    """``(P, L, 3)`` light directions ``R_p d_pk`` for ``(P, 3, 3)`` rotations and ``(P, L, 3)``
    directions, written out: XLA's CPU batched dot of 3 x 3 by 3 x L blocks (``einsum("pij,pkj->pki")``)
    took 0.37 ms per chunk of 2048 pixels, this 0.044 ms (load 6.5; equal to 1e-6)."""
    return R[:, None, :, 0] * d[:, :, 0:1] + R[:, None, :, 1] * d[:, :, 1:2] + R[:, None, :, 2] * d[:, :, 2:3]


def _net_static(method, net):
    """Hashable (name, arch, scalar meta) of ``net`` for the jit cache key; None for least squares."""
    if method == "least_squares":
        return None
    meta = tuple(sorted((k, v) for k, v in net.meta.items() if isinstance(v, (int, float, str))))
    arch = tuple(sorted(dict(net.meta.get("arch") or {}).items()))
    return (net.name, arch, meta)


def _over_chunks(fn, count, capacity, chunk, out_spec):
    """Runs ``fn(start) -> tuple of (chunk, ...) arrays`` on the chunks ``[start, start + chunk)``
    that hold the first ``count`` of ``capacity`` slots (a ``fori_loop`` with a traced trip count:
    the program has static shapes, yet only ``ceil(count / chunk)`` chunks are computed); returns
    the ``(capacity, ...)`` outputs, zero in the chunks not run. ``out_spec``: ``(trailing shape,
    dtype)`` per output."""
    outs = tuple(jnp.zeros((capacity,) + tuple(shape), dtype) for shape, dtype in out_spec)

    def body(i, outs):
        start = i * chunk
        res = fn(start)
        return tuple(jax.lax.dynamic_update_slice_in_dim(o, r.astype(o.dtype), start, 0) for o, r in zip(outs, res))

    return jax.lax.fori_loop(0, (count + chunk - 1) // chunk, body, outs)


@functools.partial(jax.jit, static_argnames=("chunk_size", "max_pixels", "options"))
def _estimate_view(net_params, images, mask, lights, K, seed, *, chunk_size, max_pixels, options):
    """The whole of :func:`estimate_normals` after the host-side checks, as one program.

    Shapes depend only on ``(L, H, W)``, ``max_pixels`` (and the light model's type), never on the
    mask: the first ``min(P, max_pixels)`` mask pixels (raster order) are packed into
    ``ceil(max_pixels / chunk_size)`` fixed chunks by a fixed-size ``jnp.nonzero`` (a cumsum) and
    only the occupied chunks run (:func:`_over_chunks`, a traced trip count), so a new mask each
    view does not recompile. The gated sparse estimator packs the pixels least squares does not
    keep a second time and runs the network on those chunks only. The light vectors, gains and
    view rotations are computed per chunk for its pixels only (not for the whole frame, then
    gathered), and the per-pixel 3 x 3 rotations are written out rather than batched dots:
    measured on the demo view (250 x 250, 41 % mask, 8 LEDs, 10 samples), old and new back to
    back at load 7.4-8.5, sparse 59-69 -> 40 ms CPU, least squares 44-45 -> 23 ms; normals equal
    to 3e-6, confidences to 1.2e-5. Returns the maps and the number of mask pixels left out
    (beyond ``max_pixels``).
    """
    opts = dict(options)
    net_static = opts.pop("net_static")
    ls_gate = opts.pop("ls_gate")
    method = opts["method"]
    net = None
    if net_static is not None:
        name, arch, meta = net_static
        net = Pretrained(name, _module(name, dict(arch)), net_params, dict(meta))
    L, H, W = images.shape
    N = H * W
    capacity = N if max_pixels is None else int(min(max_pixels, N))
    chunk = int(min(chunk_size, capacity))
    cap = -(-capacity // chunk) * chunk
    flat = mask.reshape(-1)
    total = jnp.sum(flat, dtype=jnp.int32)
    count = jnp.minimum(total, capacity)
    idx = jnp.nonzero(flat, size=cap, fill_value=N)[0].astype(jnp.int32)  # mask pixels first, then N
    idx = jnp.where(jnp.arange(cap) < capacity, idx, N)  # slots beyond the capacity: padding
    # per chunk from the pixels' surface points and rays (pixel_lights and view_rotations of the
    # gathered pixels only: the same numbers, ~40 % of the frame on the demo views)
    if isinstance(lights, NearLights):
        X = backproject(_fill_depth(lights.depth), lights.K).reshape(N, 3)
    rays = None if K is None else pixel_rays(K, H, W).reshape(N, 3)
    raw = images.reshape(L, N).T

    def gather(ids):
        # as prepare_pixels, for a chunk of global pixel ids (N = padding slot)
        inside = ids < N
        safe = jnp.minimum(ids, N - 1)
        d_c, g = _lights_at(lights, X[safe] if isinstance(lights, NearLights) else jnp.zeros((ids.shape[0], 3), jnp.float32))
        if rays is None:
            Rc = jnp.broadcast_to(jnp.diag(jnp.array([1.0, -1.0, -1.0], jnp.float32)), (ids.shape[0], 3, 3))
        else:
            Rc = _rotations_from_rays(rays[safe])
        r = raw[safe]
        valid = inside[:, None] & jnp.isfinite(r) & jnp.isfinite(g) & (g > 0)
        obs = jnp.where(valid, r / jnp.where(valid, g, 1.0), 0.0)
        return obs, _rotate_lights(Rc, d_c), valid, Rc, jnp.where(inside, ids, 0)

    def to_camera(Rc, n):
        # R^T n, written out (as _rotate_lights)
        return Rc[:, 0, :] * n[:, 0:1] + Rc[:, 1, :] * n[:, 1:2] + Rc[:, 2, :] * n[:, 2:3]

    spec = (((3,), jnp.float32), ((), jnp.float32), ((), jnp.float32))
    gated = method == "sparse" and ls_gate is not None
    context = method == "sparse" and bool(getattr(net.module, "context", False))
    occupied = jnp.arange(cap) < count

    percentile = int(getattr(net.module, "level_percentile", LEVEL_PERCENTILE)) if context else LEVEL_PERCENTILE

    def view_reference(omax):
        # the view's (lower) level_percentile-th pixel maximum, the context net's brightness reference
        return masked_lower_quantile(omax, occupied & (omax > 0), percentile)

    if not gated:
        ref = jnp.float32(1.0)
        if context:
            def run_max(start):
                obs, _, valid, _, _ = gather(jax.lax.dynamic_slice_in_dim(idx, start, chunk))
                return (_obs_max(obs, valid),)

            ref = view_reference(_over_chunks(run_max, count, cap, chunk, (((), jnp.float32),))[0])

        def run(start):
            obs, dirs, valid, Rc, pid = gather(jax.lax.dynamic_slice_in_dim(idx, start, chunk))
            lev = brightness_level(_obs_max(obs, valid), ref) if context else None
            n, c, s = estimate_normals_pixels(obs, dirs, valid, pid, seed, net=net, ls_gate=None, level=lev, **opts)
            return to_camera(Rc, n), c, s

        n, c, s = _over_chunks(run, count, cap, chunk, spec)
    else:
        ls_opts = dict(opts, method="least_squares")
        ls_config = opts["ls_config"]

        def run_ls(start):
            obs, dirs, valid, Rc, pid = gather(jax.lax.dynamic_slice_in_dim(idx, start, chunk))
            n, c, s = estimate_normals_pixels(obs, dirs, valid, pid, seed, net=None, ls_gate=None, **ls_opts)
            keep = _keeps_least_squares(obs, valid, c, ls_gate, ls_config)
            return to_camera(Rc, n), c, s, keep, _obs_max(obs, valid)

        n, c, s, keep, omax = _over_chunks(run_ls, count, cap, chunk, spec + (((), jnp.bool_), ((), jnp.float32)))
        ref = view_reference(omax) if context else jnp.float32(1.0)
        # the network only where least squares is not kept: those slots packed again
        need = (jnp.arange(cap) < count) & ~keep
        n_need = jnp.sum(need, dtype=jnp.int32)
        pos = jnp.nonzero(need, size=cap, fill_value=cap)[0].astype(jnp.int32)
        idx_ext = jnp.concatenate([idx, jnp.full((1,), N, jnp.int32)])
        c_ext = jnp.concatenate([c, jnp.zeros((1,), c.dtype)])

        def run_net(start):
            p = jax.lax.dynamic_slice_in_dim(pos, start, chunk)
            obs, dirs, valid, Rc, pid = gather(idx_ext[p])
            lev = brightness_level(_obs_max(obs, valid), ref) if context else None
            n_n, c_n, s_n = estimate_normals_pixels(obs, dirs, valid, pid, seed, net=net, ls_gate=None, level=lev, **opts)
            return to_camera(Rc, n_n), c_n * c_ext[p], s_n

        n2, c2, s2 = _over_chunks(run_net, n_need, cap, chunk, spec)
        n = n.at[pos].set(n2, mode="drop")  # padding (pos = cap) is dropped
        c = c.at[pos].set(c2, mode="drop")
        s = s.at[pos].set(s2, mode="drop")
    c = jnp.clip(jnp.nan_to_num(c, nan=0.0), 0.0, 1.0)
    normals = jnp.zeros((N, 3), jnp.float32).at[idx].set(n, mode="drop")  # padding (idx = N) is dropped
    conf = jnp.zeros((N,), jnp.float32).at[idx].set(c, mode="drop")
    spread = jnp.zeros((N,), jnp.float32).at[idx].set(s, mode="drop")
    return normals.reshape(H, W, 3), conf.reshape(H, W), spread.reshape(H, W), total - count


def _canonical_lights(lights: Lights) -> Lights:
    """The light model with float32 array leaves, so that the jit cache key does not depend on
    whether a field came as a Python float, a numpy or a JAX array."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    if isinstance(lights, DistantLights):
        return DistantLights(f32(lights.directions), f32(lights.intensities))
    return NearLights(f32(lights.positions), f32(lights.intensities), f32(lights.mu), f32(lights.depth), f32(lights.K),
                      f32(lights.reference_distance))


def prepare_pixels(images, lights: Lights, mask, K=None):
    """Validates inputs and gathers the mask's pixels (host side).

    Args: as :func:`estimate_normals`.

    Returns:
        ``(idx, obs, dirs_view, valid, R)``: ``(P,)`` flat pixel indices, ``(P, L)`` observations
        over gains, ``(P, L, 3)`` view-frame light directions, ``(P, L)`` validity and
        ``(P, 3, 3)`` rotations ``R_view_cam``.

    Raises:
        ValueError: wrong shapes, light count != image count.
    """
    images = np.asarray(images, dtype=np.float32)
    L, H, W, mask, K = _check_inputs(images, mask, lights, K)
    idx = np.flatnonzero(mask.astype(bool).reshape(-1))
    d_cam, gains = pixel_lights(lights, (H, W))
    R = view_rotations((H, W), None if K is None else jnp.asarray(K, jnp.float32))
    d_cam = jnp.reshape(d_cam, (H * W, L, 3))[idx]
    gains = jnp.reshape(gains, (H * W, L))[idx]
    R = jnp.reshape(R, (H * W, 3, 3))[idx]
    raw = jnp.asarray(images.reshape(L, H * W)[:, idx].T)
    valid = jnp.isfinite(raw) & jnp.isfinite(gains) & (gains > 0)
    obs = jnp.where(valid, raw / jnp.where(valid, gains, 1.0), 0.0)
    dirs = _rotate_lights(R, d_cam)
    return idx, obs, dirs, valid, R


def estimate_normals(
    images,
    lights: Lights,
    mask,
    *,
    key,
    method: str = DEFAULT_METHOD,
    K=None,
    num_samples: int = 10,
    dropout_rate: Optional[float] = None,
    shared_masks: bool = True,
    rotations: Optional[int] = None,
    sigma0: Optional[float] = None,
    chunk_size: int = 2048,
    net: Optional[Pretrained] = None,
    ls_config: LeastSquaresConfig = LeastSquaresConfig(),
    ls_gate: Optional[float] = DEFAULT_LS_GATE,
    return_spread: bool = False,
    max_pixels: Optional[int] = None,
    return_dropped: bool = False,
    smoothing: Optional[NormalSmoothing] = DEFAULT_SMOOTHING,
):
    """Surface normals and per-pixel confidence from one view's photometric-stereo images.

    Traceable: every argument but the options may be traced by an outer ``jax.jit`` / ``vmap``
    (images, lights, mask, key, K, ``net.params``); then the outputs are JAX arrays, only shapes are
    checked (light values are not) and the program inlines into the caller's. Eagerly the outputs
    are NumPy arrays. One program per ``(L, H, W, max_pixels, ...)``, none per mask.

    Args:
        images: ``(L, H, W)`` linear radiance, one image per light.
        lights: :class:`DistantLights` (``L`` directions + intensities) or :class:`NearLights`
            (LED positions, intensities, ``mu``, a depth estimate and ``K``).
        mask: ``(H, W)`` bool object mask.
        key: JAX PRNG key for the MC-dropout masks.
        method: ``"sparse"`` (default), ``"cnnps"`` or ``"least_squares"``.
        K: ``(3, 3)`` intrinsics for the per-pixel view direction (taken from ``NearLights``
            when omitted there; None = orthographic view along the optical axis).
        num_samples: MC-dropout passes ``S`` (networks only).
        dropout_rate: override of the network's training dropout rate (0 = deterministic).
        shared_masks: one dropout mask per sample shared by all pixels (default, cheapest) or
            per-pixel hash masks; both are honest MC dropout (see ``_dropout``).
        rotations: test-time rotations ``K`` about the view axis (1 = none). CNN-PS (Ikehata
            2018): every one of the ``num_samples`` MC samples at each of the ``K`` rotations
            (``num_samples * K`` passes). Sparse net: the ``num_samples`` MC samples are spread
            over the ``K`` rotations (sample ``s`` sees rotation ``s mod K``), so the cost grows
            by ``K - 1`` trunk evaluations only, and the spread includes the disagreement between
            the rotations. None (default) = 1 for CNN-PS, the network's ``meta["rotations"]``
            (default 1; the shipped sparsenet: see its model card) for the sparse net.
        sigma0: override of the confidence scale (radians) of ``exp(-spread / sigma0)``.
        chunk_size: pixels per chunk (memory bound: CNN-PS holds ``chunk_size * 32 * 32 * 80``
            floats per pass); only the chunks holding mask pixels are computed, so the cost is
            that of ``ceil(P / chunk_size)`` chunks for ``P`` mask pixels (and, for the gated
            sparse estimator, of ``ceil(P_net / chunk_size)`` network chunks). The results do
            not depend on it (to float32 rounding).
        net: a :class:`Pretrained` network (default: the shipped weights for ``method``).
        ls_config: robust least-squares settings (also the validity test of the networks).
        ls_gate: ``"sparse"`` only: pixels whose least-squares confidence is at least this (and
            that have more than three lit observations) keep the least-squares normal and
            confidence; the others get the network's MC mean with
            confidence ``exp(-spread / sigma0) * Lambda_LS``. None = the network everywhere with
            the pure MC-dropout confidence.
        return_spread: also return the ``(H, W)`` MC mean angular deviation (radians).
        max_pixels: static capacity, the most mask pixels estimated (None = ``H W``, every mask
            pixel). Buffers are sized by it; mask pixels beyond it (raster order: the last rows)
            are *not estimated*: zero normal and confidence 0, like pixels outside the mask, and
            counted (``return_dropped``). The cost is that of the occupied chunks either way, so
            it bounds memory, not time.
        return_dropped: also return the int32 scalar count of mask pixels left out by
            ``max_pixels`` (0 when they all fit; a JAX scalar when traced, else a Python int).
        smoothing: the per-pixel estimates are then smoothed inside the mask by an
            edge-preserving bilateral filter (:func:`smooth_normals`, default
            :data:`DEFAULT_SMOOTHING`: 1 px, chosen on procedural validation views); None
            returns the raw per-pixel estimates. The confidence is the per-pixel estimator's.

    Returns:
        ``(normals, confidence)``: ``(H, W, 3)`` float32 unit normals in the camera frame facing
        the camera (``n . X_c < 0``), the zero vector outside the mask; ``(H, W)`` float32
        confidence in [0, 1], 0 outside the mask and where the pixel has fewer than three lit,
        finite observations (never NaN). With ``return_spread`` a third ``(H, W)`` array; with
        ``return_dropped`` the count last.

    Raises:
        ValueError: bad shapes, a light count different from the image count, unknown method.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if num_samples < 1 or (rotations is not None and rotations < 1) or chunk_size < 1:
        raise ValueError(f"num_samples, rotations and chunk_size must be >= 1, got {num_samples}, {rotations}, {chunk_size}")
    if max_pixels is not None and not (isinstance(max_pixels, (int, np.integer)) and max_pixels >= 1):
        raise ValueError(f"max_pixels must be a static int >= 1 or None, got {max_pixels!r}")
    images = jnp.asarray(images, dtype=jnp.float32)
    L, H, W, mask, K = _check_inputs(images, mask, lights, K)
    if method != "least_squares" and net is None:
        net = _cached_pretrained(_NET_NAME[method])
    net_static = _net_static(method, net)
    opts = dict(
        method=method,
        num_samples=int(num_samples),
        dropout_rate=None if dropout_rate is None else float(dropout_rate),
        shared_masks=bool(shared_masks),
        rotations=None if rotations is None else int(rotations),
        sigma0=None if sigma0 is None else float(sigma0),
        ls_config=ls_config,
        ls_gate=None if ls_gate is None else float(ls_gate),
        net_static=net_static,
    )
    traced = _is_traced(images, mask, lights, K, key, None if net_static is None else net.params)
    normals, conf, spread, dropped = _estimate_view(
        None if net_static is None else net.params,
        images,
        jnp.asarray(mask, bool),
        _canonical_lights(lights),
        None if K is None else jnp.asarray(K, jnp.float32),
        seed_from_key(key),
        chunk_size=int(chunk_size),
        max_pixels=None if max_pixels is None else int(max_pixels),
        options=tuple(sorted(opts.items())),
    )
    if smoothing is not None:
        normals = smooth_normals(normals, mask, smoothing)
    if not traced:
        normals, conf, spread, dropped = np.asarray(normals), np.asarray(conf), np.asarray(spread), int(dropped)
    out = (normals, conf) + ((spread,) if return_spread else ()) + ((dropped,) if return_dropped else ())
    return out
