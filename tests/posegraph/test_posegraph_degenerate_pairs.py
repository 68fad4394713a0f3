"""Pairs whose registration is degenerate (a sphere: rotations about its centre) are not edges."""

import numpy as np

from jmvps.geometry import look_at
from jmvps.posegraph import PairConfig, pairwise_constraints
from jmvps.register import IcpConfig, RegistrationCode

H, W = 48, 64
K = np.array([[78.0, 0.0, 33.7], [0.0, 71.0, 22.4], [0.0, 0.0, 1.0]])
ICP = IcpConfig(
    strides=(2, 1), iterations=(12, 8), max_distances=(0.02, 0.005), noise_bounds=(0.004, 0.001),
    min_correspondences=50, max_points=2048,
)


def _sphere_depth(T, radius=0.04):
    """Exact z-depth of a sphere at the world origin (ray-sphere intersection)."""
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    d = rays @ T[:3, :3].T
    o = T[:3, 3]
    a, b, c = np.sum(d * d, -1), 2 * d @ o, o @ o - radius**2
    disc = b * b - 4 * a * c
    return np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0).astype(np.float32)


def test_degenerate_pairs_are_dropped_unless_allowed():
    T = np.stack([look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0, 0, 0]) for a in np.radians([0.0, 12.0])])
    depths = np.stack([_sphere_depth(P) for P in T])
    edges, codes = pairwise_constraints(depths, K, T, np.array([[0, 1]]), config=PairConfig(icp=ICP))
    assert len(edges.i) == 0 and codes.tolist() == [int(RegistrationCode.DEGENERATE)]
    edges, codes = pairwise_constraints(depths, K, T, np.array([[0, 1]]), config=PairConfig(icp=ICP, max_degenerate_dims=3))
    assert len(edges.i) == 1 and codes.tolist() == [int(RegistrationCode.SUCCESS)]
    np.testing.assert_allclose(np.asarray(edges.T_i_j[0]), np.linalg.inv(T[0]) @ T[1], atol=1e-4)
