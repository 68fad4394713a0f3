"""Self-calibration of the LED intensities of a near-field rig from one view's images.

Beyond the paper. The normal estimators need each LED's intensity ``e_k`` (a rig constant). What
a light estimator gives is the intensity *as seen from the object's centre* (LCNet's training
target, or a simulator's ground truth); turning it into ``e_k`` needs that centre, which a partial
depth map does not give well (a 3 mm error in the centre biases the normals by ~2°). The images
themselves fix ``e_k`` up to one common scale: for a Lambertian pixel ``x`` with albedo-scaled
normal ``b = rho n``,

    I_k(x) = e_k g_k(x) max(0, l_k(x) . b)      (g_k: LED fall-off and inverse square at x),

which is bilinear in ``(e, b)``. It is solved by variable projection (Golub & Pereyra): ``b`` is the
per-pixel weighted linear least-squares solution for given ``e``, and Gauss-Newton runs on
``log e`` alone with the exact Jacobian of the projected residual (in closed form through the
per-pixel 3x3 solves, ``_residual_and_jacobian``; ``L`` columns). Alternating least squares is not enough: for a ring of LEDs
a first-harmonic intensity error ``e_k ~ 1 + eps cos(theta_k - phi)`` is nearly a linear
transform of the light directions (a global tilt of every normal), so alternation crawls along it
(measured: 30 passes remove 40 % of a 4 % error; Gauss-Newton: 2 iterations to 0.03 %).
Observations used: lit (``l_k . n > cos_min``), bright enough (``I_k >= dark * max_k I_k``) and
consistent (relative residual below ``outlier``: cast shadows and highlights are dropped),
decided at the start and again half-way. For 8 LEDs on a ring the problem has no ambiguity beyond
the common scale (with ``diag(e) L = L A`` every light direction would have to be an eigenvector
of ``A``); the mean of ``log e`` is kept that of the initial guess. Pure and jitted.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._lights import NearLights, pixel_lights

__all__ = ["IntensityCalibration", "calibrate_intensities"]


class IntensityCalibration(NamedTuple):
    """Result of :func:`calibrate_intensities`.

    Fields:
        lights: the input :class:`NearLights` with calibrated ``intensities``.
        intensities: ``(L,)`` calibrated ``e_k`` (same geometric mean as the initial ones).
        residual: relative RMS residual of the Lambertian fit over the used observations (before
            the last step).
        num_used: number of (pixel, LED) observations used in the last iterations.
    """

    lights: NearLights
    intensities: jnp.ndarray
    residual: jnp.ndarray
    num_used: jnp.ndarray


def calibrate_intensities(images, lights: NearLights, mask, *, iterations: int = 4, dark: float = 0.05,
                          cos_min: float = 0.1, outlier: float = 0.25, stride: int = 1) -> IntensityCalibration:
    """Calibrates the LED intensities of ``lights`` from one view (see the module docstring).

    Args:
        images: ``(L, H, W)`` linear images, one per LED.
        lights: :class:`NearLights` with the LED positions, an initial ``intensities`` guess and
            the depth of the view (the light vectors depend on it).
        mask: ``(H, W)`` bool object mask.
        iterations: Gauss-Newton iterations (the observation weights are re-decided half-way).
        dark: observations below ``dark`` times the pixel's brightest one are not used.
        cos_min: observations with ``l_k . n`` below this (attached shadow, grazing) are not used.
        outlier: observations whose relative residual exceeds this are not used (from the
            second pass on).
        stride: use every ``stride``-th pixel in each direction (static; the pipeline uses 2:
            4x fewer pixels, log intensities within 0.09 %). The images, the mask and the light
            model's depth are subsampled and the intrinsics become those of that grid (pixel
            ``u' = u / stride``: rows 0 and 1 of ``K`` divided by ``stride``), so the light
            vectors are exactly those of the sampled pixels.

    Traceable: images, mask and the light fields may be traced by an outer ``jax.jit`` (only
    shapes are checked then; the settings stay static Python numbers).

    Returns:
        :class:`IntensityCalibration`.

    Raises:
        ValueError: shapes that do not match, fewer than 3 LEDs, bad settings.
    """
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    images = jnp.asarray(images, jnp.float32)
    mask = jnp.asarray(mask, bool)
    if images.ndim != 3 or images.shape[1:] != mask.shape:
        raise ValueError(f"images must be (L, H, W) with (H, W) = mask.shape {mask.shape}, got {images.shape}")
    L = images.shape[0]
    if L < 3 or jnp.shape(lights.intensities) != (L,) or jnp.shape(lights.positions) != (L, 3):
        raise ValueError(f"need >= 3 LEDs with (L, 3) positions and (L,) intensities for {L} images, got "
                         f"{jnp.shape(lights.positions)} and {jnp.shape(lights.intensities)}")
    if iterations < 1 or not 0 <= dark < 1 or not 0 <= cos_min < 1 or not outlier > 0:
        raise ValueError(f"bad settings: iterations={iterations}, dark={dark}, cos_min={cos_min}, outlier={outlier}")
    # float32 array leaves: the jit cache key depends only on (L, H, W), not on whether a field
    # came as a Python float or an array, nor on the mask (one compilation per image size)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    canon = NearLights(f32(lights.positions), f32(lights.intensities), f32(lights.mu), f32(lights.depth), f32(lights.K),
                       f32(lights.reference_distance))
    if stride > 1:
        images, mask = images[:, ::stride, ::stride], mask[::stride, ::stride]
        canon = canon._replace(depth=canon.depth[::stride, ::stride], K=canon.K.at[:2].divide(float(stride)))
    e = _calibrate(images, canon, mask, iterations, float(dark), float(cos_min), float(outlier))
    return IntensityCalibration(lights._replace(intensities=e[0]), *e)


def _solve3(M, r):
    """Batched symmetric 3x3 solve by the adjugate (fuses into the surrounding program; no
    LAPACK call per pixel)."""
    a, b, c = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    d, e, f = M[..., 1, 1], M[..., 1, 2], M[..., 2, 2]
    A00, A01, A02 = d * f - e * e, c * e - b * f, b * e - c * d
    A11, A12, A22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A00 + b * A01 + c * A02
    x0 = A00 * r[..., 0] + A01 * r[..., 1] + A02 * r[..., 2]
    x1 = A01 * r[..., 0] + A11 * r[..., 1] + A12 * r[..., 2]
    x2 = A02 * r[..., 0] + A12 * r[..., 1] + A22 * r[..., 2]
    return jnp.stack([x0, x1, x2], -1) / det[..., None]


def _dot3(a, b):
    """``sum(a * b, -1)`` over a last axis of 3, written out: XLA's CPU reduction over such a
    short minor axis is ~10x slower than the two adds (measured: ``(62500, 8, 3)``, 5.8 vs 0.5 ms
    at load 5); the same sum up to its order."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _solve_b(log_e, w, obs, gain, d):
    """Per-pixel least-squares ``b`` for intensities ``exp(log_e)``: ``(b, A, M_regularised, ok)``."""
    A = (jnp.exp(log_e) * gain)[..., None] * d  # (..., L, 3), pixels (H, W) or packed (P,)
    M = jnp.einsum("...l,...li,...lj->...ij", w, A, A)
    r = jnp.einsum("...l,...li,...l->...i", w, A, obs)
    ok = jnp.sum(w, -1) >= 3
    tr = jnp.trace(M, axis1=-2, axis2=-1)[..., None, None]
    M = jnp.where(ok[..., None, None], M + 1e-6 * tr * jnp.eye(3), jnp.eye(3))
    b = _solve3(M, r)
    return jnp.where(ok[..., None], b, 0.0), A, M, ok


