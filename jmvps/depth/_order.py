"""Exact order statistics without a sort: masked medians and quantiles, the median over a short axis.

XLA's CPU sort is slow for the sizes of one view (62 500 values: ~12-18 ms at load 9-10; the
robust prior fit needs 14 medians, the depth network's input normalisation a 99th percentile, the
median image a sort along 8 images per pixel). The functions here give the same numbers (the
selected elements are elements of the input, combined with the same arithmetic as ``jnp.sort``-based
code) at a fraction of the cost: a bitwise binary search over order-preserving integer keys for
order statistics of a masked image, and a min/max sorting network along a short static axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

def _ordered_keys(x):
    """uint32 keys in the order of the float32 values (IEEE bits: sign-magnitude to unsigned)."""
    b = jax.lax.bitcast_convert_type(jnp.asarray(x, jnp.float32), jnp.uint32)
    return jnp.where(b >> 31 == 1, ~b, b | jnp.uint32(0x80000000))


def _masked_order_statistics(x, mask, ranks):
    """The ``ranks``-th smallest (0-based, ``(R,)`` int) of ``x`` over the mask, exactly.

    float32: a bitwise binary search over the order-preserving uint32 keys of the values, 32
    masked counts per rank instead of a sort (measured at 250 x 250, load 10: median 12.3 ->
    2.0 ms), then the element with the found key is gathered from ``x`` (so gradients flow to it,
    as through a sort). Other dtypes: a sort. Ranks are clipped to ``[0, n - 1]``; an empty mask
    gives 0.
    """
    x = jnp.asarray(x)
    m = jnp.asarray(mask, bool).ravel()
    n = jnp.sum(m, dtype=jnp.int32)
    r = jnp.clip(jnp.asarray(ranks, jnp.int32), 0, jnp.maximum(n - 1, 0))
    if x.dtype != jnp.float32:
        xs = jnp.sort(jnp.where(m, x.ravel(), jnp.inf))
        return jnp.where(n > 0, xs[r], 0.0).astype(x.dtype)
    keys = _ordered_keys(x).ravel()

    def bit(i, a):
        # invariant: the answer lies in [a, a + 2 step - 1]; test the top of the lower half
        step = jnp.uint32(1) << (jnp.uint32(31) - i.astype(jnp.uint32))
        mid = a + (step - jnp.uint32(1))
        below = jnp.sum(m[None, :] & (keys[None, :] <= mid[:, None]), axis=1, dtype=jnp.int32)
        return jnp.where(below < r + 1, a + step, a)

    a = jax.lax.fori_loop(0, 32, bit, jnp.zeros(r.shape, jnp.uint32))
    at = jnp.argmax(m[None, :] & (keys[None, :] == a[:, None]), axis=1)
    return jnp.where(n > 0, x.ravel()[at], 0.0).astype(x.dtype)


def _masked_median(x, mask):
    """Median of ``x`` over the mask (jittable, exact order statistics); 0 for an empty mask."""
    n = jnp.sum(mask)
    lo_hi = _masked_order_statistics(x, mask, jnp.stack([(n - 1) // 2, n // 2]))
    return jnp.where(n > 0, 0.5 * (lo_hi[0] + lo_hi[1]), 0.0)


def _masked_quantile(x, mask, q):
    """The ``round(q (n - 1))``-th smallest of ``x`` over the mask; 0 for an empty mask."""
    n = jnp.sum(mask)
    i = jnp.round(q * (n - 1)).astype(jnp.int32)
    return jnp.where(n > 0, _masked_order_statistics(x, mask, i[None])[0], 0.0)


def median_over_axis(x, axis: int):
    """``jnp.median(x, axis)`` for a short static axis (<= 32) by a min/max sorting network
    (odd-even transposition, ``n (n - 1) / 2`` compare-exchanges of whole slices); the same
    numbers, NaN anywhere along the axis gives NaN (as ``jnp.median``)."""
    x = jnp.moveaxis(jnp.asarray(x), axis, 0)
    n = x.shape[0]
    if n > 32:
        return jnp.median(x, axis=0)
    v = [x[i] for i in range(n)]
    for rnd in range(n):
        for i in range(rnd % 2, n - 1, 2):
            lo, hi = jnp.minimum(v[i], v[i + 1]), jnp.maximum(v[i], v[i + 1])
            v[i], v[i + 1] = lo, hi
    return (v[(n - 1) // 2] + v[n // 2]) * jnp.asarray(0.5, x.dtype)
