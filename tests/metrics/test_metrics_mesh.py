"""Mesh metrics (F-score, Chamfer-L1, visibility) against brute-force references."""

import numpy as np
import pytest
import trimesh

from jmvps.geometry import look_at, pixel_rays
from jmvps.metrics import mesh_metrics, point_metrics, visible_points


def _brute(pred, gt, tau_mm, seen):
    d = np.linalg.norm(pred[:, None] - gt[None], axis=-1) * 1e3  # (N, M) mm
    acc = d.min(1)
    comp = d[:, seen].min(0)
    p, r = np.mean(acc < tau_mm), np.mean(comp < tau_mm)
    f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return p, r, f, 0.5 * (acc.mean() + comp.mean())


def test_point_metrics_match_brute_force():
    rng = np.random.default_rng(0)
    gt = rng.uniform(-0.01, 0.01, (400, 3))
    pred = gt[:300] + rng.normal(0, 0.0004, (300, 3))
    seen = rng.random(400) < 0.7
    m = point_metrics(pred, gt, tau_mm=0.5, gt_visible=seen)
    p, r, f, cd = _brute(pred, gt, 0.5, seen)
    assert 0.05 < p < 0.95 and 0.05 < r < 0.95  # the threshold splits both sets
    np.testing.assert_allclose([m.precision, m.recall, m.fscore, m.chamfer_l1_mm], [p, r, f, cd], rtol=1e-12)
    assert m.num_gt == seen.sum()


def test_identical_meshes_score_one_and_offsets_score_the_offset():
    sphere = trimesh.creation.icosphere(4, radius=0.01)
    m = mesh_metrics(sphere, sphere, num_samples=50000)
    assert m.fscore > 0.99 and m.chamfer_l1_mm < 0.1  # only the sampling floor
    bigger = trimesh.creation.icosphere(4, radius=0.011)  # 1 mm away everywhere
    m = mesh_metrics(bigger, sphere, num_samples=50000)
    assert m.fscore == 0.0 and 0.95 < m.chamfer_l1_mm < 1.3


def test_visible_points_match_a_ray_cast():
    sphere = trimesh.creation.icosphere(4, radius=0.03)
    K = np.array([[70.0, 0, 27.3], [0, 61.0, 21.8], [0, 0, 1]])
    H, W = 44, 56
    T = look_at([0.1, 0.0, 0.0], [0, 0, 0])
    rays = (np.asarray(pixel_rays(K, H, W)) @ T[:3, :3].T).reshape(-1, 3)
    o = np.broadcast_to(T[:3, 3], rays.shape)
    loc, idx, _ = sphere.ray.intersects_location(o, rays / np.linalg.norm(rays, axis=1, keepdims=True),
                                                 multiple_hits=False)
    depth = np.zeros(H * W)
    depth[idx] = (loc - T[:3, 3]) @ T[:3, 2]
    depth = depth.reshape(1, H, W)
    pts = trimesh.sample.sample_surface(sphere, 5000, seed=1)[0]
    seen = visible_points(pts, depth, None, K, T[None], tolerance=3e-3)  # pixels are 1.4 mm here
    front = pts[:, 0] > 0.02  # well inside the visible cap (the rim is grazing)
    back = pts[:, 0] < 0
    assert seen[front].mean() > 0.97
    assert not seen[back].any()
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        visible_points(pts[:, :2], depth, None, K, T[None])


def test_icp_refinement_undoes_a_small_rigid_offset():
    """jmvps.pipeline._report.icp_refined (the report's ICP-refined alignment): a non-symmetric
    procedural object moved by 0.4 deg and 0.5 mm (mean vertex offset 0.54 mm) comes back to a
    mean 0.075 mm (measured; point-to-point ICP on surface samples), and the returned transform
    is the one applied."""
    from jmvps import sim
    from jmvps.geometry import se3_exp
    from jmvps.pipeline._report import icp_refined

    gt = sim.make_object("sculpture", seed=1, subdivisions=4)
    xi = np.array([0.0003, -0.0004, 0.0001, 0.004, -0.005, 0.003])  # (v metres, w radians)
    T = np.asarray(se3_exp(xi), np.float64)
    moved = gt.copy()
    moved.apply_transform(T)
    back, T_icp = icp_refined(moved, gt)
    err = np.linalg.norm(np.asarray(back.vertices) - np.asarray(gt.vertices), axis=1)
    assert np.linalg.norm(np.asarray(moved.vertices) - np.asarray(gt.vertices), axis=1).mean() > 3e-4
    assert err.mean() < 1e-4 and err.max() < 1.5e-4, (err.mean(), err.max())
    np.testing.assert_allclose(np.asarray(back.vertices), np.asarray(moved.vertices) @ T_icp[:3, :3].T + T_icp[:3, 3], atol=1e-12)
