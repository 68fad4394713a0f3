"""Metric depth scale from the near-field LED ring (beyond the paper).

Shape from normals fixes a view's depth only up to scale; the pipeline's first view takes it from
the robot's stand-off, through the object's centre estimated from the normal lines
(:func:`jmvps.lights.object_centre_traced`), which is only as good as the visible surface is
centred on the object's true centre (measured on the built-in sculpture: the refined first view
0.76 % too near; a VW-beetle mesh 9.6 %).

A near-field rig has a second, independent cue. The LEDs sit at known metric positions ``P_k``
(4 cm off the optical axis for an object ~10 cm away), so the light vector
``l_k(x) = P_k - z(x) r(x)`` at a pixel changes with the *absolute* depth ``z``: scaling a depth
map by ``s`` tilts every light vector (the ring subtends 21.8 deg at 10 cm, 19.8 deg at 11 cm) and
changes the inverse-square ratios between LEDs. A Lambertian pixel's observations
``I_k = e_k g_k(x) (l_k . b)`` then fit a single albedo-scaled normal ``b`` best at the true scale.
:func:`photometric_depth_scale` evaluates the relative RMS residual of that fit — the LED
self-calibration of :func:`jmvps.normals.calibrate_intensities`, which re-fits the ``L`` intensities
too, so an intensity error cannot masquerade as a scale — on a grid of scales and returns the
minimum of a parabola through the best grid points.

Measured (250 px sculpture, matte, 8 LEDs, sensor noise): with the true depth the estimate is
0.9997 (view 0) and 1.0010-1.0019 (views 1-24); on the pipeline's refined depths it recovers the
true scale to within 0.01 % (view 0: true 1.0076, estimate 1.0075) and 0.2-0.6 % (later views); a
sphere 1.0001. It assumes diffuse reflection: on glossy or metallic objects the specular lobe
biases it (spot and a beetle mesh, glossy, true depth: 0.95 and 0.89; the stricter outlier
rejection of the calibration moves them to 1.15 / 1.07, i.e. it is unstable, not fixable by a
threshold), and strong cast shadows do too (the Stanford bunny seen from behind, matte: 0.92).
The result therefore carries the fit's contrast (how much the residual rises across the grid)
for the caller to decide.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["PhotometricScale", "photometric_depth_scale"]


class PhotometricScale(NamedTuple):
    """Result of :func:`photometric_depth_scale`.

    Fields:
        scale: ``()`` the factor to multiply the depth with (1 when ``valid`` is False).
        valid: ``()`` bool: the residual has an interior minimum on the grid and the parabola
            through its neighbours opens upwards.
        contrast: ``()`` ``(max - min) / min`` of the residual over the grid (0.1 on the matte
            sculpture over +-10 %, 0.012 on the glossy spot: a flat curve means a weak cue).
        scales, residuals: ``(G,)`` the grid and the relative RMS residual at each scale.
    """

    scale: jax.Array
    valid: jax.Array
    contrast: jax.Array
    scales: jax.Array
    residuals: jax.Array


def photometric_depth_scale(images, lights, mask, *, span: float = 0.1, num: int = 9, refine: int = 1,
                            stride: int = 2) -> PhotometricScale:
    """The scale of ``lights.depth`` that best explains the images of a near-field rig.

    Args:
        images: ``(L, H, W)`` linear images, one per LED.
        lights: :class:`jmvps.normals.NearLights` with the LED positions (metres, camera frame),
            an intensity guess and the depth map to scale (``(H, W)``, metres).
        mask: ``(H, W)`` bool pixels to use (with a valid depth).
        span: the first grid covers ``[1 - span, 1 + span]``.
        num: grid points per round (odd, >= 5).
        refine: further rounds, each a grid of ``num`` points over two grid steps either side of
            the previous round's minimum.
        stride: pixel stride of the calibration (:func:`jmvps.normals.calibrate_intensities`).

    Traceable (an outer ``jax.jit`` may trace every array); ``(1 + refine) * num`` calibrations.

    Returns:
        :class:`PhotometricScale`.

    Raises:
        ValueError: bad settings.
    """
    from jmvps.normals import calibrate_intensities

    if not (isinstance(num, int) and num >= 5 and num % 2 == 1):
        raise ValueError(f"num must be an odd int >= 5, got {num!r}")
    if not (0.0 < span < 0.5) or not (isinstance(refine, int) and refine >= 0):
        raise ValueError(f"need 0 < span < 0.5 and an int refine >= 0, got span={span}, refine={refine!r}")
    mask = jnp.asarray(mask, bool) & (jnp.asarray(lights.depth) > 0)
    depth = jnp.asarray(lights.depth, jnp.float32)

    def residual(s):
        cal = calibrate_intensities(images, lights._replace(depth=s * depth), mask, stride=stride)
        return cal.residual

    def one_round(centre, half):
        grid = centre + jnp.linspace(-half, half, num, dtype=jnp.float32)
        res = jax.lax.map(residual, grid)
        return grid, jnp.where(jnp.isfinite(res), res, jnp.inf)

    grid, res = one_round(jnp.float32(1.0), jnp.float32(span))
    contrast = (jnp.max(jnp.where(jnp.isfinite(res), res, 0.0)) - jnp.min(res)) / jnp.min(res)
    i0 = jnp.argmin(res)
    interior = (i0 > 0) & (i0 < num - 1)
    centre, step = grid[i0], jnp.float32(2.0 * span / (num - 1))
    for _ in range(refine):
        grid_r, res_r = one_round(centre, 2.0 * step)
        centre, step = grid_r[jnp.argmin(res_r)], 4.0 * step / (num - 1)
        grid, res = grid_r, res_r
    # parabola through the minimum and its two neighbours of the last grid
    i = jnp.clip(jnp.argmin(res), 1, num - 2)
    x0, x1, x2 = grid[i - 1], grid[i], grid[i + 1]
    y0, y1, y2 = res[i - 1], res[i], res[i + 1]
    h = x1 - x0
    curv = y0 - 2.0 * y1 + y2
    offset = jnp.where(curv > 0, 0.5 * h * (y0 - y2) / jnp.where(curv > 0, curv, 1.0), 0.0)
    scale = x1 + jnp.clip(offset, -h, h)
    valid = interior & (curv > 0) & jnp.isfinite(scale)
    return PhotometricScale(jnp.where(valid, scale, 1.0), valid, contrast, grid, res)
