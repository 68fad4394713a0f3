"""Drift correction: pose graph on SE(3) over pairwise constraints between overlapping views,
global (MVR-like, offline) and sliding-window incremental (IBA-like, online); paper App. C(ii)."""

from ._graph import (
    PoseGraphConfig,
    PoseGraphEdges,
    PoseGraphResult,
    edge_residuals,
    incremental_pose_graph,
    isotropic_sqrt_information,
    make_edges,
    optimize_pose_graph,
    pad_edges,
    precompile_optimize,
)
from ._pairs import PairConfig, pairwise_constraints, select_pairs
from ._sequence import SequenceConfig, SequenceResult, concat_edges, global_refinement, track_sequence

__all__ = [
    "PairConfig",
    "PoseGraphConfig",
    "PoseGraphEdges",
    "PoseGraphResult",
    "SequenceConfig",
    "SequenceResult",
    "concat_edges",
    "edge_residuals",
    "global_refinement",
    "incremental_pose_graph",
    "isotropic_sqrt_information",
    "make_edges",
    "optimize_pose_graph",
    "pad_edges",
    "pairwise_constraints",
    "precompile_optimize",
    "select_pairs",
    "track_sequence",
]
