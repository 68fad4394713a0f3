"""Pairwise constraints between overlapping views for the pose graph (paper Appendix C(ii):
"MVR leverages pairwise alignments between overlapping views as constraints").

Pairs are the temporal neighbours plus loop closures: views whose optical axes are within
``max_view_angle`` and whose camera centres are within ``max_center_distance`` (a frustum-overlap
proxy for a rig circling an object). Each pair is registered with the frame-to-model ICP of
:mod:`jmvps.register` (view ``i`` as reference), initialised from the current poses.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from jmvps.register import IcpConfig, RegistrationCode, make_reference, track

from ._graph import isotropic_sqrt_information, make_edges

__all__ = ["PairConfig", "select_pairs", "pairwise_constraints"]


@dataclasses.dataclass(frozen=True)
class PairConfig:
    """Which views to pair and how to weight their constraints.

    Attributes:
        neighbours: pair each view with the next ``neighbours`` views.
        max_view_angle: loop-closure gate on the angle between optical axes (radians).
        max_center_distance: loop-closure gate on camera-centre distance (metres).
        icp: ICP settings for pairwise registration.
        information: ``"icp"`` (the point-to-plane ``J^T J / sigma^2`` of the registration) or
            ``"isotropic"`` (:func:`jmvps.posegraph.isotropic_sqrt_information`).
        sigma: point-to-plane noise (metres) scaling the ``"icp"`` information; also the
            translation sigma of ``"isotropic"`` (rotation sigma = ``sigma / 0.1 m``).
        max_information_points: ``"icp"`` information is scaled down as if from at most this many
            points (registration errors are correlated; keeps edges from being over-confident).
        max_degenerate_dims: pairs whose registration has more degenerate directions
            (:attr:`jmvps.register.IcpResult.degenerate_dims`) are dropped like failed ones
            (code ``DEGENERATE``). The graph has no prior: along an edge's unconstrained
            directions it moves the poses to absorb sub-millimetre inconsistencies of the
            constrained ones (rotating about slightly different centres). Measured on a 6-view
            64-px sphere capture with degeneracy-aware ICP: the incremental graph rotated views
            by up to 7 deg, the global graph by 2.7-3.7 deg (a pose prior at 10x the odometry
            precision still 0.7-1.7 deg); dropping the pairs leaves the tracked poses.
        live_normals: also pass view ``j``'s normals to the ICP as live normals (its normal gate
            and degeneracy test, as the pipeline's model rounds do); off by default. With ``icp``
            equal to those rounds' settings the pairs then reuse their compiled program.
    """

    neighbours: int = 2
    max_view_angle: float = 0.61
    max_center_distance: float = 0.06
    icp: IcpConfig = IcpConfig()
    information: Literal["icp", "isotropic"] = "icp"
    sigma: float = 1e-4
    max_information_points: int = 1000
    max_degenerate_dims: int = 0
    live_normals: bool = False


def select_pairs(T_world_cam, *, config: PairConfig = PairConfig()) -> np.ndarray:
    """Overlapping view pairs: temporal neighbours and loop closures.

    Args:
        T_world_cam: ``(N, 4, 4)`` current pose estimates.
        config: :class:`PairConfig`.

    Returns:
        ``(P, 2)`` int array of pairs ``(i, j)`` with ``i < j``, sorted.
    """
    T = np.asarray(T_world_cam, np.float64)
    n = len(T)
    z = T[:, :3, 2]
    c = T[:, :3, 3]
    pairs = set()
    for i in range(n):
        for j in range(i + 1, n):
            if j - i <= config.neighbours:
                pairs.add((i, j))
                continue
            ang = np.arccos(np.clip(z[i] @ z[j], -1.0, 1.0))
            if ang <= config.max_view_angle and np.linalg.norm(c[i] - c[j]) <= config.max_center_distance:
                pairs.add((i, j))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def pairwise_constraints(depths, K, T_world_cam, pairs, *, normals=None, config: PairConfig = PairConfig()):
    """Registers each pair ``(i, j)`` (view ``j`` to view ``i``) into pose-graph edges.

    Failed registrations (non-zero :class:`jmvps.register.RegistrationCode`) and degenerate ones
    (``PairConfig.max_degenerate_dims``) are dropped.

    Args:
        depths: ``(N, H, W)`` per-view depth maps (metres).
        K: ``(3, 3)`` intrinsics.
        T_world_cam: ``(N, 4, 4)`` current poses (initial guesses of the pairs).
        pairs: ``(P, 2)`` from :func:`select_pairs`.
        normals: optional ``(N, H, W, 3)`` camera-frame normals for the references.
        config: :class:`PairConfig`.

    Returns:
        ``(edges, codes)``: :class:`PoseGraphEdges` of the successful pairs and ``(P,)`` int codes.
    """
    depths = np.asarray(depths, np.float32)
    T = np.asarray(T_world_cam, np.float64)
    K32 = np.asarray(K, np.float32)
    ii, jj, Ts, Ls, codes = [], [], [], [], []
    for i, j in np.asarray(pairs).reshape(-1, 2):
        ref = make_reference(depths[i], K32, T[i].astype(np.float32), None if normals is None else np.asarray(normals[i], np.float32))
        live = None if normals is None or not config.live_normals else np.asarray(normals[j], np.float32)
        res = track(depths[j], K32, ref, T[j].astype(np.float32), config=config.icp, normals=live)
        code = int(res.code)
        if code == int(RegistrationCode.SUCCESS) and int(res.degenerate_dims) > config.max_degenerate_dims:
            code = int(RegistrationCode.DEGENERATE)
        codes.append(code)
        if code != int(RegistrationCode.SUCCESS):
            continue
        ii.append(i)
        jj.append(j)
        Ts.append(np.asarray(res.T_ref_cam, np.float64))
        if config.information == "icp":
            A = np.asarray(res.information, np.float64)
            count = max(int(res.num_correspondences), 1)
            A = A * min(1.0, config.max_information_points / count) / config.sigma**2
            A = A + 1e-9 * np.trace(A) * np.eye(6)
            Ls.append(np.linalg.cholesky(A).T)
        else:
            Ls.append(isotropic_sqrt_information(config.sigma, config.sigma / 0.1))
    if not ii:
        return make_edges(np.zeros(0), np.zeros(0), np.zeros((0, 4, 4)), np.zeros((0, 6, 6))), np.asarray(codes, int)
    return make_edges(ii, jj, np.stack(Ts), np.stack(Ls)), np.asarray(codes, int)
