"""Absolute depth scale of a view from the near-field LEDs with *known* (calibrated) intensities.

The near-field light vectors ``l_k(x) = P_k - z(x) r(x)`` and the inverse-square fall-off depend on
the absolute depth. :func:`jmvps.depth.photometric_depth_scale` finds the scale at which a
Lambertian fit is best while re-calibrating the LED intensities at every candidate scale (18
calibrations); once the pipeline has pooled the intensities over the stops (they are rig
constants, and each view's calibration is insensitive to the depth's scale: measured on the demo
capture, a 2 % scale error or a 2 mm shift moves the calibrated log intensities by <= 0.2 %),
the fit with those intensities *fixed* gives the same scale for the cost of one per-pixel 3 x 3
least-squares solve per candidate.

Why the pipeline needs it: the normals themselves depend on the scale of the depth the light
model uses. Measured on the demo sculpture (seed 2, views 1, 6, 12; least-squares normals with
the true intensities): the light depth 3 % too near raises the mean normal error 0.67-0.74 deg
(true depth) to 1.20-1.45 deg, and the refined depth from those normals registers to a perfect
model 0.2-1.6 deg off (0.3-0.6 deg with the true depth's normals).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jmvps.geometry import pixel_rays
from jmvps.normals._lights import NearLights

__all__ = ["fixed_intensity_residual", "light_depth_scale", "light_depth_scale_jit"]


#: packed pixels per chunk of the residual sums (all candidate scales of a grid at once: measured
#: on the demo view, 1024 / 512 / 256 / 128 -> 33 / 22-27 / 21-32 / 22-35 ms per
#: :func:`light_depth_scale`, load 2.5-3)
_CHUNK = 256
#: observation selection, as :func:`jmvps.normals.calibrate_intensities`'s defaults
_DARK, _COS_MIN, _OUTLIER = 0.05, 0.1, 0.25


def _pack(images, lights: NearLights, mask, stride: int, dark: float):
    """The subsampled view's usable pixels, packed (a fixed-size ``jnp.nonzero``) with the LED
    axis first and the pixels last (the per-pixel sums below then add rows of contiguous
    vectors; XLA:CPU's reductions over a short minor axis are ~10x slower): ``(X0, obs, m0,
    count)`` with ``X0`` ``(3, cap)`` camera-frame points at ``lights.depth``, ``obs`` ``(L, cap)``
    observations over their mean, ``m0`` the usable (finite, positive, not dark) ones and
    ``count`` the packed pixels (``mask`` and depth > 0; the rest of ``cap`` is padding)."""
    images = jnp.asarray(images, jnp.float32)[:, ::stride, ::stride]
    mask = jnp.asarray(mask, bool)[::stride, ::stride]
    depth = jnp.asarray(lights.depth, jnp.float32)[::stride, ::stride]
    K = jnp.asarray(lights.K, jnp.float32).at[:2].divide(float(stride))
    L, H, W = images.shape
    N = H * W
    flat = (mask & (depth > 0)).reshape(-1)
    count = jnp.sum(flat, dtype=jnp.int32)
    cap = -(-N // _CHUNK) * _CHUNK
    idx = jnp.nonzero(flat, size=cap, fill_value=0)[0]
    inside = jnp.arange(cap) < count
    X0 = (depth[..., None] * pixel_rays(K, H, W)).reshape(N, 3)[idx].T  # (3, cap)
    obs = images.reshape(L, N)[:, idx]  # (L, cap)
    m = inside[None] & jnp.isfinite(obs) & (obs > 0)
    obs = jnp.where(m, obs, 0.0)
    m0 = m & (obs >= dark * jnp.max(obs, axis=0, keepdims=True))
    w0 = m0.astype(jnp.float32)
    obs = obs / jnp.maximum(jnp.sum(w0 * obs) / jnp.maximum(jnp.sum(w0), 1.0), 1e-12)
    return X0, obs, m0, count


def _residual_sums(scales, X0, obs, m0, lights: NearLights, cos_min: float, outlier: float):
    """``(num, den)``, each ``(S,)``: the fit's ``sum w (o - pred)^2`` and ``sum w o^2`` over the
    pixels of ``X0`` (``(3, C)``) for every depth factor of ``scales`` (``(S,)``)."""
    P = jnp.asarray(lights.positions, jnp.float32)
    e = jnp.asarray(lights.intensities, jnp.float32)[None, :, None]  # (1, L, 1)
    s = scales[:, None, None]
    v = [P[None, :, k, None] - s * X0[None, k:k + 1] for k in range(3)]  # 3 x (S, L, C) surface -> LED
    dist = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    d = [c / dist for c in v]
    cos_axis = jnp.clip(-d[2], 1e-6, 1.0)
    gain = e * cos_axis ** jnp.asarray(lights.mu, jnp.float32) * (jnp.asarray(lights.reference_distance, jnp.float32) / dist) ** 2
    A = [gain * c for c in d]
    o = obs[None]

    def solve(w):
        wA = [w * a for a in A]
        m00, m01, m02 = (jnp.sum(wA[0] * A[k], 1) for k in range(3))
        m11, m12, m22 = jnp.sum(wA[1] * A[1], 1), jnp.sum(wA[1] * A[2], 1), jnp.sum(wA[2] * A[2], 1)
        r = [jnp.sum(wa * o, 1) for wa in wA]
        ok = jnp.sum(w, 1) >= 3
        eps = 1e-6 * (m00 + m11 + m22)
        m00, m11, m22 = (jnp.where(ok, x + eps, 1.0) for x in (m00, m11, m22))
        m01, m02, m12 = (jnp.where(ok, x, 0.0) for x in (m01, m02, m12))
        # the adjugate of jmvps.normals._calibrate._solve3 on the separate entries: stacking them
        # into (S, C, 3, 3) for _solve3 costs 20 -> 26 ms per light_depth_scale (demo view, load 2)
        a00, a01, a02 = m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11
        a11, a12, a22 = m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01
        det = m00 * a00 + m01 * a01 + m02 * a02
        b = [(a00 * r[0] + a01 * r[1] + a02 * r[2]) / det, (a01 * r[0] + a11 * r[1] + a12 * r[2]) / det,
             (a02 * r[0] + a12 * r[1] + a22 * r[2]) / det]
        return [jnp.where(ok, x, 0.0)[:, None] for x in b]  # 3 x (S, 1, C)

    w = jnp.broadcast_to(m0[None], A[0].shape).astype(jnp.float32)
    for _ in range(2):
        b = solve(w)
        shade = A[0] * b[0] + A[1] * b[1] + A[2] * b[2]  # e g (l . b)
        cos = shade / jnp.maximum(gain * jnp.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2]), 1e-12)
        pred = jnp.maximum(shade, 0.0)
        rel = jnp.abs(o - pred) / jnp.maximum(pred, 1e-12)
        w = (m0[None] & (cos > cos_min) & (rel < outlier)).astype(jnp.float32)
    b = solve(w)
    pred = A[0] * b[0] + A[1] * b[1] + A[2] * b[2]
    return jnp.sum(w * (o - pred) ** 2, (1, 2)), jnp.sum(w * o * o, (1, 2))


def _sums_over_chunks(scales, packed, lights, cos_min, outlier):
    X0, obs, m0, count = packed
    n_chunks = (count + _CHUNK - 1) // _CHUNK

    def body(i, acc):
        s0 = i * _CHUNK
        sl = lambda a: jax.lax.dynamic_slice_in_dim(a, s0, _CHUNK, 1)  # noqa: E731
        num, den = _residual_sums(scales, sl(X0), sl(obs), sl(m0), lights, cos_min, outlier)
        return acc[0] + num, acc[1] + den

    zero = jnp.zeros(scales.shape, jnp.float32)
    num, den = jax.lax.fori_loop(0, n_chunks, body, (zero, zero))
    return jnp.sqrt(num / jnp.maximum(den, 1e-30))


def fixed_intensity_residual(images, lights: NearLights, mask, scale, *, stride: int = 2, dark: float = _DARK,
                             cos_min: float = _COS_MIN, outlier: float = _OUTLIER):
    """Relative RMS residual of the per-pixel Lambertian fit ``I_k = e_k g_k (l_k . b)`` with the
    intensities of ``lights`` fixed and its depth multiplied by ``scale``.

    Observations used as in :func:`jmvps.normals.calibrate_intensities` (bright, lit, consistent:
    decided twice from the fit). Pure, traceable; the sums run over the packed pixels of ``mask``
    (with depth > 0) only, in chunks.
    """
    packed = _pack(images, lights, mask, stride, dark)
    return _sums_over_chunks(jnp.reshape(jnp.asarray(scale, jnp.float32), (1,)), packed, lights, cos_min, outlier)[0]


def light_depth_scale(images, lights: NearLights, mask, *, span: float = 0.12, num: int = 9, stride: int = 2,
                      max_log: float = 0.15, refine_num: int = 5):
    """``(scale, ok)``: the factor for ``lights.depth`` minimising :func:`fixed_intensity_residual`.

    A grid of ``num`` points (``1 +- span``), then ``refine_num`` points over one step either side
    of its best point, and a parabola through the last grid's minimum and its neighbours. Not ok
    (scale 1) without an interior minimum or beyond ``exp(+-max_log)``. Traceable; ``num +
    refine_num`` residual evaluations, each grid in one pass over the packed mask pixels. The
    second grid was ``num`` points over two steps either side (the same spacing, step / 2 with the
    defaults): measured on 18 views x 3 depth factors each of the sculpture, the Stanford bunny and
    spot with their true depth and intensities, the same errors where they are within 5 % (mean
    0.07 / 0.55 / 1.62 %) and as many beyond (0 / 2 / 6 of 18; spot's worst 13.4 -> 15.3 %) for 18
    -> 14 evaluations, 21.4 -> 17.9 ms on the demo view. Measured on the demo view (stride
    2, 42 % mask), the former full-grid ``lax.map`` of 18 evaluations and this back to back:
    195-218 -> 21-34 ms at load 2.5-3; scale equal to float rounding (3e-7), residual within 2.4e-7
    relative.
    """
    packed = _pack(images, lights, mask, stride, _DARK)  # (the mask pixels with depth > 0)

    def grid_res(centre, half, n):
        grid = centre + jnp.linspace(-half, half, n, dtype=jnp.float32)
        res = _sums_over_chunks(grid, packed, lights, _COS_MIN, _OUTLIER)  # all candidates in one pass over the pixels
        return grid, jnp.where(jnp.isfinite(res), res, jnp.inf)

    grid, res = grid_res(jnp.float32(1.0), jnp.float32(span), num)
    i0 = jnp.argmin(res)
    interior = (i0 > 0) & (i0 < num - 1)
    step = jnp.float32(2.0 * span / (num - 1))
    grid, res = grid_res(grid[i0], step, refine_num)  # (step / 2 apart with refine_num = 5)
    i = jnp.clip(jnp.argmin(res), 1, refine_num - 2)
    x1, h = grid[i], grid[1] - grid[0]
    y0, y1, y2 = res[i - 1], res[i], res[i + 1]
    curv = y0 - 2.0 * y1 + y2
    offset = jnp.where(curv > 0, 0.5 * h * (y0 - y2) / jnp.where(curv > 0, curv, 1.0), 0.0)
    scale = x1 + jnp.clip(offset, -h, h)
    ok = interior & (curv > 0) & jnp.isfinite(scale) & (jnp.abs(jnp.log(jnp.maximum(scale, 1e-6))) <= max_log)
    return jnp.where(ok, scale, 1.0).astype(jnp.float32), ok


light_depth_scale_jit = jax.jit(light_depth_scale, static_argnames=("span", "num", "stride", "max_log", "refine_num"))
