"""Rig prior for light directions: the LEDs sit on a ring around the lens.

Beyond the paper. The rig's LEDs are fixed on a circle in the camera's plane ``z = 0``, centred
on the optical axis, at known angular slots (8 LEDs 45 deg apart). Seen from a point ``c`` of
the object (camera frame, ``c_z > 0``), LED ``k`` at slot angle ``theta_k`` has the direction

    l_k = normalize((R cos(phi + s theta_k), R sin(phi + s theta_k), 0) - c),

which, divided by ``c_z``, depends on four numbers only: the object centre's offset from the axis
``(a, b) = (c_x, c_y) / c_z``, the ring's angular radius ``r = R / c_z`` (the tangent of the
LEDs' polar angle seen from the axis) and the ring's phase ``phi`` (``s = +-1``: the slots run
counter-clockwise or clockwise in the image; both are tried). :func:`fit_ring` projects ``L``
estimated directions (LCNet's, one view's or pooled over stops) onto that 4-parameter family by
least squares on the unit vectors (Levenberg-Marquardt, a fixed number of iterations, jitted),
which removes the part of their error that no ring can produce (per-LED scatter, unequal
spacing); a common error of the polar angle (``r``, the distant-light GBR ambiguity) or of the
centre stays.

Measured by ``evaluate/eval_lights.py`` (5 shared meshes x matte / glossy, 36 stops, the shipped
LCNet with expectation + symmetrisation): per-view mean error 7.76 -> 6.34 deg, the pool of
:func:`jmvps.lights.update_pool` over the 36 stops 3.17 -> 2.52 deg, LED positions estimated from
the pool (plane prior) 6.2 -> 5.2 mm off. The remaining per-view error is mostly the ring's
angular radius (beetle: 0.63x the true one, bunny 1.25x).
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["RingFit", "fit_ring", "ring_directions"]


class RingFit(NamedTuple):
    """Ring model fitted to light directions.

    Attributes:
        directions: ``(L, 3)`` unit directions of the fitted ring (camera frame).
        params: ``(4,)`` ``(a, b, r, phi)``: centre offset ``(c_x, c_y) / c_z``, angular radius
            ``R / c_z`` and phase (radians) of the ring.
        orientation: ``()`` +1 if the slots run counter-clockwise in the camera's x-y plane (x
            right, y down: clockwise as seen on screen), -1 otherwise.
        rms_deg: ``()`` RMS angle between the input and the fitted directions, degrees.
    """

    directions: jnp.ndarray
    params: jnp.ndarray
    orientation: jnp.ndarray
    rms_deg: jnp.ndarray


def ring_directions(params, angles, orientation=1.0):
    """Directions ``(L, 3)`` of a ring ``params = (a, b, r, phi)`` at slot ``angles`` ``(L,)``."""
    a, b, r, phi = params[0], params[1], params[2], params[3]
    t = phi + orientation * angles
    v = jnp.stack([r * jnp.cos(t) - a, r * jnp.sin(t) - b, -jnp.ones_like(t)], axis=-1)
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _init(d, w, angles, orientation):
    wn = w / jnp.maximum(jnp.sum(w), 1e-12)
    m = jnp.sum(wn[:, None] * d, axis=0)
    m = m / jnp.linalg.norm(m)
    # -m is along (a, b, 1): the ring's directions are symmetric about the line through c
    a, b = m[0] / m[2], m[1] / m[2]
    polar = jnp.arccos(jnp.clip(-(d @ m), -1.0, 1.0))
    r = jnp.tan(jnp.sum(wn * polar))
    # phase: circular mean of each direction's azimuth about the axis minus its slot angle
    v = d / jnp.maximum(-d[:, 2:3], 1e-6) + jnp.stack([a, b, 0.0])
    az = jnp.arctan2(v[:, 1], v[:, 0]) - orientation * angles
    phi = jnp.arctan2(jnp.sum(wn * jnp.sin(az)), jnp.sum(wn * jnp.cos(az)))
    return jnp.stack([a, b, r, phi])


def _lm(d, w, angles, orientation, iters):
    def resid(p):
        return (jnp.sqrt(w)[:, None] * (ring_directions(p, angles, orientation) - d)).ravel()

    def body(_, carry):
        p, lam = carry
        r = resid(p)
        J = jax.jacfwd(resid)(p)
        H = J.T @ J
        g = J.T @ r
        step = jnp.linalg.solve(H + lam * (jnp.diag(jnp.diag(H)) + 1e-9 * jnp.eye(4)), -g)
        p_new = p + step
        better = jnp.sum(resid(p_new) ** 2) < jnp.sum(r**2)
        return jnp.where(better, p_new, p), jnp.where(better, lam * 0.3, lam * 10.0)

    p, _ = jax.lax.fori_loop(0, iters, body, (_init(d, w, angles, orientation), jnp.asarray(1e-3, d.dtype)))
    return p, jnp.sum(resid(p) ** 2)


@functools.partial(jax.jit, static_argnames=("iters",))
def _fit(d, w, angles, iters):
    fits = [_lm(d, w, angles, s, iters) for s in (1.0, -1.0)]
    use_pos = fits[0][1] <= fits[1][1]
    p = jnp.where(use_pos, fits[0][0], fits[1][0])
    s = jnp.where(use_pos, 1.0, -1.0)
    fitted = ring_directions(p, angles, s)
    # atan2(|a x b|, a . b): arccos of a float32 dot product cannot resolve hundredths of a degree
    ang = jnp.arctan2(jnp.linalg.norm(jnp.cross(fitted, d), axis=-1), jnp.sum(fitted * d, axis=-1))
    rms = jnp.degrees(jnp.sqrt(jnp.sum(w * ang**2) / jnp.maximum(jnp.sum(w), 1e-12)))
    return RingFit(fitted, p, s, rms)


def fit_ring(directions, *, slots=None, num_slots: Optional[int] = None, weights=None, iters: int = 30) -> RingFit:
    """Projects light directions onto the LED-ring model (module docstring).

    Args:
        directions: ``(L, 3)`` light directions in the camera frame (from the object towards the
            LEDs; normalised here), ``L >= 3``.
        slots: ``(L,)`` slot index of each LED on the ring (default ``0..L-1``: every slot fires,
            in order), e.g. :func:`jmvps.sim.select_leds`'s ids for a subset.
        num_slots: slots on the ring (default ``L``); slot ``j`` sits at ``2 pi j / num_slots``.
        weights: optional ``(L,)`` non-negative weights of the directions.
        iters: Levenberg-Marquardt iterations per orientation.

    Returns:
        :class:`RingFit`.

    Raises:
        ValueError: on a shape that is not ``(L, 3)`` with ``L >= 3``, slots that do not match,
            or non-finite directions.
    """
    d = np.asarray(directions, np.float64)
    if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] < 3:
        raise ValueError(f"fit_ring needs (L, 3) directions with L >= 3 (4 parameters), got shape {d.shape}")
    if not np.all(np.isfinite(d)) or np.any(np.linalg.norm(d, axis=1) == 0):
        raise ValueError("fit_ring: directions contain a non-finite or zero vector")
    L = d.shape[0]
    ids = np.arange(L) if slots is None else np.asarray(slots, np.int64).reshape(-1)
    n = L if num_slots is None else int(num_slots)
    if ids.shape != (L,) or ids.min() < 0 or ids.max() >= n or len(set(ids.tolist())) != L:
        raise ValueError(f"fit_ring: slots must be {L} distinct indices in [0, {n}), got {list(ids)}")
    w = np.ones(L) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape != (L,) or np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
        raise ValueError(f"fit_ring: weights must be {L} finite non-negative values, not all 0, got {w}")
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    angles = 2.0 * np.pi * ids / n
    return _fit(jnp.asarray(d, jnp.float32), jnp.asarray(w, jnp.float32), jnp.asarray(angles, jnp.float32), iters)
