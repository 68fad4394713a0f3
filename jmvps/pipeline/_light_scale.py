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

from jmvps.normals._calibrate import _dot3, _solve_b
from jmvps.normals._lights import NearLights, pixel_lights

__all__ = ["fixed_intensity_residual", "light_depth_scale", "light_depth_scale_jit"]


def fixed_intensity_residual(images, lights: NearLights, mask, scale, *, stride: int = 2, dark: float = 0.05,
                             cos_min: float = 0.1, outlier: float = 0.25):
    """Relative RMS residual of the per-pixel Lambertian fit ``I_k = e_k g_k (l_k . b)`` with the
    intensities of ``lights`` fixed and its depth multiplied by ``scale``.

    Observations used as in :func:`jmvps.normals.calibrate_intensities` (bright, lit, consistent:
    decided twice from the fit). Pure, traceable.
    """
    images = jnp.asarray(images, jnp.float32)[:, ::stride, ::stride]
    mask = jnp.asarray(mask, bool)[::stride, ::stride]
    depth = jnp.asarray(lights.depth, jnp.float32)[::stride, ::stride]
    K = jnp.asarray(lights.K, jnp.float32).at[:2].divide(float(stride))
    e = jnp.asarray(lights.intensities, jnp.float32)
    sub = NearLights(jnp.asarray(lights.positions, jnp.float32), jnp.ones_like(e), jnp.asarray(lights.mu, jnp.float32),
                     scale * depth, K, jnp.asarray(lights.reference_distance, jnp.float32))
    d, gain = pixel_lights(sub, mask.shape)
    obs = jnp.moveaxis(images, 0, -1)
    m = mask[..., None] & (depth > 0)[..., None] & jnp.isfinite(obs) & (obs > 0)
    obs = jnp.where(m, obs, 0.0)
    bright = obs >= dark * jnp.max(obs, axis=-1, keepdims=True)
    w = (m & bright).astype(jnp.float32)
    obs = obs / jnp.maximum(jnp.sum(w * obs) / jnp.maximum(jnp.sum(w), 1.0), 1e-12)
    log_e = jnp.log(e)
    for _ in range(2):
        b = _solve_b(log_e, w, obs, gain, d)[0]
        shade = _dot3(d, b[..., None, :])  # (the calibration's written-out dot: XLA:CPU's short-axis sums are slow)
        cos = shade / jnp.maximum(jnp.sqrt(_dot3(b, b))[..., None], 1e-12)
        pred = e * gain * jnp.maximum(shade, 0.0)
        rel = jnp.abs(obs - pred) / jnp.maximum(pred, 1e-12)
        w = (m & bright & (cos > cos_min) & (rel < outlier)).astype(jnp.float32)
    b, A, _, _ = _solve_b(log_e, w, obs, gain, d)
    pred = _dot3(A, b[..., None, :])
    return jnp.sqrt(jnp.sum(w * (obs - pred) ** 2) / jnp.maximum(jnp.sum(w * obs**2), 1e-30))


def light_depth_scale(images, lights: NearLights, mask, *, span: float = 0.12, num: int = 9, stride: int = 2,
                      max_log: float = 0.15):
    """``(scale, ok)``: the factor for ``lights.depth`` minimising :func:`fixed_intensity_residual`.

    Two grids of ``num`` points (``1 +- span``, then two steps either side of the best point) and
    a parabola through the last grid's minimum and its neighbours. Not ok (scale 1) without an
    interior minimum or beyond ``exp(+-max_log)``. Traceable; ``2 num`` residual evaluations.
    """
    mask = jnp.asarray(mask, bool) & (jnp.asarray(lights.depth) > 0)

    def grid_res(centre, half):
        grid = centre + jnp.linspace(-half, half, num, dtype=jnp.float32)
        res = jax.lax.map(lambda s: fixed_intensity_residual(images, lights, mask, s, stride=stride), grid)
        return grid, jnp.where(jnp.isfinite(res), res, jnp.inf)

    grid, res = grid_res(jnp.float32(1.0), jnp.float32(span))
    i0 = jnp.argmin(res)
    interior = (i0 > 0) & (i0 < num - 1)
    step = jnp.float32(2.0 * span / (num - 1))
    grid, res = grid_res(grid[i0], 2.0 * step)  # (step / 2 apart with num = 9)
    i = jnp.clip(jnp.argmin(res), 1, num - 2)
    x1, h = grid[i], grid[1] - grid[0]
    y0, y1, y2 = res[i - 1], res[i], res[i + 1]
    curv = y0 - 2.0 * y1 + y2
    offset = jnp.where(curv > 0, 0.5 * h * (y0 - y2) / jnp.where(curv > 0, curv, 1.0), 0.0)
    scale = x1 + jnp.clip(offset, -h, h)
    ok = interior & (curv > 0) & jnp.isfinite(scale) & (jnp.abs(jnp.log(jnp.maximum(scale, 1e-6))) <= max_log)
    return jnp.where(ok, scale, 1.0).astype(jnp.float32), ok


light_depth_scale_jit = jax.jit(light_depth_scale, static_argnames=("span", "num", "stride", "max_log"))
