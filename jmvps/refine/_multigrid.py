"""Aggregation multigrid for the symmetric 5-point normal equations of :mod:`jmvps.refine._problem`,
used as the preconditioner of the CG fast path and as the initial inverse Hessian of L-BFGS.

Operator. ``A = J^T J`` of a :class:`GridLeastSquares` is a symmetric 5-point stencil: a diagonal
``d`` (H, W) and couplings ``o_h`` (H, W - 1) between ``(v, u)`` and ``(v, u + 1)``, ``o_v``
(H - 1, W) between ``(v, u)`` and ``(v + 1, u)``. We also keep its row sums ``m = A 1``: for the
log-depth problems (pair coefficients ``a = -c``) ``m = rho^2`` exactly, which no float
cancellation can spoil, whereas ``d + sum o`` would be a difference of two nearly equal numbers.

Hierarchy (plain aggregation AMG on the pixel grid). A pixel is *active* when it has a nonzero
coupling; inactive pixels (outside the mask, single-pixel islands) are diagonal, so the smoother
solves them exactly and the coarse levels ignore them. Level ``l + 1`` aggregates 2x2 blocks of
level ``l`` (odd sizes padded with inactive cells); the prolongation ``P`` copies a coarse value to
the block's *active* pixels (0 elsewhere) and the restriction is ``P^T``. The Galerkin operator
``P^T A P`` is again a 5-point stencil: block sums of the crossing couplings, block sums of the
active row sums, and ``d_c = m_c - sum o_c`` (exact). Coarsening stops at ``<= 8 x 8``, where the
operator is solved densely (Cholesky, factored once per solve).

V-cycle. ``nu`` damped-Jacobi sweeps before and after the coarse correction (the same sweeps, so
the cycle is a symmetric positive definite operator, as CG needs), and an over-correction
``alpha`` of the coarse correction (the Galerkin operator of piecewise constants is too stiff for
smooth errors, so the plain coarse correction falls short). Defaults ``nu = 1, omega = 0.8,
alpha = 1.5`` were the cheapest in a sweep on the benchmark view (CG iterations to 1e-5:
``nu = 1``: 17 / 16 / 22 for ``alpha = 1 / 1.5 / 1.8``; ``nu = 2``: 14 / 13 / 16, at ~1.3x the cost
per cycle; Jacobi alone: 188).

Layout. The V-cycle (and the multigrid CG of :mod:`._solvers`) run on arrays padded with a zero
border ring (:func:`pad`, :class:`PaddedStencil`): every stencil tap is a plain slice and every
operation ends in one pad of its interior, which XLA:CPU keeps as a buffer instead of fusing chains
of stencils into each other (the unpadded form with ``jnp.pad`` of shifted slices compiled to
per-element bounds checks; with it, same-process A/B on the benchmark view, loaded machine: fast
path 37.4 -> 22.7 ms CPU median, mask box; ``benchmarks/bench_refine.py``).

Everything is jittable and vmappable; the shapes of the hierarchy are static functions of
``(H, W)``. The preconditioner is a fixed linear map (built from ``stop_gradient`` coefficients):
it changes the iterates, never the solution, so the implicit derivatives stay exact.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._problem import GridLeastSquares, normal_diagonal

__all__ = ["Stencil", "PaddedStencil", "Hierarchy", "stencil_from_problem", "stencil_matvec", "build_hierarchy",
           "pad", "unpad", "pad_stencil", "padded_matvec", "v_cycle", "v_cycle_padded"]

_COARSEST = 8  # coarsen until both sides are <= this, then solve densely


class Stencil(NamedTuple):
    """Symmetric 5-point operator on an ``(H, W)`` grid (see module docstring).

    Fields:
        d: ``(H, W)`` diagonal (> 0).
        oh: ``(H, W - 1)`` coupling of ``(v, u)`` and ``(v, u + 1)``.
        ov: ``(H - 1, W)`` coupling of ``(v, u)`` and ``(v + 1, u)``.
        m: ``(H, W)`` row sums ``A 1``.
        active: ``(H, W)`` bool, the pixel has a nonzero coupling.
    """

    d: jnp.ndarray
    oh: jnp.ndarray
    ov: jnp.ndarray
    m: jnp.ndarray
    active: jnp.ndarray


class PaddedStencil(NamedTuple):
    """A :class:`Stencil` in the padded layout the V-cycle and the CG iterate in (see
    :func:`pad`): every field is ``(H + 2, W + 2)`` with a one-pixel border ring.

    Fields:
        d: diagonal (1 on the border).
        inv_d: ``1 / d``.
        e: coupling of ``(v, u)`` with its right neighbour ``(v, u + 1)`` (``oh``; 0 on the last
            column and on the border), so the left coupling of ``(v, u)`` is ``e[v, u - 1]``.
        s: coupling of ``(v, u)`` with its lower neighbour ``(v + 1, u)`` (``ov``; 0 on the last
            row and on the border).
        active: float 0/1 (0 on the border).
    """

    d: jnp.ndarray
    inv_d: jnp.ndarray
    e: jnp.ndarray
    s: jnp.ndarray
    active: jnp.ndarray


class Hierarchy(NamedTuple):
    """Galerkin levels (finest first) and the Cholesky factor of the coarsest operator.

    Fields:
        levels: tuple of :class:`Stencil`, ``levels[0]`` the fine operator.
        chol: ``(n, n)`` lower Cholesky factor of the dense coarsest operator (``n = H_L W_L``).
        padded: the same levels as :class:`PaddedStencil` (what :func:`v_cycle` runs on).
    """

    levels: tuple
    chol: jnp.ndarray
    padded: tuple = ()


def _neighbour_sum(oh, ov):
    """``sum_q o_pq`` per pixel for couplings ``oh (H, W - 1)``, ``ov (H - 1, W)``."""
    return (jnp.pad(oh, ((0, 0), (1, 0))) + jnp.pad(oh, ((0, 0), (0, 1)))
            + jnp.pad(ov, ((1, 0), (0, 0))) + jnp.pad(ov, ((0, 1), (0, 0))))


def _active(oh, ov):
    nz_h = oh != 0
    nz_v = ov != 0
    return (jnp.pad(nz_h, ((0, 0), (1, 0))) | jnp.pad(nz_h, ((0, 0), (0, 1)))
            | jnp.pad(nz_v, ((1, 0), (0, 0))) | jnp.pad(nz_v, ((0, 1), (0, 0))))


def stencil_from_problem(p: GridLeastSquares) -> Stencil:
    """The 5-point stencil of ``J^T J`` for an ``(H, W)`` problem (coefficients as given; wrap the
    problem in ``stop_gradient`` for a preconditioner)."""
    d = normal_diagonal(p)
    oh = p.a_h * p.c_h
    ov = p.a_v * p.c_v
    # Row sums: each pair term adds coef_p * (a + c) to the row of its pixel p.
    sh, sv = p.a_h + p.c_h, p.a_v + p.c_v
    m = p.rho**2
    m = m + jnp.pad(p.c_h * sh, ((0, 0), (0, 1))) + jnp.pad(p.a_h * sh, ((0, 0), (1, 0)))
    m = m + jnp.pad(p.c_v * sv, ((0, 1), (0, 0))) + jnp.pad(p.a_v * sv, ((1, 0), (0, 0)))
    return Stencil(d, oh, ov, m, _active(oh, ov))


def stencil_matvec(A: Stencil, x):
    """``A x`` for ``x`` of shape ``(H, W)``."""
    y = A.d * x
    y = y + jnp.pad(A.oh * x[:, 1:], ((0, 0), (0, 1))) + jnp.pad(A.oh * x[:, :-1], ((0, 0), (1, 0)))
    y = y + jnp.pad(A.ov * x[1:, :], ((0, 1), (0, 0))) + jnp.pad(A.ov * x[:-1, :], ((1, 0), (0, 0)))
    return y


def _pad_even(x, value):
    H, W = x.shape
    return jnp.pad(x, ((0, H % 2), (0, W % 2)), constant_values=value)


def _block_sum(x):
    """Sums of the 2x2 blocks of an even-sized ``(H, W)`` array -> ``(H/2, W/2)``."""
    # Strided slices: XLA:CPU fuses them; a reshape + sum over the block axes runs ~10x slower.
    return x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2]


def _coarsen(A: Stencil) -> Stencil:
    """Galerkin operator ``P^T A P`` of the 2x2 aggregation (see module docstring)."""
    H, W = A.d.shape
    He, We = H + H % 2, W + W % 2
    m = _pad_even(jnp.where(A.active, A.m, 0.0), 0.0)
    active = _pad_even(A.active, False)
    oh = jnp.pad(A.oh, ((0, He - H), (0, We - W)))  # (He, We - 1)
    ov = jnp.pad(A.ov, ((0, He - H), (0, We - W)))  # (He - 1, We)
    m_c = _block_sum(m)
    active_c = _block_sum(active.astype(jnp.int32)) > 0
    # Couplings crossing between horizontally adjacent blocks: fine columns 1, 3, ... (two rows each).
    oh_c = oh[0::2, 1::2] + oh[1::2, 1::2]
    ov_c = ov[1::2, 0::2] + ov[1::2, 1::2]
    d_c = m_c - _neighbour_sum(oh_c, ov_c)
    d_c = jnp.where(active_c, d_c, 1.0)
    return Stencil(d_c, oh_c, ov_c, jnp.where(active_c, m_c, 1.0), active_c)


def _dense(A: Stencil):
    H, W = A.d.shape
    n = H * W
    idx = np.arange(n).reshape(H, W)
    M = jnp.zeros((n, n), A.d.dtype).at[idx.ravel(), idx.ravel()].set(A.d.ravel())
    i, j = idx[:, :-1].ravel(), idx[:, 1:].ravel()
    M = M.at[i, j].set(A.oh.ravel()).at[j, i].set(A.oh.ravel())
    i, j = idx[:-1, :].ravel(), idx[1:, :].ravel()
    M = M.at[i, j].set(A.ov.ravel()).at[j, i].set(A.ov.ravel())
    return M


def build_hierarchy(A: Stencil) -> Hierarchy:
    """Coarsens ``A`` down to ``<= 8 x 8`` and factors the coarsest operator."""
    levels = [A]
    while max(levels[-1].d.shape) > _COARSEST:
        levels.append(_coarsen(levels[-1]))
    chol = jnp.linalg.cholesky(_dense(levels[-1]))
    return Hierarchy(tuple(levels), chol, tuple(pad_stencil(A) for A in levels))


def pad(x):
    """``(H, W) -> (H + 2, W + 2)``: the padded layout, a zero border ring around the image.

    Why: on XLA:CPU a stencil written with ``jnp.pad`` of shifted slices (``stencil_matvec``)
    compiles to per-element bounds checks, and chains of such stencils (smoother -> residual ->
    restriction, prolongation -> smoother) get fused into each other with their taps recomputed;
    measured on 250x250: 8 chained ``stencil_matvec`` 9.1 ms, 8 chained padded ones 0.57 ms. In
    the padded layout every tap is a plain slice and each operation ends in one ``pad`` of its
    interior, which XLA keeps as a materialised buffer.
    """
    return jnp.pad(x, 1)


def unpad(x):
    """Inverse of :func:`pad`."""
    return x[1:-1, 1:-1]


def pad_stencil(A: Stencil) -> PaddedStencil:
    """The padded layout of ``A`` (see :class:`PaddedStencil`)."""
    d = jnp.pad(A.d, 1, constant_values=1.0)
    return PaddedStencil(d, 1.0 / d, jnp.pad(A.oh, ((1, 1), (1, 2))), jnp.pad(A.ov, ((1, 2), (1, 1))),
                         pad(A.active.astype(A.d.dtype)))


_I = slice(1, -1)


def _apply_interior(A: PaddedStencil, xp):
    """Interior ``(H, W)`` of ``A x`` for a padded ``xp`` (zero border)."""
    return (A.d[_I, _I] * xp[_I, _I] + A.e[_I, _I] * xp[_I, 2:] + A.e[_I, :-2] * xp[_I, :-2]
            + A.s[_I, _I] * xp[2:, _I] + A.s[:-2, _I] * xp[:-2, _I])


def padded_matvec(A: PaddedStencil, xp):
    """``A x`` in the padded layout (zero border in, zero border out)."""
    return pad(_apply_interior(A, xp))


def _jacobi(A: PaddedStencil, b, x, sweeps, omega):
    for _ in range(sweeps):
        # Written with a division at the root, on purpose: XLA:CPU then stores the sweep's result
        # instead of fusing it (a cheap elementwise expression) into every tap of the next stencil
        # and into the prolongation above it, which nests over the levels (measured: one fused
        # up-sweep of ~10 ms per V-cycle on 250x250; jax.lax.optimization_barrier is dropped on CPU).
        d = A.d[_I, _I]
        x = pad((d * x[_I, _I] + omega * (b[_I, _I] - _apply_interior(A, x))) / d)
    return x


def _restrict_padded(A: PaddedStencil, b, x, shape_c):
    """Padded coarse residual ``P^T (b - A x)`` (2x2 block sums over the active pixels)."""
    Hc, Wc = shape_c
    r = pad(A.active[_I, _I] * (b[_I, _I] - _apply_interior(A, x)))
    r = r[1:1 + 2 * Hc, 1:1 + 2 * Wc]  # odd sides: the extra row/column is the zero border
    return pad(r[0::2, 0::2] + r[1::2, 0::2] + r[0::2, 1::2] + r[1::2, 1::2])


def _prolong_padded(A: PaddedStencil, x, ep_c, alpha):
    """``x + alpha P e_c`` in the padded layout (``x``, result: fine padded; ``ep_c``: coarse padded).

    Fine padded index ``I = i + 1`` takes coarse padded index ``(I + 1) // 2 = i // 2 + 1``: the
    coarse padded array repeated 2x2 and shifted by one, so no pad is needed (the border has
    ``active = 0``, hence stays 0).
    """
    Hp, Wp = A.d.shape
    Hcp, Wcp = ep_c.shape
    e = jnp.broadcast_to(ep_c[:, None, :, None], (Hcp, 2, Wcp, 2)).reshape(2 * Hcp, 2 * Wcp)[1:Hp + 1, 1:Wp + 1]
    # Division at the root again (see _jacobi): the prolonged sum is stored once instead of being
    # recomputed, with its 2x2 index arithmetic, at each of the five taps of the next stencil.
    return (A.d * x + (alpha * A.active * A.d) * e) / A.d


def _v_cycle_padded(h: Hierarchy, b, sweeps, omega, alpha, level):
    A = h.padded[level]
    if level == len(h.padded) - 1:
        y = jax.scipy.linalg.cho_solve((h.chol, True), unpad(b).ravel())
        return pad(y.reshape(A.d.shape[0] - 2, A.d.shape[1] - 2))
    x = b * (omega * A.inv_d)  # border: b = 0
    x = _jacobi(A, b, x, sweeps - 1, omega)
    Ac = h.padded[level + 1]
    r_c = _restrict_padded(A, b, x, (Ac.d.shape[0] - 2, Ac.d.shape[1] - 2))
    e_c = _v_cycle_padded(h, r_c, sweeps, omega, alpha, level + 1)
    x = _prolong_padded(A, x, e_c, alpha)
    return _jacobi(A, b, x, sweeps, omega)


def v_cycle_padded(h: Hierarchy, b, *, sweeps: int = 1, omega: float = 0.8, alpha: float = 1.5):
    """:func:`v_cycle` in the padded layout: ``b`` and the result are ``(H + 2, W + 2)`` with a
    zero border (see :func:`pad`)."""
    return _v_cycle_padded(h, b, sweeps, omega, alpha, 0)


def v_cycle(h: Hierarchy, b, *, sweeps: int = 1, omega: float = 0.8, alpha: float = 1.5, level: int = 0):
    """One symmetric V-cycle from a zero initial guess: ``x ~ A^-1 b`` (a fixed SPD linear map).

    ``nu = sweeps`` damped-Jacobi sweeps, restriction of the residual to the active 2x2 block
    sums, the coarse cycle, the over-corrected prolongation ``x + alpha P e_c``, ``nu`` sweeps
    again (computed in the padded layout, :func:`pad`).

    Args:
        h: the hierarchy.
        b: ``(H, W)`` right-hand side on level ``level``.
        sweeps: damped-Jacobi sweeps before and after the coarse correction.
        omega: Jacobi damping.
        alpha: over-correction factor of the coarse correction.

    Returns:
        ``(H, W)`` approximate solution.
    """
    return unpad(_v_cycle_padded(h, pad(b), sweeps, omega, alpha, level))
