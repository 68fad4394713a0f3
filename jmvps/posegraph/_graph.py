"""Pose-graph optimisation on SE(3) for drift correction (paper Appendix C(ii)).

Nodes are camera poses ``T_world_i``; an edge ``(i, j)`` carries a measured relative pose
``T_i_j`` (``X_i = T_i_j X_j``, from pairwise registration of overlapping views) and a square-root
information ``L_e`` (6x6). The residual lives in the tangent space of the left increment,

    E_e = (T_world_i^-1 T_world_j) T_i_j^-1,     r_e = L_e (t(E_e), log_SO3(R(E_e)))   (6,),

in the order ``(v, omega)``: the rotation part is the exact SO(3) logarithm, the translation
part the error's translation (equal to the SE(3) log's ``v`` to first order; it avoids the heavy
SE(3) log so the Jacobian compiles fast). ``r_e = 0`` iff the estimate reproduces the
measurement, and it matches the left-increment information ``J^T J`` of
:func:`jmvps.register.icp`. Poses are updated as ``T_world_i = exp(delta_i) T0_world_i``; fixed
poses (at least the first, gauge freedom) keep ``delta = 0``. Solved by a dense
Levenberg-Marquardt with a fixed step count (``solver="lm"``, Jacobian by ``jax.jacfwd``) or by
optimistix's ``LevenbergMarquardt`` / ``GaussNewton`` (``"optimistix_lm"`` / ``"optimistix_gn"``).

Two modes, as in the paper:

* global ("MVR", Pulli 1999): all poses, all pairwise constraints, offline;
* incremental ("IBA"-like, after Indelman et al. 2015): after each view, only the last
  ``window`` poses are free, older poses that share an edge with them are fixed anchors; the
  sub-problem is padded to static sizes so that it compiles once.

The TSDF is re-integrated with the corrected poses by the pipeline (per-view depth maps are
kept for this; see ``jmvps.tsdf``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jmvps.geometry import invert_pose

__all__ = [
    "PoseGraphEdges",
    "PoseGraphConfig",
    "PoseGraphResult",
    "make_edges",
    "isotropic_sqrt_information",
    "edge_residuals",
    "optimize_pose_graph",
    "incremental_pose_graph",
    "pad_edges",
    "precompile_optimize",
]


class PoseGraphEdges(NamedTuple):
    """Relative-pose constraints (a pytree of arrays).

    Attributes:
        i: ``(E,)`` int32 index of the first pose.
        j: ``(E,)`` int32 index of the second pose.
        T_i_j: ``(E, 4, 4)`` measured ``T_world_i^-1 T_world_j``.
        sqrt_information: ``(E, 6, 6)`` square-root information ``L_e`` (all zeros = unused edge,
            used for padding).
    """

    i: jnp.ndarray
    j: jnp.ndarray
    T_i_j: jnp.ndarray
    sqrt_information: jnp.ndarray


def isotropic_sqrt_information(sigma_translation: float = 1e-4, sigma_rotation: float = 1e-3) -> np.ndarray:
    """``(6, 6)`` diagonal ``L`` with ``1 / sigma_t`` (1/m) for ``v`` and ``1 / sigma_r`` (1/rad) for ``omega``."""
    return np.diag([1.0 / sigma_translation] * 3 + [1.0 / sigma_rotation] * 3)


def make_edges(i, j, T_i_j, sqrt_information=None) -> PoseGraphEdges:
    """Builds :class:`PoseGraphEdges`, validating shapes (host side).

    Args:
        i, j: ``(E,)`` pose indices.
        T_i_j: ``(E, 4, 4)`` measured relative poses.
        sqrt_information: ``(E, 6, 6)`` or one ``(6, 6)`` for all edges (default
            :func:`isotropic_sqrt_information`).
    """
    i = np.asarray(i, np.int32).reshape(-1)
    j = np.asarray(j, np.int32).reshape(-1)
    T = np.asarray(T_i_j, np.float64).reshape(-1, 4, 4)
    if not (len(i) == len(j) == len(T)):
        raise ValueError(f"edges need equal counts, got i {i.shape}, j {j.shape}, T_i_j {T.shape}")
    L = isotropic_sqrt_information() if sqrt_information is None else np.asarray(sqrt_information, np.float64)
    if L.shape == (6, 6):
        L = np.broadcast_to(L, (len(i), 6, 6))
    if L.shape != (len(i), 6, 6):
        raise ValueError(f"sqrt_information must have shape (6, 6) or ({len(i)}, 6, 6), got {L.shape}")
    return PoseGraphEdges(i, j, T, np.array(L))


@dataclasses.dataclass(frozen=True)
class PoseGraphConfig:
    """Solver settings.

    Attributes:
        solver: ``"lm"`` (built-in dense Levenberg-Marquardt, fixed step count, compiles in about
            a second), ``"optimistix_lm"`` or ``"optimistix_gn"`` (optimistix solvers; slower to
            compile, stop on ``rtol``/``atol``; the GN one needs every free pose constrained).
        max_steps: step count of ``"lm"`` / cap of the optimistix solvers (static).
        rtol, atol: optimistix convergence tolerances on the step.
        window: free poses of the incremental mode.
        max_anchors: fixed anchor poses kept in the incremental sub-problem.
        max_edges: edges kept in the incremental sub-problem (padded with unused edges).
    """

    solver: Literal["lm", "optimistix_lm", "optimistix_gn"] = "lm"
    max_steps: int = 15
    rtol: float = 1e-8
    atol: float = 1e-8
    window: int = 6
    max_anchors: int = 8
    max_edges: int = 48


class PoseGraphResult(NamedTuple):
    """Outcome of a pose-graph solve.

    Attributes:
        T_world_cam: ``(N, 4, 4)`` corrected poses.
        cost_initial: ``()`` ``0.5 sum |r_e|^2`` before.
        cost_final: ``()`` after.
        converged: ``()`` bool (optimistix ``RESULTS.successful``; always True for ``"lm"``,
            compare the costs instead).
        num_steps: ``()`` accepted steps (``"lm"``) or solver steps (optimistix).
    """

    T_world_cam: jnp.ndarray
    cost_initial: jnp.ndarray
    cost_final: jnp.ndarray
    converged: jnp.ndarray
    num_steps: jnp.ndarray


def _hat(w):
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack(
        [jnp.stack([z, -w[..., 2], w[..., 1]], -1), jnp.stack([w[..., 2], z, -w[..., 0]], -1),
         jnp.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _exp(xi):
    """SE(3) exponential of ``(..., 6)`` ``(v, omega)`` (Rodrigues, Taylor series near 0)."""
    v, w = xi[..., :3], xi[..., 3:]
    th2 = jnp.sum(w * w, -1)[..., None, None]
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    A = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    B = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    C = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - jnp.sin(th)) / (th2s * th))
    W = _hat(w)
    eye = jnp.eye(3, dtype=xi.dtype)
    R = eye + A * W + B * (W @ W)
    t = jnp.einsum("...ij,...j->...i", eye + B * W + C * (W @ W), v)
    top = jnp.concatenate([R, t[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], xi.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def _so3_log(R):
    """Exact SO(3) log, gradient-safe at the identity (``theta / sin(theta)`` by Taylor near 0)."""
    s = 0.5 * jnp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)
    s2 = jnp.sum(s * s, -1)
    small = s2 < 1e-10
    sn = jnp.sqrt(jnp.where(small, 1.0, s2))
    th = jnp.arctan2(sn, c)
    k = jnp.where(small, 1.0 + s2 / 6.0, th / sn)
    return k[..., None] * s


def edge_residuals(T_world_cam, edges: PoseGraphEdges):
    """``(E, 6)`` whitened residuals ``L_e (t(E_e), log R(E_e))`` (module docstring)."""
    Ti = T_world_cam[edges.i]
    Tj = T_world_cam[edges.j]
    E = invert_pose(Ti) @ Tj @ invert_pose(edges.T_i_j.astype(T_world_cam.dtype))
    r = jnp.concatenate([E[..., :3, 3], _so3_log(E[..., :3, :3])], -1)
    return jnp.einsum("eab,eb->ea", edges.sqrt_information.astype(T_world_cam.dtype), r)


def _apply(T0, free_index, delta_free):
    delta = jnp.zeros(T0.shape[:1] + (6,), T0.dtype).at[free_index].set(delta_free)
    return _exp(delta) @ T0


def _dense_lm(fn, y0, max_steps: int):
    """Levenberg-Marquardt with dense normal equations and a fixed step count (Marquardt 1963:
    damping ``lambda diag(J^T J)``, x10 on rejection, /10 on acceptance)."""
    n = y0.size

    def cost(y):
        r = fn(y)
        return 0.5 * jnp.sum(r * r)

    def step(_, carry):
        y, lam, accepted = carry
        r = fn(y).reshape(-1)
        J = jax.jacfwd(lambda z: fn(z).reshape(-1))(y).reshape(r.shape[0], n)
        H = J.T @ J
        g = J.T @ r
        D = jnp.diag(H) + 1e-12 * (jnp.trace(H) / n + 1e-30)
        dy = -jnp.linalg.solve(H + lam * jnp.diag(D), g)
        y_new = y + dy.reshape(y.shape)
        better = jnp.isfinite(cost(y_new)) & (cost(y_new) < 0.5 * jnp.sum(r * r))
        y = jnp.where(better, y_new, y)
        lam = jnp.clip(jnp.where(better, lam * 0.1, lam * 10.0), 1e-10, 1e10)
        return y, lam, accepted + better.astype(jnp.int32)

    y, _, accepted = jax.lax.fori_loop(0, max_steps, step, (y0, jnp.asarray(1e-4, y0.dtype), jnp.asarray(0)))
    return y, accepted


@jax.jit
def _cost(T, edges):
    r = edge_residuals(T, edges)
    return 0.5 * jnp.sum(r * r)


def _solve(T0, free_index, edges, config: PoseGraphConfig):
    def fn(delta_free, _):
        return edge_residuals(_apply(T0, free_index, delta_free), edges)

    y0 = jnp.zeros((free_index.shape[0], 6), T0.dtype)
    if config.solver == "lm":
        y, steps = _dense_lm(lambda y: fn(y, None), y0, config.max_steps)
        converged = jnp.asarray(True)
    elif config.solver in ("optimistix_lm", "optimistix_gn"):
        cls = optx.LevenbergMarquardt if config.solver == "optimistix_lm" else optx.GaussNewton
        sol = optx.least_squares(fn, cls(rtol=config.rtol, atol=config.atol), y0, max_steps=config.max_steps, throw=False)
        y, steps = sol.value, sol.stats["num_steps"]
        converged = sol.result == optx.RESULTS.successful
    else:
        raise ValueError(f"PoseGraphConfig.solver must be 'lm', 'optimistix_lm' or 'optimistix_gn', got {config.solver!r}")
    T = _apply(T0, free_index, y)
    ok = jnp.all(jnp.isfinite(T))
    return jnp.where(ok, T, T0), converged & ok, steps


_solve_jit = jax.jit(_solve, static_argnames=("config",))


def pad_edges(edges: PoseGraphEdges, size: int) -> PoseGraphEdges:
    """``edges`` followed by unused ones (``i = j = 0``, identity, zero information: residual and
    Jacobian rows exactly 0) up to ``size`` edges (host numpy; ``size >= len(edges.i)``)."""
    n = len(np.asarray(edges.i))
    if size < n:
        raise ValueError(f"cannot pad {n} edges to {size}")
    m = size - n
    cat = lambda a, b: np.concatenate([np.asarray(a), b.astype(np.asarray(a).dtype)])  # noqa: E731
    return PoseGraphEdges(cat(edges.i, np.zeros(m, np.int32)), cat(edges.j, np.zeros(m, np.int32)),
                          cat(edges.T_i_j, np.tile(np.eye(4), (m, 1, 1))), cat(edges.sqrt_information, np.zeros((m, 6, 6))))


def _to_device(a):
    return a if isinstance(a, jax.Array) else jax.device_put(np.asarray(a))


def _free_index(n: int, fixed) -> np.ndarray:
    is_fixed = np.zeros(n, bool)
    is_fixed[list(fixed)] = True
    return np.nonzero(~is_fixed)[0].astype(np.int32)


def precompile_optimize(num_poses: int, num_edges: int, *, fixed=(0,), config: PoseGraphConfig = PoseGraphConfig()) -> None:
    """Compiles the programs :func:`optimize_pose_graph` runs for ``num_poses`` poses (given as a
    float64 host array, as :func:`jmvps.posegraph.global_refinement` does) and ``num_edges``
    edges, so that the call finds them compiled (``jax.jit(...).lower(...).compile()`` fills the
    cache the call reads); e.g. in a thread while the pairwise registrations run (the solve of
    the demo's 36 views compiled in 2.7 s, load 3)."""
    dtype = jax.device_put(np.zeros((), np.float64)).dtype  # what optimize_pose_graph makes of float64 poses
    sd = jax.ShapeDtypeStruct
    T0 = sd((num_poses, 4, 4), dtype)
    edges = PoseGraphEdges(sd((num_edges,), jnp.int32), sd((num_edges,), jnp.int32), sd((num_edges, 4, 4), dtype),
                           sd((num_edges, 6, 6), dtype))
    _cost.lower(T0, edges).compile()
    n_free = len(_free_index(num_poses, fixed))
    if n_free and num_edges:
        _solve_jit.lower(T0, sd((n_free,), jnp.int32), edges, config).compile()


def optimize_pose_graph(T_world_cam, edges: PoseGraphEdges, *, fixed=(0,), config: PoseGraphConfig = PoseGraphConfig(),
                        num_edges: int | None = None) -> PoseGraphResult:
    """Global pose-graph optimisation (MVR-like): all poses free except ``fixed``.

    Args:
        T_world_cam: ``(N, 4, 4)`` initial poses (e.g. from tracking).
        edges: :class:`PoseGraphEdges` with indices in ``[0, N)``.
        fixed: indices of poses held fixed (gauge; default the first).
        config: :class:`PoseGraphConfig`.
        num_edges: pad the edges to this count with unused ones (:func:`pad_edges`), so that the
            compiled solve depends on it rather than on how many registrations succeeded (e.g.
            the number of candidate pairs, known before they are registered). The poses are
            those without padding up to float rounding.

    Returns:
        :class:`PoseGraphResult`; poses are never NaN (the input comes back if the solve breaks).
    """
    if num_edges is not None and len(np.asarray(edges.i)):
        edges = pad_edges(edges, int(num_edges))
    # jax.device_put, not jnp.asarray: jax 0.10 stages a host array through a small jitted copy
    # compiled per shape (see incremental_pose_graph); the values are the same
    T0 = _to_device(T_world_cam)
    if T0.ndim != 3 or T0.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must have shape (N, 4, 4), got {T0.shape}")
    n = T0.shape[0]
    idx = np.concatenate([np.asarray(edges.i), np.asarray(edges.j)])
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"edge indices must lie in [0, {n}), got range [{idx.min()}, {idx.max()}]")
    free_index = jax.device_put(_free_index(n, fixed))
    edges = PoseGraphEdges(*(_to_device(a) for a in edges))
    edges = edges._replace(T_i_j=edges.T_i_j.astype(T0.dtype), sqrt_information=edges.sqrt_information.astype(T0.dtype))
    c0 = _cost(T0, edges)
    if free_index.shape[0] == 0 or edges.i.shape[0] == 0:
        return PoseGraphResult(T0, c0, c0, jnp.asarray(True), jnp.asarray(0))
    T, converged, steps = _solve_jit(T0, free_index, edges, config)
    return PoseGraphResult(T, c0, _cost(T, edges), converged, steps)


