"""Depth refinement from a depth prior, normals and their confidence (paper §3.2 (iii), Eq. 3), the
baselines of its ablation (Eq. 2, constant confidence, Nehab et al. 2005, plain integration) and
the solvers (lineax CG fast path, optimistix L-BFGS), all pure, jittable and differentiable; and
the depth edges found from the LEDs' cast shadows with the mask islands they cut off (jittable,
boolean outputs)."""

from ._edges import connected_components, edge_islands, shadow_directions, shadow_edge_islands, shadow_edges
from ._filters import gaussian_kernel1d, masked_gaussian_blur
from ._nehab import NehabConfig, correct_normals_low_frequency, refine_depth_nehab
from ._problem import GridLeastSquares, energy
from ._refine import (
    RefineConfig,
    RefineResult,
    effective_confidence,
    integrate_normals,
    pair_cuts,
    refine_depth,
    refine_depth_constant_confidence,
    refine_depth_eq2,
)
from ._solvers import SolveInfo, SolverConfig, solve_grid_least_squares
from ._synthetic import depth_discontinuities, perturb_normals

__all__ = [
    "GridLeastSquares",
    "NehabConfig",
    "RefineConfig",
    "RefineResult",
    "SolveInfo",
    "SolverConfig",
    "connected_components",
    "correct_normals_low_frequency",
    "depth_discontinuities",
    "edge_islands",
    "effective_confidence",
    "energy",
    "gaussian_kernel1d",
    "integrate_normals",
    "masked_gaussian_blur",
    "pair_cuts",
    "perturb_normals",
    "refine_depth",
    "refine_depth_constant_confidence",
    "refine_depth_eq2",
    "refine_depth_nehab",
    "shadow_directions",
    "shadow_edge_islands",
    "shadow_edges",
    "solve_grid_least_squares",
]
