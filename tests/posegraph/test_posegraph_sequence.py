import numpy as np
import pytest
import trimesh

from jmvps.geometry import look_at
from jmvps.metrics import pose_errors
from jmvps.posegraph import PairConfig, SequenceConfig, global_refinement, pairwise_constraints, select_pairs, track_sequence
from jmvps.register import IcpConfig, RegistrationCode, TrackerConfig

H, W = 48, 64
K = np.array([[78.0, 0.0, 33.7], [0.0, 71.0, 22.4], [0.0, 0.0, 1.0]])
ICP = IcpConfig(
    strides=(2, 1), iterations=(12, 8), max_distances=(0.02, 0.005), noise_bounds=(0.004, 0.001),
    min_correspondences=50, max_points=2048,
)
N = 6


def _object():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v = mesh.vertices
    r = 0.035 + 0.004 * np.sin(3 * v[:, 0] + 1) * np.cos(2 * v[:, 1]) + 0.003 * v[:, 2] ** 3 + 0.002 * np.sin(5 * v[:, 1])
    return trimesh.Trimesh(v * r[:, None], mesh.faces)


def _render_depth(mesh, T):
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1).reshape(-1, 3)
    d = rays @ T[:3, :3].T
    loc, idx, _ = mesh.ray.intersects_location(np.broadcast_to(T[:3, 3], d.shape), d / np.linalg.norm(d, axis=1, keepdims=True), multiple_hits=False)
    depth = np.zeros(H * W)
    depth[idx] = ((loc - T[:3, 3]) @ T[:3, :3])[:, 2]
    return depth.reshape(H, W).astype(np.float32)


def _odometry(T, rot, trans, seed):
    """Noisy nominal poses: true relative motions perturbed on the right, chained."""
    rng = np.random.default_rng(seed)
    out = [T[0]]
    for k in range(1, len(T)):
        a = rng.normal(size=3) * rot
        th = np.linalg.norm(a)
        A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / th
        D = np.eye(4)
        D[:3, :3] = np.eye(3) + np.sin(th) * A + (1 - np.cos(th)) * A @ A
        D[:3, 3] = rng.normal(size=3) * trans
        out.append(out[-1] @ np.linalg.inv(T[k - 1]) @ T[k] @ D)
    return np.stack(out)


@pytest.fixture(scope="module")
def sequence():
    mesh = _object()
    gt = np.stack([look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0, 0, 0]) for a in np.radians(12.0 * np.arange(N))])
    return gt, np.stack([_render_depth(mesh, T) for T in gt])


def test_tracking_and_global_refinement(sequence):
    gt, depths = sequence
    nominal = _odometry(gt, np.radians(1.0), 0.003, 0)
    cfg = SequenceConfig(tracker=TrackerConfig(icp=ICP, use_features=False), pairs=PairConfig(icp=ICP))
    out = track_sequence(depths, K, nominal=nominal, config=cfg)
    assert np.all(out.codes == RegistrationCode.SUCCESS) and out.sources[1:] == ["odometry"] * (N - 1)
    # World = the first (exact) pose; on a 60-degree arc a centre-only alignment is ill-posed.
    e_odo, e_trk = pose_errors(nominal, gt, mode="none"), pose_errors(out.T_world_cam, gt, mode="none")
    assert e_trk.translation.max() < 0.2 * e_odo.translation.max()
    assert e_trk.translation.max() < 5e-4 and np.degrees(e_trk.rotation.max()) < 0.25
    T_mvr, edges, res = global_refinement(depths, K, out.T_world_cam, codes=out.codes, config=cfg)
    assert len(edges.i) >= N - 1 and float(res.cost_final) <= float(res.cost_initial)
    e_mvr = pose_errors(T_mvr, gt, mode="none")
    assert e_mvr.translation.max() <= e_trk.translation.max() and e_mvr.rotation.max() <= e_trk.rotation.max()
    np.testing.assert_allclose(T_mvr[0], out.T_world_cam[0], atol=1e-6)
    # compiling the solve in a background thread while the pairs register changes nothing
    T_pre, edges_pre, _ = global_refinement(depths, K, out.T_world_cam, codes=out.codes, config=cfg, precompile=True)
    np.testing.assert_array_equal(T_pre, T_mvr)
    np.testing.assert_array_equal(edges_pre.i, edges.i)


def test_failed_view_is_reported_and_skipped(sequence):
    gt, depths = sequence
    bad = depths.copy()
    bad[2] = np.where(bad[2] > 0, np.random.default_rng(1).uniform(0.05, 0.15, bad[2].shape), 0.0)
    nominal = _odometry(gt, np.radians(0.5), 0.002, 1)
    cfg = SequenceConfig(tracker=TrackerConfig(icp=ICP, use_features=False), pairs=PairConfig(icp=ICP), incremental=True)
    out = track_sequence(bad, K, nominal=nominal, config=cfg)
    assert out.codes[2] != RegistrationCode.SUCCESS and out.sources[2] == "failed"
    assert np.all(np.isfinite(out.T_world_cam))
    assert np.all(out.codes[[1, 3, 4, 5]] == RegistrationCode.SUCCESS)  # view 3 tracks against view 1
    assert 2 not in set(out.edges.i.tolist()) | set(out.edges.j.tolist())
    e = pose_errors(np.delete(out.T_world_cam, 2, 0), np.delete(gt, 2, 0), mode="none")
    assert e.translation.max() < 5e-4


def test_pairwise_constraints_measure_relative_poses(sequence):
    gt, depths = sequence
    pairs = select_pairs(gt, config=PairConfig(neighbours=2))
    edges, codes = pairwise_constraints(depths, K, gt, pairs, config=PairConfig(icp=ICP))
    assert np.all(codes == RegistrationCode.SUCCESS) and len(edges.i) == len(pairs)
    for i, j, T_ij in zip(edges.i, edges.j, edges.T_i_j):
        E = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ T_ij
        assert np.linalg.norm(E[:3, 3]) < 5e-4  # 48x64 pixels: ~0.6 mm footprint at 10 cm
        assert np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))) < 0.25
    L = np.asarray(edges.sqrt_information)
    assert np.all(np.isfinite(L)) and np.all(np.abs(np.tril(L[0], -1)) < 1e-12 * np.abs(L[0]).max())
    # with live normals (the pipeline's model rounds pass photometric ones; here from the depth)
    from jmvps.geometry import depth_to_normals

    normals = np.stack([np.asarray(depth_to_normals(d, K)[0]) for d in depths])
    live, codes = pairwise_constraints(depths, K, gt, pairs, normals=normals, config=PairConfig(icp=ICP, live_normals=True))
    assert np.all(codes == RegistrationCode.SUCCESS) and len(live.i) == len(pairs)
    for i, j, T_ij in zip(live.i, live.j, live.T_i_j):
        E = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ T_ij
        assert np.linalg.norm(E[:3, 3]) < 5e-4