def _residual_and_jacobian(log_e, w, obs, gain, d):
    """Residual ``(H W L,)`` of the variable projection (``b`` the per-pixel least-squares
    solution for these intensities) and its Jacobian ``(H W L, L)`` in ``theta = log e``.

    With ``A_k = e_k g_k d_k``, ``s_k = A_k . b`` and the regularised ``M = sum_k w_k A_k A_k^T
    + eps tr(.) I``, differentiating ``M b = sum_k w_k A_k o_k`` gives ``db/dtheta_j = w_j M^-1
    (A_j (o_j - 2 s_j) - 2 eps |A_j|^2 b)``, hence ``dr_k/dtheta_j = -sqrt(w_k) (delta_kj s_k +
    A_k . db/dtheta_j)``: the exact Jacobian (``jax.jacfwd``'s, tests/normals/test_normals_traced)
    in closed form, one ``(L, L)`` block per pixel instead of ``L`` forward passes through the
    solves. Measured, the whole calibration at stride 2 on the demo view (125 x 125 pixels, 8
    LEDs): 415 -> 130 ms at load 8, 296 -> 192 ms at load 10.5 (old and new back to back)."""
    b, A, M, ok = _solve_b(log_e, w, obs, gain, d)
    s = _dot3(A, b[..., None, :])  # (..., L)
    sw = jnp.sqrt(w)
    r = sw * (obs - s)
    Y = _solve3(M[..., None, :, :], A)  # (..., L, 3) M^-1 A_j
    G = _dot3(A[..., :, None, :], Y[..., None, :, :])  # (..., L_k, L_j) A_k . M^-1 A_j
    Az = _dot3(A, _solve3(M, b)[..., None, :])  # (..., L) A_k . M^-1 b
    u = w * (obs - 2.0 * s)
    v = 2e-6 * w * _dot3(A, A)
    Adb = jnp.where(ok[..., None, None], G * u[..., None, :] - Az[..., :, None] * v[..., None, :], 0.0)
    L = log_e.shape[0]
    J = -sw[..., None] * (jnp.eye(L, dtype=s.dtype) * s[..., None] + Adb)
    return r.reshape(-1), J.reshape(-1, L)


#: mask pixels per chunk of the calibration's sums (:func:`_calibrate`)
_CHUNK = 1024


