import dataclasses

import numpy as np
import pytest
import trimesh
from tolerances import TOL

from jmvps.geometry import look_at
from jmvps.register import (
    IcpConfig,
    RegistrationCode,
    TrackerConfig,
    icp,
    make_reference,
    predict_pose,
    register_view,
    track,
)

H, W = 48, 64
K = np.array([[78.0, 0.0, 33.7], [0.0, 71.0, 22.4], [0.0, 0.0, 1.0]])  # fx != fy, cx != cy
CFG = IcpConfig(
    strides=(2, 1), iterations=(12, 8), max_distances=(0.02, 0.005), noise_bounds=(0.004, 0.001),
    min_correspondences=50, max_points=2048,
)


def _object():
    """A bumpy, asymmetric blob of radius ~4 cm (no rotational symmetry)."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v = mesh.vertices
    r = 0.035 + 0.004 * np.sin(3 * v[:, 0] + 1) * np.cos(2 * v[:, 1]) + 0.003 * v[:, 2] ** 3 + 0.002 * np.sin(5 * v[:, 1])
    return trimesh.Trimesh(v * r[:, None], mesh.faces)


def _render_depth(mesh, T_world_cam):
    """Plain z-depth ray cast (one ray through each pixel centre)."""
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1).reshape(-1, 3)
    d = rays @ T_world_cam[:3, :3].T
    o = np.broadcast_to(T_world_cam[:3, 3], d.shape)
    loc, idx, _ = mesh.ray.intersects_location(o, d / np.linalg.norm(d, axis=1, keepdims=True), multiple_hits=False)
    depth = np.zeros(H * W)
    depth[idx] = ((loc - T_world_cam[:3, 3]) @ T_world_cam[:3, :3])[:, 2]
    return depth.reshape(H, W).astype(np.float32)


def _perturb(T, rot_deg, trans_m, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=3)
    a *= np.radians(rot_deg) / np.linalg.norm(a)
    th = np.linalg.norm(a)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / th
    D = np.eye(4)
    D[:3, :3] = np.eye(3) + np.sin(th) * A + (1 - np.cos(th)) * A @ A
    t = rng.normal(size=3)
    D[:3, 3] = t / np.linalg.norm(t) * trans_m
    return T @ D


def _err(T_est, T_true):
    E = np.linalg.inv(T_true) @ np.asarray(T_est, np.float64)
    R = E[:3, :3]
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return np.degrees(np.arctan2(s, (np.trace(R) - 1) / 2)), np.linalg.norm(E[:3, 3])


@pytest.fixture(scope="module")
def scene():
    mesh = _object()
    poses = [look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0.0, 0.0, 0.0]) for a in np.radians([0.0, 12.0])]
    depths = [_render_depth(mesh, T) for T in poses]
    assert all((d > 0).sum() > 500 for d in depths)
    return mesh, poses, depths


_track = track


def test_track_recovers_pose_and_does_not_recompile(scene):
    _, (T0, T1), (D0, D1) = scene
    ref = make_reference(D0, K.astype(np.float32), T0.astype(np.float32))
    init = _perturb(T1, 2.0, 0.004, seed=1)
    res = _track(D1, K.astype(np.float32), ref, init.astype(np.float32), config=CFG)
    rot, trans = _err(res.T_world_cam, T1)
    rot0, trans0 = _err(init, T1)
    assert int(res.code) == RegistrationCode.SUCCESS
    assert rot < 0.15 and trans < 2e-4, (rot, trans, rot0, trans0)
    np.testing.assert_allclose(
        np.asarray(res.T_world_cam), T0 @ np.asarray(res.T_ref_cam, np.float64), atol=1e-5
    )
    assert res.information.shape == (6, 6) and float(res.inlier_ratio) > 0.5
    size = track._cache_size()
    res2 = _track(D1 * 1.0, K.astype(np.float32), ref, _perturb(T1, 1.0, 0.002, 2).astype(np.float32), config=CFG)
    assert track._cache_size() == size
    assert int(res2.code) == RegistrationCode.SUCCESS


def test_point_to_point_fixed_point_and_progress(scene):
    _, (T0, T1), (D0, D1) = scene
    ref = make_reference(D0, K, T0)
    cfg = IcpConfig(**{**CFG.__dict__, "metric": "point_to_point"})
    res = _track(D1, K.astype(np.float32), ref, T1.astype(np.float32), config=cfg)
    assert int(res.code) == RegistrationCode.SUCCESS
    rot, trans = _err(res.T_world_cam, T1)
    assert rot < 0.1 and trans < 2e-4


def test_asymmetric_intrinsics_matter(scene):
    # Registering with transposed intrinsics (fx<->fy, cx<->cy) must not reproduce the result.
    _, (T0, T1), (D0, D1) = scene
    K_bad = np.array([[K[1, 1], 0, K[1, 2]], [0, K[0, 0], K[0, 2]], [0, 0, 1]], np.float32)
    good = _track(D1, K.astype(np.float32), make_reference(D0, K, T0), T1.astype(np.float32), config=CFG)
    bad = icp(D1, K_bad, make_reference(D0, K_bad, T0), T1.astype(np.float32), config=CFG)
    assert _err(good.T_world_cam, T1)[1] < 2e-4
    assert int(bad.code) != RegistrationCode.SUCCESS or _err(bad.T_world_cam, T1)[1] > 5e-4


def test_failed_frame_returns_code_and_initial_guess(scene):
    mesh, (T0, T1), (D0, D1) = scene
    ref = make_reference(D0, K, T0)
    rng = np.random.default_rng(3)
    garbage = np.where(D1 > 0, rng.uniform(0.05, 0.15, D1.shape), 0.0).astype(np.float32)
    init = _perturb(T1, 1.0, 0.002, 4).astype(np.float32)
    res = _track(garbage, K.astype(np.float32), ref, init, config=CFG)
    assert int(res.code) != RegistrationCode.SUCCESS
    np.testing.assert_array_equal(np.asarray(res.T_world_cam), init)
    # A pose jump beyond the configured bound is rejected even if ICP converged.
    strict = IcpConfig(**{**CFG.__dict__, "max_rotation_jump": 1e-4})
    res = _track(D1, K.astype(np.float32), ref, init, config=strict)
    assert int(res.code) == RegistrationCode.POSE_JUMP
    np.testing.assert_array_equal(np.asarray(res.T_world_cam), init)


def test_nan_and_empty_depth_give_codes_not_nan(scene):
    _, (T0, T1), (D0, D1) = scene
    ref = make_reference(D0, K, T0)
    init = T1.astype(np.float32)
    res = _track(np.full_like(D1, np.nan), K.astype(np.float32), ref, init, config=CFG)
    assert int(res.code) == RegistrationCode.NO_VALID_DEPTH
    np.testing.assert_array_equal(np.asarray(res.T_world_cam), init)
    empty_ref = make_reference(np.zeros_like(D0), K, T0)
    res = _track(D1, K.astype(np.float32), empty_ref, init, config=CFG)
    assert int(res.code) == RegistrationCode.NO_VALID_DEPTH
    assert np.all(np.isfinite(res.T_world_cam))
    # Partly NaN depth is simply ignored.
    D_nan = D1.copy()
    D_nan[:, : W // 4] = np.nan
    res = _track(D_nan, K.astype(np.float32), ref, init, config=CFG)
    assert int(res.code) == RegistrationCode.SUCCESS and _err(res.T_world_cam, T1)[1] < 3e-4


def test_planar_scene_is_degenerate():
    # A fronto-parallel plane leaves in-plane translation and rotation about z unobservable:
    # with the solution remapping (default) they are counted and kept at the initial guess; with
    # it off (degeneracy_threshold=0) the ill-conditioned view fails.
    depth = np.full((H, W), 0.1, np.float32)
    T = np.eye(4, dtype=np.float32)
    res = _track(depth, K.astype(np.float32), make_reference(depth, K, T), T, config=CFG)
    assert int(res.code) == RegistrationCode.SUCCESS and int(res.degenerate_dims) == 3
    np.testing.assert_allclose(np.asarray(res.T_world_cam), T, atol=1e-6)
    plain = IcpConfig(**{**CFG.__dict__, "degeneracy_threshold": 0.0})
    res = _track(depth, K.astype(np.float32), make_reference(depth, K, T), T, config=plain)
    assert int(res.code) == RegistrationCode.DEGENERATE
    np.testing.assert_array_equal(np.asarray(res.T_world_cam), T)


def test_predict_pose_from_odometry():
    T_prev = _perturb(np.eye(4), 10.0, 0.05, 5)
    nom_prev, nom_cur = _perturb(np.eye(4), 5.0, 0.02, 6), _perturb(np.eye(4), 7.0, 0.03, 7)
    T, source = predict_pose(T_prev, nom_prev, nom_cur)
    assert source == "odometry"
    np.testing.assert_allclose(np.linalg.inv(T_prev) @ T, np.linalg.inv(nom_prev) @ nom_cur, atol=1e-12)
    T, source = predict_pose(T_prev)
    assert source == "previous"
    np.testing.assert_array_equal(T, T_prev)


def test_register_view_uses_odometry_and_reports_failure(scene):
    _, (T0, T1), (D0, D1) = scene
    ref = make_reference(D0, K, T0)
    cfg = TrackerConfig(icp=CFG, use_features=False)
    nominal1 = _perturb(T1, 1.0, 0.003, 8)
    out = register_view(D1, K, ref, T0, T_world_prev_nominal=T0, T_world_cur_nominal=nominal1, config=cfg)
    assert out.code == RegistrationCode.SUCCESS and out.source == "odometry"
    assert _err(out.T_world_cam, T1)[1] < 2e-4
    out = register_view(np.zeros_like(D1), K, ref, T0, T_world_prev_nominal=T0, T_world_cur_nominal=nominal1, config=cfg)
    assert out.code == RegistrationCode.NO_VALID_DEPTH and out.source == "failed"
    np.testing.assert_allclose(out.T_world_cam, nominal1, atol=1e-12)


def test_shape_errors(scene):
    _, (T0, _), (D0, _) = scene
    ref = make_reference(D0, K, T0)
    with pytest.raises(ValueError, match="must match"):
        icp(D0[:-1], K, ref, T0, config=CFG)
    with pytest.raises(ValueError, match="one entry per level"):
        IcpConfig(strides=(2, 1), iterations=(3,))


def test_similarity_icp_recovers_the_scale_of_the_live_depth(scene):
    """A live depth known only up to scale (x1.04): sim(3) ICP finds 1/1.04 and the true pose;
    rigid ICP cannot (it trades the scale for a shift along the optical axis)."""
    _, (T0, T1), (D0, D1) = scene
    ref = make_reference(D0, K.astype(np.float32), T0.astype(np.float32))
    init = _perturb(T1, 1.0, 0.002, seed=3).astype(np.float32)
    cfg = IcpConfig(**{**CFG.__dict__, "estimate_scale": True})
    res = _track(D1 * 1.04, K.astype(np.float32), ref, init, config=cfg)
    assert int(res.code) == RegistrationCode.SUCCESS
    np.testing.assert_allclose(float(res.scale), 1 / 1.04, rtol=2.5e-3)
    rot, trans = _err(res.T_world_cam, T1)
    assert rot < 0.15 and trans < 3e-4, (rot, trans)
    rigid = _track(D1 * 1.04, K.astype(np.float32), ref, init, config=CFG)
    assert float(rigid.scale) == 1.0
    assert _err(rigid.T_world_cam, T1)[1] > 5 * trans
    # exact depth: the scale stays 1 (up to the bias of the bilinear reference lookup on this
    # 64x48 image, measured 1.6e-3, the same in both cases)
    same = _track(D1, K.astype(np.float32), ref, init, config=cfg)
    np.testing.assert_allclose(float(same.scale), 1.0, atol=2.5e-3)
    np.testing.assert_allclose(float(res.scale) * 1.04, float(same.scale), rtol=2e-4)
    with pytest.raises(ValueError, match="estimate_scale"):
        IcpConfig(metric="point_to_point", estimate_scale=True)


def test_correspondences_on_a_plane_with_holes_match_a_direct_evaluation():
    """At the true pose, on a tilted plane with missing reference pixels, the projective
    association must keep exactly the live points whose bilinear cell has four valid corners,
    give a zero point-to-plane residual (an interpolated point of a plane lies on it), and the
    information matrix must be ``sum J^T J`` with ``J = [n, X x n]`` (numpy, float64)."""
    n_plane = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])  # faces the camera
    d0 = -0.1  # plane n . X = d0 in the reference camera frame (about 10 cm away)
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    t = np.array([0.00037, -0.00021, 0.0004])  # live camera centre in the reference frame (sub-pixel shift)
    ref_depth = d0 / (rays @ n_plane)
    ref_depth[np.random.default_rng(0).uniform(size=(H, W)) < 0.08] = 0.0  # holes
    live_depth = (d0 - n_plane @ t) / (rays @ n_plane)
    T_ref_cam = np.eye(4)
    T_ref_cam[:3, 3] = t
    ref = make_reference(ref_depth.astype(np.float32), K.astype(np.float32), np.eye(4, dtype=np.float32),
                         normals=np.broadcast_to(n_plane, (H, W, 3)).astype(np.float32))
    cfg = IcpConfig(strides=(1,), iterations=(0,), max_distances=(0.01,), noise_bounds=(0.001,),
                    max_points=H * W, min_correspondences=10)
    res = icp(live_depth.astype(np.float32), K.astype(np.float32), ref, T_ref_cam.astype(np.float32), config=cfg)

    X = (live_depth[..., None] * rays).reshape(-1, 3) + t  # live points in the reference frame
    uu = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
    vv = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    u0, v0 = np.floor(uu).astype(int), np.floor(vv).astype(int)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 <= W - 2) & (v0 <= H - 2)
    u0, v0 = np.clip(u0, 0, W - 2), np.clip(v0, 0, H - 2)
    corners = np.stack([ref_depth[v0, u0], ref_depth[v0, u0 + 1], ref_depth[v0 + 1, u0], ref_depth[v0 + 1, u0 + 1]], -1)
    ok = inside & np.all(corners > 0, -1) & (np.ptp(corners, -1) <= cfg.depth_discontinuity)
    assert 0.5 * H * W < ok.sum() < H * W  # the holes matter
    assert int(res.num_correspondences) == ok.sum()
    assert float(res.rmse) < 1e-6 and float(res.inlier_ratio) == pytest.approx(ok.sum() / (H * W))
    J = np.concatenate([np.broadcast_to(n_plane, X.shape), np.cross(X, n_plane)], -1)[ok]
    np.testing.assert_allclose(np.asarray(res.information, np.float64), J.T @ J,
                               **TOL[np.float32])


def test_pose_jump_gate_against_the_odometry(scene):
    """The pipeline's odometry gate (``max_rotation_jump`` 3 deg): odometry 4 deg off makes ICP
    correct more than the gate allows, so the view is a POSE_JUMP and keeps the prediction; the
    library's loose default accepts the same correction."""
    from jmvps.register import pose_jump_exceeded

    _, (T0, T1), (D0, D1) = scene
    ref = make_reference(D0, K, T0)
    nominal1 = _perturb(T1, 4.0, 0.002, 9)
    assert _err(nominal1, T1)[0] > 3.5
    loose = TrackerConfig(icp=CFG, use_features=False)
    out = register_view(D1, K, ref, T0, T_world_prev_nominal=T0, T_world_cur_nominal=nominal1, config=loose)
    assert out.code == RegistrationCode.SUCCESS and _err(out.T_world_cam, T1)[0] < 0.2
    tight = TrackerConfig(icp=dataclasses.replace(CFG, max_rotation_jump=np.radians(3.0), max_translation_jump=0.01),
                          use_features=False)
    out = register_view(D1, K, ref, T0, T_world_prev_nominal=T0, T_world_cur_nominal=nominal1, config=tight)
    assert out.code == RegistrationCode.POSE_JUMP and out.source == "failed"
    np.testing.assert_allclose(out.T_world_cam, nominal1, atol=1e-12)
    # the host-side check (used for the feature fallback) against a plain computation
    for rot, move in ((2.9, 0.0), (3.1, 0.0), (0.0, 0.0099), (0.0, 0.0101)):
        T = np.eye(4)
        c, s = np.cos(np.radians(rot)), np.sin(np.radians(rot))
        T[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        T[:3, 3] = [move, 0.0, 0.0]
        want = rot > 3.0 or move > 0.01
        assert pose_jump_exceeded(T1, T1 @ T, tight.icp) == want, (rot, move)
    assert pose_jump_exceeded(T1, np.full((4, 4), np.nan), tight.icp)