def incremental_pose_graph(T_world_cam, edges: PoseGraphEdges, *, config: PoseGraphConfig = PoseGraphConfig()) -> PoseGraphResult:
    """Sliding-window update after the newest view (IBA-like, online).

    The last ``config.window`` poses (never pose 0) are free; older poses sharing an edge with
    them are fixed anchors (at most ``max_anchors``, the most recent first); edges among these
    nodes (at most ``max_edges``, the most recent first) form the sub-problem, padded to static
    sizes with unused nodes and edges so that every call reuses one compiled solve.

    Args:
        T_world_cam: ``(N, 4, 4)`` poses of the views so far (the last is the newest).
        edges: all constraints so far (indices in ``[0, N)``).
        config: :class:`PoseGraphConfig`.

    Returns:
        :class:`PoseGraphResult` over all ``N`` poses (only the window changes).
    """
    T_all = np.asarray(T_world_cam)
    dtype = np.float64 if jax.config.jax_enable_x64 else np.float32
    n = T_all.shape[0]
    free = list(range(max(1, n - config.window), n))
    ei, ej = np.asarray(edges.i), np.asarray(edges.j)
    free_set = set(free)
    touches = np.array([(a in free_set) or (b in free_set) for a, b in zip(ei, ej)], bool)
    anchors = sorted({int(v) for a, b in zip(ei[touches], ej[touches]) for v in (a, b)} - free_set, reverse=True)
    anchors = anchors[: config.max_anchors]
    nodes = free + anchors
    keep = np.nonzero(touches & np.isin(ei, nodes) & np.isin(ej, nodes))[0][::-1][: config.max_edges]
    if len(free) == 0 or len(keep) == 0:
        T0 = jax.device_put(T_all.astype(dtype))  # not jnp.asarray: see the end of this function
        c0 = jnp.asarray(0.0, T0.dtype)
        return PoseGraphResult(T0, c0, c0, jnp.asarray(True), jnp.asarray(0))

    spare = config.window + config.max_anchors  # first slot of the unused free nodes
    num_nodes = spare + config.window
    local = {v: k for k, v in enumerate(nodes)}
    T_sub = np.tile(np.eye(4, dtype=dtype), (num_nodes, 1, 1))
    T_sub[: len(nodes)] = T_all[nodes]
    m = config.max_edges
    si = np.zeros(m, np.int32)
    sj = np.zeros(m, np.int32)
    sT = np.tile(np.eye(4), (m, 1, 1))
    sL = np.zeros((m, 6, 6))
    si[: len(keep)] = [local[int(v)] for v in ei[keep]]
    sj[: len(keep)] = [local[int(v)] for v in ej[keep]]
    sT[: len(keep)] = np.asarray(edges.T_i_j)[keep]
    sL[: len(keep)] = np.asarray(edges.sqrt_information)[keep]
    # Free slots: the window's nodes, padded with unused (edge-less) slots that LM keeps at 0.
    free_slots = np.concatenate([np.arange(len(free)), spare + np.arange(config.window - len(free))]).astype(np.int32)
    sub_edges = PoseGraphEdges(jnp.asarray(si), jnp.asarray(sj), jnp.asarray(sT, dtype), jnp.asarray(sL, dtype))
    T0 = jnp.asarray(T_sub)
    c0 = _cost(T0, sub_edges)
    T, converged, steps = _solve_jit(T0, jnp.asarray(free_slots), sub_edges, config)
    # host-side slicing and jax.device_put: a device slice of a length that grows with the window,
    # and jnp.asarray of an (N, 4, 4) host array whose N grows with every view (jax 0.10 stages it
    # through a jitted copy per shape), each compiled a small XLA program per view (~3 s per
    # 36-view capture)
    T_out = T_all.astype(dtype)
    T_out[free] = np.asarray(T, dtype)[: len(free)]
    return PoseGraphResult(jax.device_put(T_out), c0, _cost(T, sub_edges), converged, steps)
