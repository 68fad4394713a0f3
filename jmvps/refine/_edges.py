"""Depth edges inside the mask from the LED ring's cast shadows, and the mask islands they cut off.

A view sees some surface *through* a gap (a car's windows, between an animal's legs): inside the
object mask, across an occluding edge, the depth jumps. Neither Eq. 3 (it integrates the normals
across the edge) nor the monocular prior (smooth across it) can place such an island, and its
offset then moves the first view's stand-off centre and every fused surface (measured on the
glossy beetle, 128 px, 13 views, pipeline with ground-truth poses: ARD 0.108, 0.077 with the
islands dropped; first-view scale 0.904 / 0.926; the matte sculpture unchanged, 0.041).

The cue is the multi-flash depth-edge test (Raskar, Tan, Feris, Yu, Turk, "Non-photorealistic
camera: depth edge detection and stylized rendering using multi-flash imaging", SIGGRAPH 2004):
an LED casts the shadow of an occluding edge onto the far surface on the side of the edge away
from the LED, along its epipolar line. With the ratio image ``R_k = I_k / max_j I_j`` (albedo
and most of the shading cancel), stepping across a pixel pair away from LED k across an edge,
``R_k`` drops from lit to shadow. A pair is *cut* where some LED's drop, weighted by how well the
step is aligned with that LED's shadow direction, exceeds a threshold; the mask's 4-connected
regions through uncut pairs are then labelled, and every region but the largest of its mask
component is an *island* (:func:`edge_islands`).

Everything is pure JAX with static shapes (``jax.jit``/``vmap``-compatible, one compilation per
image size): the connected components are min-label propagation with hooking and pointer
jumping in a ``lax.while_loop`` (:func:`connected_components`). Not differentiable (boolean
outputs).

Convention: images ``(H, W)`` indexed ``[v, u]``; OpenCV pinhole ``K``; LED positions in the
camera frame (metres); a horizontal pair is ``(v, u)-(v, u+1)``, a vertical one ``(v, u)-(v+1, u)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "connected_components",
    "edge_islands",
    "shadow_directions",
    "shadow_edge_islands",
    "shadow_edges",
]


def _check(images, mask, led_positions, K):
    si, sm, sp, sk = (tuple(jnp.shape(x)) for x in (images, mask, led_positions, K))
    if len(sm) != 2 or min(sm) < 2:
        raise ValueError(f"mask must have shape (H, W) with H, W >= 2, got {sm}")
    if len(si) != 3 or si[1:] != sm:
        raise ValueError(f"images must have shape (L, H, W) = (L, {sm[0]}, {sm[1]}) like the mask, got {si}")
    if sp != (si[0], 3):
        raise ValueError(f"led_positions must have shape (L, 3) = ({si[0]}, 3) (one per image), got {sp}")
    if sk != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {sk}")


def _check_links(mask, link_h, link_v):
    sm = tuple(jnp.shape(mask))
    if len(sm) != 2 or min(sm) < 2:
        raise ValueError(f"mask must have shape (H, W) with H, W >= 2, got {sm}")
    H, W = sm
    if tuple(jnp.shape(link_h)) != (H, W - 1) or tuple(jnp.shape(link_v)) != (H - 1, W):
        raise ValueError(f"horizontal / vertical pair maps must have shapes {(H, W - 1)} / {(H - 1, W)} for a "
                         f"{(H, W)} mask, got {tuple(jnp.shape(link_h))} / {tuple(jnp.shape(link_v))}")


@jax.jit
def shadow_directions(led_positions, K, u, v):
    """Unit image directions in which each LED casts shadows, at pixel coordinates ``(u, v)``.

    A point ``X`` occluding LED ``p`` shadows ``X + t (X - p)``, ``t > 0``; its image moves along
    ``(p_z (u - c_x) - f_x p_x,  p_z (v - c_y) - f_y p_y)`` (times ``1 / Z > 0``), away from the
    LED's epipole ``K p``. For a ring in the camera plane (``p_z = 0``) it is the same at every
    pixel, ``-(f_x p_x, f_y p_y)``. Linear in ``p``: a distant light's direction works as well.

    Args:
        led_positions: ``(L, 3)`` camera-frame LED positions, metres.
        K: ``(3, 3)`` intrinsics.
        u, v: pixel coordinates, shapes broadcasting to a common ``S``.

    Returns:
        ``(L,) + S + (2,)`` unit ``(du, dv)`` (0 where undefined: an LED on the optical axis at
        its own epipole).
    """
    p = jnp.asarray(led_positions, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    u, v = jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32)
    nd = max(u.ndim, v.ndim)
    ex = lambda c: jnp.expand_dims(c, tuple(range(1, 1 + nd)))  # noqa: E731
    du = ex(p[:, 2]) * (u - K[0, 2]) - K[0, 0] * ex(p[:, 0])
    dv = ex(p[:, 2]) * (v - K[1, 2]) - K[1, 1] * ex(p[:, 1])
    du, dv = jnp.broadcast_arrays(du, dv)
    n2 = du * du + dv * dv
    inv = jnp.where(n2 > 0, jax.lax.rsqrt(jnp.where(n2 > 0, n2, 1.0)), 0.0)
    return jnp.stack([du * inv, dv * inv], -1)


def _max_over_lights(x):
    """``jnp.max(x, 0)`` for ``(L, ...)`` as ``L - 1`` elementwise maxima (the same values): XLA's
    CPU reduction over the major axis is far slower (``(8, 250, 250)``: 2.7 vs 0.1 ms at load 4.4)."""
    out = x[0]
    for k in range(1, x.shape[0]):
        out = jnp.maximum(out, x[k])
    return out


@jax.jit
def shadow_edges(images, mask, led_positions, K, *, threshold: float = 0.2, eps: float = 1e-3):
    """Pixel pairs inside the mask that straddle an occluding edge, from the LEDs' cast shadows.

    With ``R_k = I_k / (max_j I_j + eps m)`` (``m``: the brightest ``max_j I_j`` in the mask) and
    ``a_k`` the unit shadow direction of LED k at the pair's first pixel (:func:`shadow_directions`),
    the score of the pair ``(p, q = p + e)`` is ``max_k max(0, (a_k . e) (R_k(p) - R_k(q)))``: a
    drop of ``R_k`` when stepping along LED k's shadow direction (or a rise against it), weighted
    by the alignment. Measured (128 px rig, pipeline depth): ``threshold = 0.2`` keeps 74 / 99 /
    99 / 74 % of the beetle's mask in views 0 / 6 / 12 / 18 (cutting along the true depth edges:
    73 / 96 / 93 / 73 %) and 100 % of the sculpture's.

    Args:
        images: ``(L, H, W)`` one linear image per LED (any common exposure).
        mask: ``(H, W)`` bool object mask.
        led_positions: ``(L, 3)`` camera-frame LED positions (metres), in image order.
        K: ``(3, 3)`` intrinsics.
        threshold: minimal score of a cut, in ``[0, 1]``.
        eps: dark-pixel guard, relative to the brightest pixel in the mask.

    Returns:
        ``(cut_h (H, W - 1), cut_v (H - 1, W))`` bool: pair cut (False unless both pixels are in
        the mask).

    Raises:
        ValueError: inconsistent shapes (at trace time).
    """
    _check(images, mask, led_positions, K)
    I = jnp.asarray(images, jnp.float32)
    m = jnp.asarray(mask, bool)
    H, W = m.shape
    top = _max_over_lights(I)
    scale = jnp.max(jnp.where(m, top, 0.0))
    R = I / (top + eps * jnp.where(scale > 0, scale, 1.0))
    # shadow directions at the pair's first pixel (they turn by ~p_z / f per pixel), separable:
    # (L, 1, W) and (L, H, 1) components, one (L, H, W) normalisation
    a = shadow_directions(led_positions, K, jnp.arange(W, dtype=jnp.float32)[None, :],
                          jnp.arange(H, dtype=jnp.float32)[:, None])  # (L, H, W, 2)
    s_h = _max_over_lights(jnp.maximum(0.0, a[:, :, :-1, 0] * (R[:, :, :-1] - R[:, :, 1:])))  # a . (1, 0)
    s_v = _max_over_lights(jnp.maximum(0.0, a[:, :-1, :, 1] * (R[:, :-1] - R[:, 1:])))  # a . (0, 1)
    return (s_h > threshold) & m[:, :-1] & m[:, 1:], (s_v > threshold) & m[:-1] & m[1:]


@jax.jit
def connected_components(mask, link_h, link_v):
    """4-connected components of the mask pixels through the given pairs.

    Min-label propagation: every pixel starts with its flat index ``v W + u``; each round takes
    the smallest label over the pixel and its linked neighbours, hooks the pixel's current label
    (a pixel of the same component) onto that minimum (scatter-min) and jumps pointers twice
    (``l <- l[l]``), until nothing changes. Labels only decrease and stay within the component,
    so the fixed point is the smallest flat index of each component (a canonical labelling, as
    ``scipy.ndimage.label`` up to renumbering). Rounds: about ``log`` of the component's
    diameter for convex regions, more for long thin spirals; each round is ``O(H W)``.

    Args:
        mask: ``(H, W)`` bool.
        link_h: ``(H, W - 1)`` bool, pair ``(v, u)-(v, u+1)`` connected (ignored unless both
            pixels are in the mask).
        link_v: ``(H - 1, W)`` bool, pair ``(v, u)-(v+1, u)`` connected.

    Returns:
        ``(H, W)`` int32 labels: the smallest flat index of the pixel's component; -1 outside
        the mask.

    Raises:
        ValueError: inconsistent shapes (at trace time).
    """
    _check_links(mask, link_h, link_v)
    m = jnp.asarray(mask, bool)
    H, W = m.shape
    n = H * W
    lh = jnp.asarray(link_h, bool) & m[:, :-1] & m[:, 1:]
    lv = jnp.asarray(link_v, bool) & m[:-1] & m[1:]
    big = jnp.int32(n)

    def neighbour_min(flat):
        lab = flat.reshape(H, W)
        pad = lambda x, widths: jnp.pad(x, widths, constant_values=n)  # noqa: E731
        right = pad(jnp.where(lh, lab[:, 1:], big), ((0, 0), (0, 1)))
        left = pad(jnp.where(lh, lab[:, :-1], big), ((0, 0), (1, 0)))
        down = pad(jnp.where(lv, lab[1:], big), ((0, 1), (0, 0)))
        up = pad(jnp.where(lv, lab[:-1], big), ((1, 0), (0, 0)))
        return jnp.minimum(jnp.minimum(lab, jnp.minimum(right, left)), jnp.minimum(down, up)).reshape(-1)

    def body(carry):
        flat, _ = carry
        best = neighbour_min(flat)
        hooked = jnp.minimum(flat.at[flat].min(best), best)
        new = hooked[hooked]
        new = new[new]
        return new, jnp.any(new != flat)

    flat0 = jnp.arange(n, dtype=jnp.int32)
    flat, _ = jax.lax.while_loop(lambda c: c[1], body, (flat0, jnp.asarray(True)))
    return jnp.where(m, flat.reshape(H, W), -1)


@jax.jit
def edge_islands(mask, cut_h, cut_v):
    """The mask pixels cut off by depth edges: within each 4-connected component of the mask,
    every region (4-connected through uncut pairs) but the largest (ties: the one holding the
    smallest flat index).

    Args:
        mask: ``(H, W)`` bool.
        cut_h, cut_v: ``(H, W - 1)``, ``(H - 1, W)`` bool cut pairs (:func:`shadow_edges`).

    Returns:
        ``(H, W)`` bool, True on the islands (False outside the mask).

    Raises:
        ValueError: inconsistent shapes (at trace time).
    """
    _check_links(mask, cut_h, cut_v)
    m = jnp.asarray(mask, bool)
    H, W = m.shape
    n = H * W
    ones_h, ones_v = jnp.ones((H, W - 1), bool), jnp.ones((H - 1, W), bool)
    comp = connected_components(m, ones_h, ones_v).reshape(-1)
    reg = connected_components(m, ~jnp.asarray(cut_h, bool), ~jnp.asarray(cut_v, bool)).reshape(-1)
    inside = m.reshape(-1)
    # outside the mask: segment n (dropped by the segment ops: labels in [0, n) only)
    comp_i = jnp.where(inside, comp, n)
    reg_i = jnp.where(inside, reg, n)
    size = jax.ops.segment_sum(inside.astype(jnp.int32), reg_i, num_segments=n)
    pix_size = jnp.where(inside, size[jnp.clip(reg_i, 0, n - 1)], 0)
    best_size = jax.ops.segment_max(pix_size, comp_i, num_segments=n)
    cand = inside & (pix_size == best_size[jnp.clip(comp_i, 0, n - 1)])
    best_reg = jax.ops.segment_min(jnp.where(cand, reg_i, n), comp_i, num_segments=n)
    keep = inside & (reg_i == best_reg[jnp.clip(comp_i, 0, n - 1)])
    return (inside & ~keep).reshape(H, W)


@jax.jit
def shadow_edge_islands(images, mask, led_positions, K, *, threshold: float = 0.2, eps: float = 1e-3):
    """:func:`edge_islands` of :func:`shadow_edges`: ``(H, W)`` bool, the mask pixels seen
    across an occluding edge from the rest of their mask component (see the module docstring).

    Raises:
        ValueError: inconsistent shapes (at trace time).
    """
    cut_h, cut_v = shadow_edges(images, mask, led_positions, K, threshold=threshold, eps=eps)
    return edge_islands(mask, cut_h, cut_v)
