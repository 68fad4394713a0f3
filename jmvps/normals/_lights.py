"""Light models for photometric stereo and the per-pixel frames the estimators work in.

Two light models share one interface, :func:`pixel_lights`, which gives every pixel its own
light vectors and gains:

* :class:`DistantLights` -- one direction and intensity per LED, the same at every pixel
  (what a light-estimation network such as LCNet predicts).
* :class:`NearLights` -- LED positions in the camera frame plus a depth estimate; each pixel
  sees its own directions ``l_k(x) = (p_k - X) / |p_k - X|`` and gains with inverse-square
  falloff and an LED angular falloff ``cos^mu`` (Queau et al., "LED-based photometric stereo",
  JMIV 2018, Eq. 4).

The estimators do not work in the OpenCV camera frame but in a per-pixel *view frame*: a proper
rotation ``R_view_cam`` (per pixel) that maps the unit vector from the surface point towards the
camera centre onto ``+z``. In that frame the camera is orthographic and overhead, visible normals
have ``n_z > 0`` and light directions ``l_z > 0``, which is the frame CNN-PS (Ikehata 2018) and
the training data use. Without intrinsics the view direction is ``-z_cam`` everywhere and
``R_view_cam = diag(1, -1, -1)`` (x right, y up, z towards the viewer, as in DiLiGenT).

Convention: light directions point from the surface towards the LED, unit, camera frame;
intensities are relative (only their ratios matter for normals).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from ..depth._order import _masked_median
from ..geometry import backproject, check_intrinsics, pixel_rays, safe_normalize

__all__ = [
    "DistantLights",
    "NearLights",
    "check_lights",
    "pixel_lights",
    "view_rotations",
]


class DistantLights(NamedTuple):
    """Distant (directional) lights.

    Attributes:
        directions: ``(L, 3)`` unit vectors in the camera frame, from the surface towards LED k.
        intensities: ``(L,)`` positive relative intensities ``e_k``.
    """

    directions: jnp.ndarray  # (L, 3)
    intensities: jnp.ndarray  # (L,)


class NearLights(NamedTuple):
    """Near-field point lights (LEDs on the rig) seen from a surface at a known depth.

    Radiance model per pixel ``x`` with surface point ``X = z K^-1 [u, v, 1]^T``:
    ``e_k(x) = intensities_k * cos_k(x)^mu * (reference_distance / |p_k - X|)^2`` where
    ``cos_k = (X - p_k)_z / |X - p_k|`` is the angle between the LED's axis (the camera's optical
    axis, +z) and the ray from the LED to ``X``.

    Attributes:
        positions: ``(L, 3)`` LED positions in the camera frame, metres.
        intensities: ``(L,)`` positive LED intensities (at ``reference_distance`` on axis).
        mu: LED angular falloff exponent (0 = isotropic point source).
        depth: ``(H, W)`` z-depth in metres (0 = unknown; such pixels use the median valid depth).
        K: ``(3, 3)`` intrinsics.
        reference_distance: distance (m) at which ``intensities`` are given; a common scale only.
    """

    positions: jnp.ndarray  # (L, 3)
    intensities: jnp.ndarray  # (L,)
    mu: float
    depth: jnp.ndarray  # (H, W)
    K: jnp.ndarray  # (3, 3)
    reference_distance: float = 0.1


Lights = Union[DistantLights, NearLights]


def check_lights(lights: Lights, num_images: int, image_shape: tuple[int, int]) -> None:
    """Validates a light model against the images on the host.

    Under a trace (an outer ``jax.jit``/``vmap`` with the light fields traced) only the shapes are
    checked: values cannot raise there.

    Raises:
        ValueError: naming the field, the expected and the actual shape or value.
    """
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(lights)):
        _check_light_shapes(lights, num_images, image_shape)
        return
    if isinstance(lights, DistantLights):
        d = np.asarray(lights.directions)
        if d.shape != (num_images, 3):
            raise ValueError(f"DistantLights.directions must have shape ({num_images}, 3) (one per image), got {d.shape}")
    elif isinstance(lights, NearLights):
        d = np.asarray(lights.positions)
        if d.shape != (num_images, 3):
            raise ValueError(f"NearLights.positions must have shape ({num_images}, 3) (one per image), got {d.shape}")
        depth = np.asarray(lights.depth)
        if depth.shape != tuple(image_shape):
            raise ValueError(f"NearLights.depth must have the image shape {tuple(image_shape)}, got {depth.shape}")
        check_intrinsics(lights.K, "NearLights.K")
        if not np.all(np.isfinite(depth)) or not np.any(depth > 0):
            raise ValueError("NearLights.depth must be finite with at least one positive value")
    else:
        raise ValueError(f"lights must be DistantLights or NearLights, got {type(lights).__name__}")
    e = np.asarray(lights.intensities)
    if e.shape != (num_images,):
        raise ValueError(f"lights.intensities must have shape ({num_images},), got {e.shape}")
    if not np.all(np.isfinite(d)) or not np.all(np.isfinite(e)) or np.any(e <= 0):
        raise ValueError(f"lights must be finite with positive intensities, got intensities {e.tolist()}")


def _check_light_shapes(lights: Lights, num_images: int, image_shape: tuple[int, int]) -> None:
    """The shape part of :func:`check_lights` (trace time)."""
    if isinstance(lights, DistantLights):
        fields = {"DistantLights.directions": (lights.directions, (num_images, 3))}
    elif isinstance(lights, NearLights):
        fields = {"NearLights.positions": (lights.positions, (num_images, 3)),
                  "NearLights.depth": (lights.depth, tuple(image_shape)), "NearLights.K": (lights.K, (3, 3))}
    else:
        raise ValueError(f"lights must be DistantLights or NearLights, got {type(lights).__name__}")
    fields["lights.intensities"] = (lights.intensities, (num_images,))
    for name, (x, want) in fields.items():
        if tuple(jnp.shape(x)) != want:
            raise ValueError(f"{name} must have shape {want}, got {tuple(jnp.shape(x))}")


def _fill_depth(depth):
    """Replaces non-positive depth by the median of the positive values (NaN if there are none).

    The median is ``jnp.nanmedian``'s value (the mean of the two middle order statistics; halving
    is exact, so the numbers are equal) from exact order statistics instead of a sort: measured on
    a 250 x 250 depth map, load 4.8, 6.0 -> 2.3 ms; ``pixel_lights`` runs it ~7 times per view."""
    valid = depth > 0
    med = jnp.where(jnp.any(valid), _masked_median(depth, valid), jnp.nan)
    return jnp.where(valid, depth, med)


def pixel_lights(lights: Lights, image_shape: tuple[int, int]):
    """Per-pixel light directions and gains in the camera frame.

    Args:
        lights: :class:`DistantLights` or :class:`NearLights`.
        image_shape: ``(H, W)``.

    Returns:
        ``(directions, gains)``: ``(H, W, L, 3)`` unit vectors from the surface towards each LED
        (camera frame) and ``(H, W, L)`` positive gains ``e_k(x)``; the observation divided by
        the gain is ``albedo * BRDF * cos``.
    """
    H, W = image_shape
    if isinstance(lights, DistantLights):
        return _lights_at(lights, jnp.zeros((H, W, 3), jnp.float32))
    K = jnp.asarray(lights.K, jnp.float32)
    return _lights_at(lights, backproject(_fill_depth(jnp.asarray(lights.depth, jnp.float32)), K))  # X: (H, W, 3)


def _lights_at(lights: Lights, X):
    """:func:`pixel_lights` at given camera-frame surface points ``X`` (``(..., 3)``, metres):
    ``(..., L, 3)`` directions and ``(..., L)`` gains (for :class:`DistantLights` ``X`` only
    gives the shape). ``pixel_lights`` is this at the back-projected depth map; the estimators
    call it on their packed mask pixels only (the same numbers, per pixel)."""
    if isinstance(lights, DistantLights):
        d = safe_normalize(jnp.asarray(lights.directions, jnp.float32))
        e = jnp.asarray(lights.intensities, jnp.float32)
        L = d.shape[0]
        lead = X.shape[:-1]
        return jnp.broadcast_to(d, lead + (L, 3)), jnp.broadcast_to(e, lead + (L,))
    p = jnp.asarray(lights.positions, jnp.float32)  # (L, 3)
    v = p - X[..., None, :]  # (..., L, 3) surface -> LED
    dist = jnp.linalg.norm(v, axis=-1)
    d = v / dist[..., None]
    cos_axis = jnp.clip(-d[..., 2], 1e-6, 1.0)  # LED axis is +z, the ray LED -> X is -d
    e = (
        jnp.asarray(lights.intensities, jnp.float32)
        * cos_axis ** jnp.float32(lights.mu)
        * (jnp.float32(lights.reference_distance) / dist) ** 2
    )
    return d, e


def view_rotations(image_shape: tuple[int, int], K: Optional[jnp.ndarray] = None):
    """Per-pixel rotations ``R_view_cam`` from the camera frame to the pixel's view frame.

    The view frame is the minimal rotation of ``F = diag(1, -1, -1)`` (camera frame turned to
    face the viewer) that maps the pixel's direction towards the camera onto ``+z``, so a pixel on
    the optical axis gets exactly ``F``.

    Args:
        image_shape: ``(H, W)``.
        K: ``(3, 3)`` intrinsics, or None for an orthographic camera (``F`` everywhere).

    Returns:
        ``(H, W, 3, 3)`` proper rotations; ``v_view = R @ v_cam``.
    """
    H, W = image_shape
    if K is None:
        F = jnp.diag(jnp.array([1.0, -1.0, -1.0], jnp.float32))
        return jnp.broadcast_to(F, (H, W, 3, 3))
    return _rotations_from_rays(pixel_rays(jnp.asarray(K, jnp.float32), H, W))


def _rotations_from_rays(r):
    """:func:`view_rotations` of given camera rays ``r`` (``(..., 3)``, any length): ``(..., 3, 3)``
    proper rotations ``R_view_cam``."""
    F = jnp.diag(jnp.array([1.0, -1.0, -1.0], jnp.float32))
    a = safe_normalize(-r) @ F.T  # direction to the camera, in the flipped frame (a_z > 0)
    z = jnp.array([0.0, 0.0, 1.0], jnp.float32)
    c = jnp.cross(a, z)  # rotation axis * sin
    cosang = a[..., 2]
    zeros = jnp.zeros_like(cosang)
    cx = jnp.stack(
        [
            jnp.stack([zeros, -c[..., 2], c[..., 1]], -1),
            jnp.stack([c[..., 2], zeros, -c[..., 0]], -1),
            jnp.stack([-c[..., 1], c[..., 0], zeros], -1),
        ],
        -2,
    )
    # Rodrigues for the rotation taking a onto z; 1 + cos > 1 since a_z > 0 for any pixel ray.
    R_min = jnp.eye(3, dtype=jnp.float32) + cx + (cx @ cx) / (1.0 + cosang)[..., None, None]
    return R_min @ F
