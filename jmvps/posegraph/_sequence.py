"""Sequential drivers (host side): register a whole sequence of depth maps view by view
(tracking, optionally with the online sliding-window pose graph = IBA-like) and the offline
global correction (MVR-like). They only compose :mod:`jmvps.register` and the pose graph; the
full per-view pipeline (with the TSDF as model and re-integration) lives with the pipeline.

The model a view is tracked against is the last successfully registered view's depth (frame to
previous frame, as the paper evaluates: "each new camera pose is computed by registering the
shape to the last frame shape"); a failed view keeps its initial guess, is reported, and is
never used as a reference.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import NamedTuple, Optional

import numpy as np

from jmvps.register import RegistrationCode, TrackerConfig, make_reference, register_view

from ._graph import (PoseGraphConfig, PoseGraphEdges, incremental_pose_graph, make_edges, optimize_pose_graph,
                     precompile_optimize)
from ._pairs import PairConfig, pairwise_constraints, select_pairs

__all__ = ["SequenceConfig", "SequenceResult", "concat_edges", "track_sequence", "global_refinement"]


@dataclasses.dataclass(frozen=True)
class SequenceConfig:
    """Settings of :func:`track_sequence` / :func:`global_refinement`.

    Attributes:
        tracker: per-view registration policy.
        pairs: pair selection and pairwise registration for the pose graph.
        graph: pose-graph solver (``window`` etc. for the incremental mode).
        incremental: run the sliding-window pose graph after each view (IBA-like).
    """

    tracker: TrackerConfig = TrackerConfig()
    pairs: PairConfig = PairConfig()
    graph: PoseGraphConfig = PoseGraphConfig()
    incremental: bool = False


class SequenceResult(NamedTuple):
    """Poses of a registered sequence (host numpy).

    Attributes:
        T_world_cam: ``(N, 4, 4)`` float64 poses (world = the first view's given pose).
        codes: ``(N,)`` int :class:`jmvps.register.RegistrationCode` per view (view 0: SUCCESS).
        sources: per-view initialisation source (``"odometry"``, ``"previous"``, ``"features"``,
            ``"failed"``; view 0: ``"given"``).
        edges: pairwise constraints gathered (incremental mode or global refinement), or None.
    """

    T_world_cam: np.ndarray
    codes: np.ndarray
    sources: list
    edges: Optional[PoseGraphEdges]


def concat_edges(a: Optional[PoseGraphEdges], b: PoseGraphEdges) -> PoseGraphEdges:
    """The edges of ``a`` (None: none) followed by those of ``b``."""
    if a is None:
        return b
    return make_edges(
        np.concatenate([a.i, b.i]), np.concatenate([a.j, b.j]), np.concatenate([a.T_i_j, b.T_i_j]),
        np.concatenate([a.sqrt_information, b.sqrt_information]),
    )


def track_sequence(
    depths,
    K,
    *,
    T_world_first=None,
    nominal=None,
    images=None,
    masks=None,
    normals=None,
    config: SequenceConfig = SequenceConfig(),
) -> SequenceResult:
    """Registers views one after the other (online), optionally with the IBA-like window.

    Args:
        depths: ``(N, H, W)`` per-view depth (metres).
        K: ``(3, 3)`` intrinsics.
        T_world_first: ``(4, 4)`` pose of the first view (default: the first nominal pose, else
            the identity, i.e. world = first camera).
        nominal: optional ``(N, 4, 4)`` robot (odometry) poses.
        images: optional ``(N, H, W)`` median images for the feature fallback.
        masks: optional ``(N, H, W)`` bool masks for the features.
        normals: optional ``(N, H, W, 3)`` camera-frame normals (reference normals; else from depth).
        config: :class:`SequenceConfig`.

    Returns:
        :class:`SequenceResult`.
    """
    depths = np.asarray(depths, np.float32)
    n = len(depths)
    if T_world_first is None:
        T_world_first = np.eye(4) if nominal is None else np.asarray(nominal[0], np.float64)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[0] = T_world_first
    codes = np.zeros(n, int)
    sources = ["given"] + [""] * (n - 1)
    edges: Optional[PoseGraphEdges] = None
    last_good = 0
    ok_views = [0]
    for t in range(1, n):
        r = last_good
        ref = make_reference(depths[r], np.asarray(K, np.float32), T[r].astype(np.float32),
                             None if normals is None else np.asarray(normals[r], np.float32))
        out = register_view(
            depths[t], K, ref, T[r],
            T_world_prev_nominal=None if nominal is None else nominal[r],
            T_world_cur_nominal=None if nominal is None else nominal[t],
            image=None if images is None else images[t],
            mask=None if masks is None else masks[t],
            prev_image=None if images is None else images[r],
            prev_depth=depths[r],
            prev_mask=None if masks is None else masks[r],
            config=config.tracker,
        )
        T[t], codes[t], sources[t] = out.T_world_cam, out.code, out.source
        if out.code != int(RegistrationCode.SUCCESS):
            continue
        last_good = t
        ok_views.append(t)
        if config.incremental:
            good = np.asarray(ok_views)
            cand = select_pairs(T[good], config=config.pairs)
            cand = good[cand[cand[:, 1] == len(good) - 1]]
            new, _ = pairwise_constraints(depths, K, T, cand, normals=normals, config=config.pairs)
            if len(new.i):
                edges = concat_edges(edges, new)
                sub = incremental_pose_graph(T[: t + 1], edges, config=config.graph)
                T[: t + 1] = np.asarray(sub.T_world_cam, np.float64)
    return SequenceResult(T, codes, sources, edges)


def global_refinement(depths, K, T_world_cam, *, codes=None, normals=None, config: SequenceConfig = SequenceConfig(),
                      precompile: bool = False):
    """Offline multi-view correction (MVR-like, Pulli 1999): all overlapping pairs, one global solve.

    Args:
        depths: ``(N, H, W)`` per-view depth maps (metres).
        K: ``(3, 3)`` intrinsics.
        T_world_cam: ``(N, 4, 4)`` poses from tracking.
        codes: optional ``(N,)`` tracking codes; failed views are left out of the pairs.
        normals: optional ``(N, H, W, 3)`` normals.
        config: :class:`SequenceConfig`.
        precompile: compile the solve in a background thread while the pairs are registered
            (:func:`jmvps.posegraph.precompile_optimize`; worth it with a spare CPU core). The
            edges are padded to one per candidate pair either way, so the poses do not depend on it.

    Returns:
        ``(T_world_cam, edges, result)``: ``(N, 4, 4)`` corrected poses (view 0 fixed), the
        constraints used and the :class:`jmvps.posegraph.PoseGraphResult`.
    """
    T = np.asarray(T_world_cam, np.float64)
    good = np.arange(len(T)) if codes is None else np.nonzero(np.asarray(codes) == int(RegistrationCode.SUCCESS))[0]
    pairs = good[select_pairs(T[good], config=config.pairs)]
    # the solve is compiled for one edge per candidate pair (failed pairs padded with unused
    # edges), with `precompile` in a thread while the pairs are registered (2.7 s of the demo's
    # end stage, load 3)
    warm = None
    if precompile:
        warm = threading.Thread(target=_quietly, args=(precompile_optimize, len(T), len(pairs)),
                                kwargs=dict(fixed=(0,), config=config.graph), daemon=True)
        warm.start()
    try:
        edges, _ = pairwise_constraints(depths, K, T, pairs, normals=normals, config=config.pairs)
    finally:
        if warm is not None:
            warm.join()
    res = optimize_pose_graph(T, edges, fixed=(0,), config=config.graph, num_edges=len(pairs))
    return np.asarray(res.T_world_cam, np.float64), edges, res


def _quietly(fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, errors ignored (a warm-up that fails only costs the compile later)."""
    try:
        fn(*args, **kwargs)
    except Exception:  # noqa: BLE001
        pass