@functools.partial(jax.jit, static_argnames=("iterations", "dark", "cos_min", "outlier"))
def _calibrate(images, lights, mask, iterations, dark, cos_min, outlier):
    """Gauss-Newton on ``log e`` over the mask's pixels only.

    The mask pixels are packed (a fixed-size ``jnp.nonzero``) and the normal equations ``J^T J``,
    ``J^T r`` are summed over chunks of ``_CHUNK`` of them in a ``fori_loop`` with a traced trip
    count (pixels outside the mask have weight 0 and added exact zeros to the former full-grid
    sums), so the cost follows the mask's size, and one program serves every mask. The numbers
    are those of the full-grid sums up to the float32 summation order (demo view: intensities
    within 1.2e-7, the same residual and observation count). Measured on the demo view (stride 2:
    125 x 125 grid, 41 % mask, 8 LEDs), full grid vs chunks back to back: 90 -> 40 ms CPU at load
    5.6, 94-104 -> 38 ms at load 10 (stride 1: 413 -> 152, 411-447 -> 145 ms).
    """
    e0 = jnp.asarray(lights.intensities, jnp.float32)
    H, W = mask.shape
    N = H * W
    L = e0.shape[0]
    d, gain = pixel_lights(lights._replace(intensities=jnp.ones_like(e0)), mask.shape)  # (H,W,L,3), (H,W,L)
    flat = mask.reshape(-1)
    count = jnp.sum(flat, dtype=jnp.int32)
    cap = -(-N // _CHUNK) * _CHUNK
    idx = jnp.nonzero(flat, size=cap, fill_value=0)[0]  # mask pixels first; padding repeats pixel 0
    inside = jnp.arange(cap) < count
    obs = jnp.moveaxis(images, 0, -1).reshape(N, L)[idx]  # (cap, L)
    d, gain = d.reshape(N, L, 3)[idx], gain.reshape(N, L)[idx]
    m = inside[:, None] & jnp.isfinite(obs) & (obs > 0)
    obs = jnp.where(m, obs, 0.0)
    bright = obs >= dark * jnp.max(obs, axis=-1, keepdims=True)
    w0 = (m & bright).astype(jnp.float32)
    # a common scale of the images keeps the normal equations well scaled in float32
    scale = 1.0 / jnp.maximum(jnp.sum(w0 * obs) / jnp.maximum(jnp.sum(w0), 1.0), 1e-12)
    obs = obs * scale
    n_chunks = (count + _CHUNK - 1) // _CHUNK

    def chunk(a, start):
        return jax.lax.dynamic_slice_in_dim(a, start, _CHUNK, 0)

    def weights(log_e):
        def body(i, w):
            s0 = i * _CHUNK
            o, dd, g, mm, br, ww0 = (chunk(a, s0) for a in (obs, d, gain, m, bright, w0))
            b = _solve_b(log_e, ww0, o, g, dd)[0]
            shade = _dot3(dd, b[:, None, :])
            cos = shade / jnp.maximum(jnp.sqrt(_dot3(b, b))[:, None], 1e-12)
            pred = jnp.exp(log_e) * g * jnp.maximum(shade, 0.0)
            rel = jnp.abs(o - pred) / jnp.maximum(pred, 1e-12)
            use = mm & br & (jnp.sum(ww0, -1, keepdims=True) >= 3) & (cos > cos_min) & (rel < outlier)
            return jax.lax.dynamic_update_slice_in_dim(w, use.astype(jnp.float32), s0, 0)

        return jax.lax.fori_loop(0, n_chunks, body, jnp.zeros((cap, L), jnp.float32))

    gauge = jnp.full((1, L), 1.0 / L)  # the mean of log e stays that of the initial guess

    def gn(carry, _):
        log_e, w = carry

        def body(i, acc):
            s0 = i * _CHUNK
            r, J = _residual_and_jacobian(log_e, *(chunk(a, s0) for a in (w, obs, gain, d)))  # (C L,), (C L, L)
            return (acc[0] + jax.lax.dot_general(J, J, (((0,), (0,)), ((), ()))),
                    acc[1] + jax.lax.dot_general(J, r, (((0,), (0,)), ((), ()))), acc[2] + jnp.sum(r**2))

        zero = (jnp.zeros((L, L), jnp.float32), jnp.zeros((L,), jnp.float32), jnp.zeros((), jnp.float32))
        JtJ, Jtr, rr = jax.lax.fori_loop(0, n_chunks, body, zero)
        JtJ = JtJ + 1e-6 * jnp.trace(JtJ) / L * jnp.eye(L) + jnp.trace(JtJ) * gauge.T @ gauge
        step = -jnp.linalg.solve(JtJ, Jtr)
        step = jnp.clip(step - jnp.mean(step), -0.2, 0.2)
        res = jnp.sqrt(rr / jnp.maximum(jnp.sum(w * obs**2), 1e-30))
        return (log_e + step, w), res

    log_e = jnp.log(e0)
    w = weights(log_e)
    (log_e, w), _ = jax.lax.scan(gn, (log_e, w), None, length=max(iterations // 2, 1))
    w = weights(log_e)
    (log_e, w), res = jax.lax.scan(gn, (log_e, w), None, length=max(iterations - iterations // 2, 1))
    return jnp.exp(log_e), res[-1], jnp.sum(w)
