"""Edge-preserving smoothing of a normal map (a bilateral filter on the unit sphere).

The per-pixel estimators (robust least squares, CNN-PS, the sparse-light net) see one pixel at a
time, so their errors are largely independent from pixel to pixel (MC-dropout and sensor noise,
a highlight's tail on a metal), while the surface's normal field is smooth at the rig's ~0.4 mm
per pixel except at creases and occluding edges. A small bilateral filter averages the first and
keeps the second:

    n'(p) = normalize( sum_q  exp(-|p - q|^2 / (2 sigma^2)) exp(-(1 - n(p) . n(q)) / tau) n(q) )

over the valid mask pixels ``q`` of the ``(2r + 1)^2`` window, ``r = ceil(2 sigma)`` (the range
term ``exp(-(1 - cos) / tau)`` weighs a neighbour 10 degrees away by 0.86 and one 30 degrees away
by 0.26 at ``tau = 0.1``, so a crease is not rounded off). Pixels outside the mask or with a zero
normal neither contribute nor change.

The defaults (``sigma = 1`` px, ``tau = 0.1``, ``keep_edges``: a pixel whose 5x5 window is not
all inside the mask keeps its own estimate) were chosen on procedural validation views (12
``make_object`` / ``make_extra_object`` shapes with seeds 1 000 000+, the simulator's matte /
glossy / metallic presets, the default 8-LED rig, true near-field lights, the shipped sparse
estimator) by the smallest mean of the three families' mean angular errors among Gaussian
(sigma 0.5-1.5) and bilateral (sigma 0.7-1.5, tau 0.01-0.3, with and without ``keep_edges``)
variants: 0.870 / 1.655 / 7.998 -> 0.616 / 1.457 / 7.243 degrees (sigma 0.7 without
``keep_edges``: 0.627 / 1.461 / 7.362, but the 3-px rim 1.37 -> 2.00 degrees on matte shapes, its
normals tilted towards the camera; a plain Gaussian of sigma 0.7: 0.739 / 1.568 / 7.289). The
shared meshes were not used for the choice. Reproduced by ``python
evaluate/choose_normal_smoothing.py --out evaluate/results/normal_smoothing_choice.json``.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

__all__ = ["NormalSmoothing", "DEFAULT_SMOOTHING", "smooth_normals"]


@dataclasses.dataclass(frozen=True)
class NormalSmoothing:
    """Settings of :func:`smooth_normals`.

    Attributes:
        sigma: spatial standard deviation, pixels (the window radius is ``ceil(2 sigma)``).
        tau: range scale on ``1 - cos`` of the angle between the two normals (smaller keeps
            creases sharper; ``inf`` = a plain masked Gaussian).
        keep_edges: a pixel whose window is not all valid (it reaches outside the mask or over a
            pixel without a normal) keeps its own estimate. Near the silhouette the normals turn
            fast, and a one-sided window pulls them towards the camera (validation,
            ``evaluate/choose_normal_smoothing.py``: the 3-px rim's error on matte shapes 1.37
            deg raw, 2.00 with sigma 0.7 and it off, 1.42 with the defaults).
    """

    sigma: float = 1.0
    tau: float = 0.1
    keep_edges: bool = True

    def __post_init__(self):
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise ValueError(f"NormalSmoothing.sigma must be a finite number > 0, got {self.sigma!r}")
        if not self.tau > 0:
            raise ValueError(f"NormalSmoothing.tau must be > 0, got {self.tau!r}")

    @property
    def radius(self) -> int:
        return int(math.ceil(2.0 * self.sigma))


DEFAULT_SMOOTHING = NormalSmoothing()


def smooth_normals(normals, mask, smoothing: NormalSmoothing = DEFAULT_SMOOTHING):
    """Bilateral smoothing of a unit normal map inside a mask (see the module docstring).

    Traceable and differentiable (a fixed window of static size); one program per image size and
    ``smoothing``.

    Args:
        normals: ``(H, W, 3)`` unit normals (any frame), zero where there is none.
        mask: ``(H, W)`` bool; only these pixels contribute and change.
        smoothing: :class:`NormalSmoothing` settings.

    Returns:
        ``(H, W, 3)`` float32: unit normals at the mask pixels that had one, the input unchanged
        elsewhere.

    Raises:
        ValueError: bad shapes.
    """
    n = jnp.asarray(normals, jnp.float32)
    m = jnp.asarray(mask, bool)
    if n.ndim != 3 or n.shape[-1] != 3 or m.shape != n.shape[:2]:
        raise ValueError(f"normals must be (H, W, 3) and mask (H, W) of the same size, got {n.shape} and {m.shape}")
    return _smooth(n, m, float(smoothing.sigma), float(smoothing.tau), smoothing.radius, bool(smoothing.keep_edges))


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5))
def _smooth(n, m, sigma, tau, r, keep_edges):
    H, W, _ = n.shape
    valid = m & (jnp.sum(n * n, axis=-1) > 0)
    c = [jnp.where(valid, n[..., k], 0.0) for k in range(3)]  # per component (XLA:CPU: no axes of 3)
    pad = [jnp.pad(x, r) for x in c]
    vpad = jnp.pad(valid, r)
    acc = [jnp.zeros((H, W), jnp.float32) for _ in range(3)]
    full = valid  # every pixel of the window valid (keep_edges)
    inv_tau = 0.0 if math.isinf(tau) else 1.0 / tau
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            g = math.exp(-(du * du + dv * dv) / (2.0 * sigma * sigma))
            if g < 1e-4:
                continue
            q = [x[r + dv:r + dv + H, r + du:r + du + W] for x in pad]
            vq = vpad[r + dv:r + dv + H, r + du:r + du + W]
            full = full & vq
            cos = c[0] * q[0] + c[1] * q[1] + c[2] * q[2]
            w = jnp.where(vq, g * jnp.exp((cos - 1.0) * inv_tau), 0.0)
            acc = [a + w * x for a, x in zip(acc, q)]
    norm = jnp.sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2])
    ok = valid & (norm > 0) & (full if keep_edges else True)
    inv = jnp.where(ok, 1.0 / jnp.where(ok, norm, 1.0), 0.0)
    out = jnp.stack([jnp.where(ok, a * inv, x) for a, x in zip(acc, c)], axis=-1)
    return jnp.where(m[..., None], out, n)
