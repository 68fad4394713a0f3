"""Solvers for the grid least-squares problems of :mod:`jmvps.refine._problem`.

Both solvers work on the same well-scaled reformulation of the normal equations
``A x = b`` (``A = J^T J``, ``b = J^T T``):

* symmetric Jacobi scaling ``x = beta * s * y`` with ``s = diag(A)^(-1/2)`` gives
  ``A~ = S A S`` with a unit diagonal, and ``beta = rms(S b)`` gives a right-hand side
  ``b^ = S b / beta`` of unit RMS, so one absolute tolerance means "relative residual";
* lineax's CG declares a breakdown (returns NaN) whenever ``p^T A p <= 100 n eps * z^T r``: for a
  unit-diagonal operator whose smallest eigenvalues are ~1e-4 that happens after a few iterations
  in float32 (n = 62 500 pixels: ``100 n eps = 0.75``). We pass the preconditioner ``c I`` with
  ``c = kappa0 / lambda_low``, ``lambda_low = min_p rho_p^2 / diag(A)_p <= lambda_min(A~)`` (a cheap
  lower bound) and ``kappa0 = max(1, 200 n eps)``: a scalar preconditioner leaves the CG iterates
  unchanged but multiplies the tested ratio by ``c``, which removes the spurious breakdown. The
  same guard is used by the CG of the implicit adjoints (``_NormalisedCG``). This is the
  ``preconditioner="jacobi"`` path.

Multigrid (``preconditioner="multigrid"``, the default). Jacobi-preconditioned CG needs ~200
iterations on a 250x250 view (the prior weight ``rho^2`` can be 1e-4 of the pair weights, so the
operator is a weakly screened Laplacian); one aggregation-multigrid V-cycle (:mod:`._multigrid`) as
preconditioner cuts that to ~15 (CG, ``_MultigridPCG``, a lineax solver of our own) and serves as
the initial inverse Hessian ``H0`` of L-BFGS (``_two_loop``): optimistix's L-BFGS has no hook for a
preconditioner (its ``H0`` is ``gamma I``), so ``_GradientNormLBFGS`` keeps optimistix's L-BFGS
machinery (``AbstractLBFGS``: descent, line search, history buffers, termination, implicit
adjoint) and replaces only the two-loop operator by one seeded with the V-cycle. On the benchmark
view this takes L-BFGS from ~110 to ~20 steps to a 1e-4 relative energy gap. Solving in a
multigrid-scaled *variable* instead (unmodified optimistix L-BFGS on ``y = C z``) needs a factored
preconditioner ``C C^T ~ A^-1``, which the V-cycle is not; additive (BPX-like) factored multilevel
bases with piecewise-constant aggregates are poorly conditioned, so we did not take that route.
The V-cycle is a fixed SPD linear map built from ``stop_gradient`` coefficients, so the implicit
adjoints (whose linear solves use the same preconditioned CG) stay exact.

The scalings are wrapped in ``stop_gradient``: ``x = S (S A S)^-1 S b = A^-1 b`` for any constant
``S``, so the implicit derivatives (lineax's and optimistix's ``ImplicitAdjoint``) are exact.

Float32 convergence of L-BFGS (issue 5: plain L-BFGS on ``E(zeta)`` stalls near 1e-5 relative
residual in float32). What we do, and measured in ``benchmarks/bench_refine.py``:
  (1) we optimise the well-scaled correction ``y`` (prior = 0), never the absolute log-depth, so
      no digits are spent on ``log z ~ -2.3``;
  (2) the objective is the quadratic form ``1/2 y.A~y - b^.y`` without the constant ``1/2 |T|^2``;
  (3) the Jacobi scaling is a diagonal preconditioner for L-BFGS too (unit diagonal Hessian, so
      the first, identity-scaled step is sensible);
  (4) the Armijo line search accepts steps whose energy change is below the float resolution of
      the energy (``_ResolvedArmijo``): the measured stall is the backtracking line search rejecting
      every step once the true decrease is smaller than the rounding error of ``f``;
  (5) we stop on the RMS gradient ``|A~ y - b^|_rms <= tol`` (a relative residual, since
      ``|b^|_rms = 1``), not on Cauchy steps in ``y`` and ``f``.
  Measured (tests/refine, benchmarks/bench_refine.py): float32 L-BFGS now reaches 1e-6 relative
  residual and agrees with CG to ~1e-5 in the correction; with plain optimistix BacktrackingArmijo
  the same problem stalls at 1.7e-4 after ~75 accepted steps. (1)-(5) hold for both ``H0``.
Float64 is not used: it needs ``jax_enable_x64`` globally; the code is dtype-generic and runs in
float64 when the inputs are float64 (the gradient tests do that).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from ._multigrid import Hierarchy, build_hierarchy, pad, padded_matvec, stencil_from_problem, unpad, v_cycle, v_cycle_padded
from ._problem import GridLeastSquares, energy, normal_diagonal, normal_matvec, normal_rhs

__all__ = ["SolverConfig", "SolveInfo", "solve_grid_least_squares"]

_PSD_TAGS = frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag})


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """How to solve the refinement's normal equations.

    Attributes:
        method: ``"cg"`` (conjugate gradient through ``lineax.linear_solve`` on the Jacobi-scaled
            normal equations, the fast path) or ``"lbfgs"`` (optimistix L-BFGS on the scaled
            correction, the design's choice).
        tol: stop when the relative RMS residual ``|A x - b|_S / |b|_S`` (Jacobi-scaled) is below it;
            for L-BFGS this is the RMS gradient of the scaled objective.
        preconditioner: ``"multigrid"`` (one aggregation V-cycle: CG's preconditioner and L-BFGS's
            initial inverse Hessian; default) or ``"jacobi"`` (diagonal only: ``lineax.CG`` and
            optimistix's own L-BFGS two-loop, the earlier solvers).
        max_steps: iteration cap (CG iterations / L-BFGS steps).
        history_length: L-BFGS memory. 3 by default: on 250x250 a step of optimistix's L-BFGS
            costs ~1.0 ms + 0.35 ms per stored pair (this CPU), while the steps to a given residual
            barely change between 3 and 10 pairs on these problems.
        adjoint_tol: residual tolerance of the CG solve in the implicit adjoint (backward pass).
        adjoint_max_steps: iteration cap of that solve.
    """

    method: Literal["cg", "lbfgs"] = "cg"
    tol: float = 1e-5
    preconditioner: Literal["multigrid", "jacobi"] = "multigrid"
    max_steps: int = 3000
    history_length: int = 3
    adjoint_tol: float = 1e-7
    adjoint_max_steps: int = 8000

    def __post_init__(self):
        if self.preconditioner not in ("multigrid", "jacobi"):
            raise ValueError(f"SolverConfig.preconditioner must be 'multigrid' or 'jacobi', got {self.preconditioner!r}")
        if self.method not in ("cg", "lbfgs"):
            raise ValueError(f"SolverConfig.method must be 'cg' or 'lbfgs', got {self.method!r}")
        if not self.tol > 0 or not self.adjoint_tol > 0:
            raise ValueError(f"SolverConfig tolerances must be > 0, got tol={self.tol}, adjoint_tol={self.adjoint_tol}")
        if self.max_steps < 1 or self.history_length < 1:
            raise ValueError(f"SolverConfig.max_steps and history_length must be >= 1, got {self.max_steps}, {self.history_length}")


class SolveInfo(NamedTuple):
    """Diagnostics of one solve (all scalars, shape ``(...)`` under vmap).

    Fields:
        num_steps: iterations used (int32).
        relative_residual: ``|A~ y - b^|_rms`` at the returned solution (Jacobi-scaled, relative).
        energy: ``E(x)`` at the returned solution.
        successful: bool, False when ``max_steps`` was hit before ``tol``.
    """

    num_steps: jnp.ndarray
    relative_residual: jnp.ndarray
    energy: jnp.ndarray
    successful: jnp.ndarray


def _rms(x):
    return jnp.sqrt(jnp.mean(x * x))


class _Scaling(NamedTuple):
    s: jnp.ndarray  # (H, W) diag(A)^(-1/2)
    beta: jnp.ndarray  # () rms of S b (1 when that is 0)
    c: jnp.ndarray  # () operator scale (lineax breakdown guard)
    b_hat: jnp.ndarray  # (H, W) S b / beta, unit RMS (or 0)


def _scaling(p: GridLeastSquares) -> _Scaling:
    d = jax.lax.stop_gradient(normal_diagonal(p))
    s = 1.0 / jnp.sqrt(d)
    b = normal_rhs(p)
    sb = s * b
    beta = jax.lax.stop_gradient(_rms(sb))
    beta = jnp.where(beta > 0, beta, 1.0)
    rho2 = jax.lax.stop_gradient(p.rho**2)
    lam_low = jnp.maximum(jnp.min(rho2 / d), jnp.finfo(d.dtype).eps)
    kappa0 = max(1.0, 200.0 * d.size * float(jnp.finfo(d.dtype).eps))
    c = kappa0 / lam_low
    return _Scaling(s, beta, c, sb / beta)


class _Multigrid(NamedTuple):
    """The V-cycle preconditioner of the Jacobi-scaled operator ``A~ = S A S``:
    ``A~^-1 = S^-1 A^-1 S^-1 ~ S^-1 V S^-1`` with ``V`` one V-cycle on ``A`` (:mod:`._multigrid`)."""

    hierarchy: Hierarchy
    sqrt_d: jnp.ndarray  # (H, W) S^-1 = diag(A)^(1/2)

    def apply(self, r):
        return self.sqrt_d * v_cycle(self.hierarchy, self.sqrt_d * r)


def _multigrid(p: GridLeastSquares, sc: _Scaling) -> _Multigrid:
    p = jax.lax.stop_gradient(p)
    return _Multigrid(build_hierarchy(stencil_from_problem(p)), jax.lax.stop_gradient(1.0 / sc.s))


def _scaled_matvec(y, args):
    p, sc = args
    return sc.s * normal_matvec(p, sc.s * y)


class _NormalisedCG(lx.AbstractLinearSolver):
    """lineax CG on a right-hand side rescaled to unit RMS (so ``atol`` is a relative tolerance).

    Used by the forward solve and by the implicit adjoints (whose cotangent right-hand sides have
    arbitrary scale). ``precond_scale`` is the scalar preconditioner ``c`` (see the module docstring).
    """

    cg: lx.CG
    precond_scale: jnp.ndarray
    report_failure: bool = True

    def init(self, operator, options):
        return self.cg.init(operator, options)

    def compute(self, state, vector, options):
        structure = jax.eval_shape(lambda: vector)
        c = jax.lax.stop_gradient(self.precond_scale)
        options = dict(options, preconditioner=lx.FunctionLinearOperator(
            lambda r: jax.tree_util.tree_map(lambda v: c * v, r), structure, tags=_PSD_TAGS))
        scale = jnp.sqrt(sum(jnp.sum(v * v) for v in jax.tree_util.tree_leaves(vector))
                         / sum(v.size for v in jax.tree_util.tree_leaves(vector)))
        scale = jnp.where(scale > 0, scale, 1.0)
        vector = jax.tree_util.tree_map(lambda v: v / scale, vector)
        sol, result, stats = self.cg.compute(state, vector, options)
        if not self.report_failure:
            # A CG that used all its steps on an adjoint is still the best available estimate;
            # report success so that a backward pass never throws (the forward result has the flag).
            result = lx.RESULTS.successful
        return jax.tree_util.tree_map(lambda v: v * scale, sol), result, stats

    def transpose(self, state, options):
        return self.cg.transpose(state, options)

    def conj(self, state, options):
        return self.cg.conj(state, options)

    def assume_full_rank(self):
        return True


class _MultigridPCG(lx.AbstractLinearSolver):
    """Conjugate gradient preconditioned by one multigrid V-cycle, as a lineax solver.

    A lineax solver so that ``lx.linear_solve`` provides the implicit derivatives (its transpose
    rule solves the adjoint system with this same solver; the operator is symmetric). Our own
    loop rather than ``lx.CG`` with the V-cycle as its ``preconditioner``: per iteration it makes
    one pass for ``A p`` and ``p.Ap``, one for the ``x, r`` update and ``|r|``, the V-cycle and
    one for ``z.r`` and ``p``, against ``lx.CG``'s extra passes for its two termination norms and
    its extra iterations for the step-size criterion (with the same V-cycle: 23 vs 16 iterations
    and ~2.5x the time on the benchmark view), and it has no spurious breakdown test (see the
    module docstring); it stops when ``p.Ap <= 0`` or ``z.r <= 0`` instead (exact solution or
    round-off floor). The right-hand side is normalised to unit RMS, so ``tol`` is the relative
    RMS residual ``|A~ y - b^|_rms / |b^|_rms``.
    """

    tol: float
    max_steps: int
    multigrid: Any  # _Multigrid
    report_failure: bool = True

    def init(self, operator, options):
        del options
        return operator

    def compute(self, state, vector, options):
        # ``state`` (the operator lineax differentiates) is the Jacobi-scaled normal operator
        # ``A~ = S A S`` of the problem the multigrid was built from; we iterate with the same
        # operator in its stored form (the padded stencil of ``A``, numerically identical, and one
        # pass instead of the pair-residual form of ``normal_matvec``). PCG on ``(A~, S^-1 V S^-1)``
        # for ``y`` is PCG on ``(A, V)`` for ``u = S y`` (same iterates in exact arithmetic), with
        # the scaled residual ``r_y = S r_u``, so the stopping test weighs ``r_u^2`` by ``1/diag(A)``.
        del options, state
        mg = jax.lax.stop_gradient(self.multigrid)
        h = mg.hierarchy
        A = h.padded[0]
        scale = _rms(vector)
        scale = jnp.where(scale > 0, scale, 1.0)
        f = pad(mg.sqrt_d * (vector / scale))
        n = vector.size
        tol2 = jnp.asarray(self.tol, f.dtype) ** 2 * n
        w = A.inv_d

        def cond(carry):
            _, _, _, _, rr, ok, k = carry
            return ok & (rr > tol2) & (k < self.max_steps)

        def body(carry):
            u, r, p, gamma, _, _, k = carry
            q = padded_matvec(A, p)
            pq = jnp.sum(p * q)
            alpha = jnp.where(pq > 0, gamma / jnp.where(pq > 0, pq, 1.0), 0.0)
            u = u + alpha * p
            r = r - alpha * q
            z = v_cycle_padded(h, r)
            gamma_new = jnp.sum(z * r)
            p = z + (gamma_new / gamma) * p
            ok = (pq > 0) & (gamma_new > 0)
            return u, r, p, jnp.where(ok, gamma_new, gamma), jnp.sum(w * r * r), ok, k + 1

        z = v_cycle_padded(h, f)
        gamma = jnp.sum(z * f)
        init = (jnp.zeros_like(f), f, z, jnp.where(gamma > 0, gamma, 1.0), jnp.sum(w * f * f), gamma > 0,
                jnp.asarray(0, jnp.int32))
        u, _, _, _, rr, _, k = jax.lax.while_loop(cond, body, init)
        if self.report_failure:
            result = lx.RESULTS.where(rr <= tol2, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        else:
            # An adjoint solve that used all its steps is still the best estimate available; never
            # make a backward pass throw (the forward result carries the flag).
            result = lx.RESULTS.successful
        return mg.sqrt_d * unpad(u) * scale, result, {"num_steps": k}

    def transpose(self, state, options):
        return state, options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


def _adjoint_cg(config: SolverConfig, c, mg):
    if mg is not None:
        return _MultigridPCG(config.adjoint_tol, config.adjoint_max_steps, mg, report_failure=False)
    return _NormalisedCG(lx.CG(rtol=0.0, atol=config.adjoint_tol, norm=optx.rms_norm,
                               max_steps=config.adjoint_max_steps), c, report_failure=False)


def _solve_cg(p: GridLeastSquares, sc: _Scaling, config: SolverConfig, mg):
    structure = jax.eval_shape(lambda: sc.b_hat)
    op = lx.FunctionLinearOperator(lambda y: _scaled_matvec(y, (p, sc)), structure, tags=_PSD_TAGS)
    if mg is not None:
        solver = _MultigridPCG(config.tol, config.max_steps, mg)
    else:
        cg = lx.CG(rtol=0.0, atol=config.tol, norm=optx.rms_norm, max_steps=config.max_steps)
        solver = _NormalisedCG(cg, sc.c)
    sol = lx.linear_solve(op, sc.b_hat, solver=solver, throw=False)
    return sol.value, sol.stats["num_steps"], sol.result == lx.RESULTS.successful


class _LineSearchState(NamedTuple):
    step_size: jnp.ndarray  # () step size of the trial point being evaluated


class _ResolvedArmijo(optx.AbstractSearch):
    """Backtracking Armijo that accepts a step whose energy change is below float resolution.

    Accept ``y_eval`` if ``f(y_eval) - f(y) <= slope * grad(y).(y_eval - y) + resolution * |f(y)|``,
    else halve the step. Near the optimum of a quadratic the true decrease per step falls below the
    rounding error of ``f`` (relative ``~ eps * cond``): plain Armijo then rejects every step and
    L-BFGS stalls (issue 5: ~1e-5 relative residual in float32). Steps whose change is unresolvable
    are taken at full length instead, i.e. L-BFGS runs without a line search there, which on a
    convex quadratic is the classic scheme; early, large increases are still rejected.
    """

    slope: float = 0.1
    resolution: float = 1e-3
    decrease_factor: float = 0.5

    def init(self, y, f_info_struct):
        del y, f_info_struct
        return _LineSearchState(step_size=jnp.array(1.0))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        delta = jax.tree_util.tree_map(lambda a, b: a - b, y_eval, y)
        predicted = f_info.compute_grad_dot(delta)
        change = f_eval_info.f - f_info.f
        ok = change <= self.slope * predicted + self.resolution * jnp.abs(f_info.f)
        accept = first_step | ok
        step_size = jnp.where(accept, 1.0, self.decrease_factor * state.step_size)
        return step_size, accept, optx.RESULTS.successful, _LineSearchState(step_size=step_size)


class _GradientNormLBFGS(optx.AbstractLBFGS):
    """optimistix L-BFGS that terminates on the RMS norm of the (unscaled) gradient.

    ``args`` of the objective is ``(problem, scaling)``; the right-hand side has unit RMS, so the
    RMS gradient is the relative residual (see the module docstring, point 4).
    """

    rtol: float
    atol: float
    norm: Any
    use_inverse: bool
    descent: optx.NewtonDescent
    search: _ResolvedArmijo
    history_length: int
    verbose: Any
    gtol: float
    multigrid: Any = None  # _Multigrid: initial inverse Hessian of the two-loop recursion

    def init_hessian(self, y, f, grad):
        f_info, state = super().init_hessian(y, f, grad)
        return self._preconditioned(f_info, state), state

    def update_hessian(self, y, y_eval, f_info, f_eval_info, hessian_update_state):
        if self.multigrid is None:
            return super().update_hessian(y, y_eval, f_info, f_eval_info, hessian_update_state)
        # optimistix's update with our operator: store the pair (s, y) when s.y > eps, in place.
        st = hessian_update_state
        s_k = y_eval - y
        y_k = f_eval_info.grad - f_info.grad
        inner = jnp.sum(s_k * y_k)
        ok = inner > jnp.finfo(inner.dtype).eps
        i = st.index_start % self.history_length
        st = eqx.tree_at(
            lambda t: (t.index_start, t.y_diff_history, t.grad_diff_history, t.inner_history), st,
            (st.index_start + ok.astype(st.index_start.dtype),
             st.y_diff_history.at[i].set(jnp.where(ok, s_k, st.y_diff_history[i])),
             st.grad_diff_history.at[i].set(jnp.where(ok, y_k, st.grad_diff_history[i])),
             st.inner_history.at[i].set(jnp.where(ok, 1.0 / jnp.where(ok, inner, 1.0), st.inner_history[i]))))
        new = self._preconditioned(optx.FunctionInfo.EvalGradHessianInv(
            f_eval_info.f, f_eval_info.grad, f_info.hessian_inv), st)
        # Keep the operator's static part (its jaxpr) from the previous step, as optimistix does:
        # the accepted/rejected branches of its step must return identical pytree structures.
        op = eqx.combine(eqx.filter(f_info.hessian_inv, eqx.is_array, inverse=True),
                         eqx.filter(new.hessian_inv, eqx.is_array))
        return optx.FunctionInfo.EvalGradHessianInv(f_eval_info.f, f_eval_info.grad, op), st

    def _preconditioned(self, f_info, state):
        """Replaces optimistix's ``H0 = gamma I`` two-loop operator by one with ``H0 = M``."""
        if self.multigrid is None:
            return f_info
        mg = jax.lax.stop_gradient(self.multigrid)
        op = lx.FunctionLinearOperator(lambda g: _two_loop(g, state, mg), jax.eval_shape(lambda: f_info.grad),
                                       tags=lx.positive_semidefinite_tag)
        return optx.FunctionInfo.EvalGradHessianInv(f_info.f, f_info.grad, op)

    def terminate(self, fn, y, args, options, state, tags):
        _, sc = args
        g = state.f_info.grad
        small = _rms(g) <= self.gtol
        done = jnp.logical_and(jnp.logical_not(state.first_step), small)
        return done, optx.RESULTS.successful


def _two_loop(g, state, mg):
    """L-BFGS inverse-Hessian product ``H g`` (Nocedal & Wright, Alg. 7.4) with ``H0 = M`` (the
    V-cycle) on optimistix's history buffers (``y_diff_history`` = s, ``grad_diff_history`` = y,
    ``inner_history`` = 1 / s.y, unfilled slots 0, newest at ``index_start - 1``).

    No ``gamma = s.y / y.M y`` rescaling of ``H0``: ``M ~ A~^-1`` is already scaled (eigenvalues of
    ``M A~`` in (0, ~1.5]) and the factor would cost one more V-cycle per step.
    """
    m = state.history_length
    order = (state.index_start - 1 - jnp.arange(m)) % m  # newest first
    s_hist, y_hist, rho = state.y_diff_history, state.grad_diff_history, state.inner_history
    q = g
    alphas = []
    for i in range(m):
        j = order[i]
        a = rho[j] * jnp.sum(s_hist[j] * q)
        q = q - a * y_hist[j]
        alphas.append(a)
    r = mg.apply(q)
    for i in reversed(range(m)):
        j = order[i]
        b = rho[j] * jnp.sum(y_hist[j] * r)
        r = r + (alphas[i] - b) * s_hist[j]
    return r


def _no_verbose(**kwargs):
    del kwargs


def _lbfgs_objective(y, args):
    p, sc = args
    ay = sc.s * normal_matvec(p, sc.s * y)
    return 0.5 * jnp.sum(y * ay) - jnp.sum(sc.b_hat * y)


def _solve_lbfgs(p: GridLeastSquares, sc: _Scaling, config: SolverConfig, mg):
    solver = _GradientNormLBFGS(
        rtol=0.0, atol=0.0, norm=optx.rms_norm, use_inverse=True, descent=optx.NewtonDescent(),
        search=_ResolvedArmijo(), history_length=config.history_length,
        verbose=_no_verbose, gtol=config.tol, multigrid=mg,
    )
    sol = optx.minimise(
        _lbfgs_objective, solver, jnp.zeros_like(sc.b_hat), args=(p, sc), max_steps=config.max_steps,
        throw=False, tags=_PSD_TAGS, adjoint=optx.ImplicitAdjoint(linear_solver=_adjoint_cg(config, sc.c, mg)),
    )
    return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


def solve_grid_least_squares(p: GridLeastSquares, config: SolverConfig = SolverConfig()):
    """Minimises ``E(x) = 1/2 |J x - T|^2`` (see :mod:`jmvps.refine._problem`).

    Pure and jittable; differentiable in every array of ``p`` through an implicit adjoint (lineax's
    for CG, ``optimistix.ImplicitAdjoint`` for L-BFGS; both solve the adjoint system with CG on the
    same scaled operator). Batch by ``jax.vmap``.

    Args:
        p: the problem, ``(H, W)`` grid (no leading batch axes; use vmap).
        config: solver choice and tolerances.

    Returns:
        ``(x, info)``: the ``(H, W)`` minimiser and a :class:`SolveInfo`.
    """
    if p.rho.ndim != 2:
        raise ValueError(f"solve_grid_least_squares expects an (H, W) problem (vmap for batches), got rho {p.rho.shape}")
    sc = _scaling(p)
    mg = _multigrid(p, sc) if config.preconditioner == "multigrid" else None
    if config.method == "cg":
        y, steps, ok = _solve_cg(p, sc, config, mg)
    else:
        y, steps, ok = _solve_lbfgs(p, sc, config, mg)
    x = sc.beta * sc.s * y
    res = _rms(sc.s * normal_matvec(p, sc.s * y) - sc.b_hat)
    info = SolveInfo(jnp.asarray(steps, jnp.int32), jax.lax.stop_gradient(res),
                     jax.lax.stop_gradient(energy(p, x)), ok)
    return x, info
