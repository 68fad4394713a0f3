"""Input validation shared by the refinement and alignment functions.

Shape problems raise ``ValueError`` at trace time. Value problems (NaN or non-positive depth inside
the mask) raise ``ValueError`` when the arrays are concrete and ``equinox.error_if`` (a runtime
error naming the problem) when traced under ``jit``/``vmap``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["check_image_shapes", "check_positive_in_mask", "is_traced"]


def is_traced(*xs) -> bool:
    """Whether any argument is a JAX tracer (we are inside jit/vmap/grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def check_image_shapes(name_shape: dict, hw: tuple[int, int] | None = None) -> tuple[int, int]:
    """Checks that every ``(name -> (array, trailing))`` has shape ``(H, W) + trailing``.

    Returns:
        ``(H, W)``.
    """
    for name, (x, trailing) in name_shape.items():
        shape = tuple(jnp.shape(x))
        want = 2 + len(trailing)
        if len(shape) != want or shape[2:] != tuple(trailing):
            raise ValueError(f"{name} must have shape (H, W{''.join(', ' + str(t) for t in trailing)}), got {shape}")
        if hw is None:
            hw = shape[:2]
        elif shape[:2] != tuple(hw):
            raise ValueError(f"{name} has image size {shape[:2]}, expected {tuple(hw)} (like the other inputs)")
    return hw


def check_positive_in_mask(x, mask, name: str):
    """Raises if ``x`` is NaN/inf or ``<= 0`` at a mask pixel; returns ``x`` (threaded for error_if)."""
    if is_traced(x, mask):
        bad = jnp.asarray(mask, bool) & ~(jnp.isfinite(x) & (x > 0))
        return eqx.error_if(x, jnp.any(bad), f"{name} has NaN/inf or non-positive values inside the mask")
    # Concrete inputs: checked with NumPy (one pass, no device dispatches on the per-view path).
    x_np = np.asarray(x)
    bad_np = np.asarray(mask, bool) & ~(np.isfinite(x_np) & (x_np > 0))
    if bad_np.any():
        v, u = np.argwhere(bad_np)[0]
        raise ValueError(
            f"{name} has {int(bad_np.sum())} NaN/inf or non-positive values inside the mask "
            f"(first at (v, u) = ({v}, {u}): {float(x_np[v, u])})"
        )
    return x
