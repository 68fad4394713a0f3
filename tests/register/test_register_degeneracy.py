"""Degeneracy-aware point-to-plane ICP (Zhang, Kaess & Singh, ICRA 2016): detection by the
normalised eigenvalues ``A x = lambda D x`` and solution remapping (no increment along the
degenerate directions, so the estimate keeps the initial guess there)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from tolerances import FD_EPS, FD_TOL, TOL

from jmvps import sim
from jmvps.geometry import look_at
from jmvps.register import IcpConfig, RegistrationCode, TrackerConfig, icp, make_reference, register_view
from jmvps.register._icp import _normalized_eigenvalues, _point_to_plane_system, _remap_metric, _remapped_step

H, W = 48, 64
K = np.array([[78.0, 0.0, 33.7], [0.0, 71.0, 22.4], [0.0, 0.0, 1.0]])  # fx != fy, cx != cy
CFG = IcpConfig(
    strides=(2, 1), iterations=(12, 8), max_distances=(0.02, 0.005), noise_bounds=(0.004, 0.001),
    min_correspondences=50, max_points=2048,
)
PLAIN = IcpConfig(**{**CFG.__dict__, "degeneracy_threshold": 0.0})
RADIUS = 0.04


def _rays():
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)


def _sphere_depth(T_world_cam):
    """Exact z-depth of the sphere of radius ``RADIUS`` at the world origin (ray-sphere, nearest hit)."""
    d = _rays() @ T_world_cam[:3, :3].T  # world-frame ray directions with unit camera z
    o = T_world_cam[:3, 3]
    a, b, c = np.sum(d * d, -1), 2 * d @ o, o @ o - RADIUS**2
    disc = b * b - 4 * a * c
    z = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where(disc > 0, z, 0.0).astype(np.float32)


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(deg)
    return scipy.linalg.expm(np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]))


def _angle(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def _centre_in_camera(T_world_cam):
    return np.linalg.inv(np.asarray(T_world_cam, np.float64))[:3, 3]  # the sphere centre is the world origin


@pytest.fixture(scope="module")
def sphere_scene():
    poses = [look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0.0, 0.0, 0.0]) for a in np.radians([0.0, 12.0])]
    depths = [_sphere_depth(T) for T in poses]
    assert all((d > 0).sum() > 1000 for d in depths)
    # initial guess: the true pose rotated by 3 deg about the sphere centre (unobservable), then
    # its camera centre shifted by 2.7 mm (observable)
    G = np.eye(4)
    G[:3, :3] = _rot([0.3, -0.5, 0.8], 3.0)
    init = G @ poses[1]
    init[:3, 3] += [0.002, -0.0015, 0.001]
    return poses, depths, init


def test_normalized_eigenvalues_match_a_generalised_eigenproblem_in_numpy():
    """``lambda`` of ``A x = lambda D x`` with ``A = sum w (n^T G)^T (n^T G)`` and
    ``D = sum w G^T G``, ``G = [I, -[Y]x (, Y - t)]``, against scipy (float64), rigid and sim(3)."""
    rng = np.random.default_rng(0)
    N = 300
    Y = rng.normal(size=(N, 3)) * [0.02, 0.015, 0.01] + [0.01, -0.005, 0.1]
    n = rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.2, 1.0, N)
    t = np.array([0.012, -0.004, 0.003])
    n_s = n + 0.3 * rng.normal(size=(N, 3))  # another surface's normals (the live ones)
    n_s /= np.linalg.norm(n_s, axis=1, keepdims=True)
    for with_scale, own in ((False, False), (True, False), (True, True)):
        m = n_s if own else n
        G = np.zeros((N, 3, 7 if with_scale else 6))
        G[:, :, :3] = np.eye(3)
        G[:, :, 3:6] = -np.cross(Y[:, :, None], np.eye(3)[None], axis=1)  # -[Y]x: column k is -Y x e_k
        if with_scale:
            G[:, :, 6] = Y - t
        J = np.einsum("ni,nij->nj", m, G)
        A = np.einsum("n,ni,nj->ij", w, J, J)
        D = np.einsum("n,nki,nkj->ij", w, G, G)
        ref = scipy.linalg.eigh(A, D, eigvals_only=True)
        Yj, nj = jnp.asarray(Y.T, jnp.float32), jnp.asarray(n.T, jnp.float32)
        out = _point_to_plane_system(Yj, nj, jnp.zeros_like(Yj), jnp.asarray(w, jnp.float32),
                                     jnp.asarray(t, jnp.float32) if with_scale else None, Y=Yj,
                                     n_s=jnp.asarray(n_s.T, jnp.float32) if own else None)
        A_s, D_j = out[3], out[4]
        np.testing.assert_allclose(np.asarray(A_s), A, rtol=1e-4, atol=1e-6 * np.abs(A).max())
        np.testing.assert_allclose(np.asarray(D_j), D, rtol=1e-4, atol=1e-6 * np.abs(D).max())
        lam = np.asarray(_normalized_eigenvalues(A_s, D_j))
        assert np.all(lam > -1e-6) and np.all(lam < 1 + 1e-5)
        np.testing.assert_allclose(lam, ref, rtol=2e-3, atol=1e-5)


def test_remapped_step_matches_a_null_space_solve_and_has_gradients(x64):
    """The remapped step is ``-Z (Z^T A Z)^-1 Z^T g`` with ``Z`` spanning ``{xi : x_k^T P xi = 0}``
    for the degenerate eigenvectors ``x_k`` (numpy), and its gradient in ``(A, g)`` equals
    central finite differences (float64)."""
    rng = np.random.default_rng(1)
    Q = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    D = Q @ np.diag([3.0, 2.0, 1.5, 1.0, 0.8, 0.5]) @ Q.T
    L = np.linalg.cholesky(D)
    V = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    A_s = L @ V @ np.diag([1e-6, 2e-6, 0.02, 0.1, 0.3, 0.5]) @ V.T @ L.T  # two degenerate directions
    A = A_s + 1e-3 * D
    g = rng.normal(size=6)
    t = np.array([0.01, 0.02, -0.03])
    P = np.asarray(_remap_metric(jnp.asarray(t), 0.23, jnp.asarray(D)))
    xi, n_deg = _remapped_step(jnp.asarray(A), jnp.asarray(g), jnp.asarray(A_s), jnp.asarray(D), jnp.asarray(P), 1e-4)
    assert int(n_deg) == 2
    lam, X = scipy.linalg.eigh(A_s, D)
    Z = scipy.linalg.null_space(X[:, :2].T @ P)
    ref = -Z @ np.linalg.solve(Z.T @ A @ Z, Z.T @ g)
    np.testing.assert_allclose(np.asarray(xi), ref, **TOL[np.float64])
    # no degenerate direction: the plain Gauss-Newton step
    xi0, n0 = _remapped_step(jnp.asarray(A), jnp.asarray(g), jnp.asarray(A_s), jnp.asarray(D), jnp.asarray(P), 1e-7)
    assert int(n0) == 0
    np.testing.assert_allclose(np.asarray(xi0), -np.linalg.solve(A, g), **TOL[np.float64])

    f = lambda A_, g_: jnp.sum(jnp.sin(_remapped_step(A_, g_, jnp.asarray(A_s), jnp.asarray(D), jnp.asarray(P), 1e-4)[0]))
    gA, gg = jax.grad(f, argnums=(0, 1))(jnp.asarray(A), jnp.asarray(g))
    fd_g = np.array([(f(A, g + FD_EPS * e) - f(A, g - FD_EPS * e)) / (2 * FD_EPS) for e in np.eye(6)])
    np.testing.assert_allclose(np.asarray(gg), fd_g, **FD_TOL)
    E = np.zeros((6, 6))
    E[1, 4] = E[4, 1] = 1.0
    fd_A = (f(A + FD_EPS * E, g) - f(A - FD_EPS * E, g)) / (2 * FD_EPS)
    np.testing.assert_allclose(float(jnp.sum(gA * E)), float(fd_A), **FD_TOL)


def test_sphere_keeps_the_rotation_about_its_centre_and_recovers_the_translation(sphere_scene):
    (T0, T1), (D0, D1), init = sphere_scene
    K32 = K.astype(np.float32)
    ref = make_reference(D0, K32, T0.astype(np.float32))
    c_true = _centre_in_camera(T1)
    rot0 = _angle(init[:3, :3].T @ T1[:3, :3])  # 3 deg about the centre plus the shift's share
    # A large lever: the remapping keeps the camera rotation exactly at the initial guess.
    stiff = IcpConfig(**{**CFG.__dict__, "remap_lever": 100.0})
    res = icp(D1, K32, ref, init.astype(np.float32), config=stiff)
    T = np.asarray(res.T_world_cam, np.float64)
    assert int(res.code) == RegistrationCode.SUCCESS and int(res.degenerate_dims) == 3
    assert float(res.min_eigenvalue) < 1e-4
    assert np.linalg.norm(_centre_in_camera(T) - c_true) < 5e-5  # 2.7 mm off at the start
    assert _angle(T[:3, :3].T @ init[:3, :3]) < 0.03  # measured 0.011: the directions come from depth normals
    # The default lever (odometry precision 2 mm : 0.5 deg) moves the rotation a little to undo
    # the 2.7 mm shift; plain ICP slides along the degenerate directions (measured 1.7 deg).
    res = icp(D1, K32, ref, init.astype(np.float32), config=CFG)
    T = np.asarray(res.T_world_cam, np.float64)
    assert int(res.code) == RegistrationCode.SUCCESS and int(res.degenerate_dims) == 3
    assert np.linalg.norm(_centre_in_camera(T) - c_true) < 5e-5
    assert _angle(T[:3, :3].T @ init[:3, :3]) < 0.3
    assert abs(_angle(T[:3, :3].T @ T1[:3, :3]) - rot0) < 0.3
    plain = icp(D1, K32, ref, init.astype(np.float32), config=PLAIN)
    assert np.linalg.norm(_centre_in_camera(plain.T_world_cam) - c_true) < 5e-5
    assert _angle(np.asarray(plain.T_world_cam, np.float64)[:3, :3].T @ init[:3, :3]) > 1.0
    assert int(plain.degenerate_dims) == 0  # not counted with the remapping off


def test_sphere_with_scale_and_through_register_view(sphere_scene):
    """sim(3): the scale is observable on a sphere (its radius); the tracker reports the count."""
    (T0, T1), (D0, D1), init = sphere_scene
    ref = make_reference(D0, K.astype(np.float32), T0.astype(np.float32))
    cfg = IcpConfig(**{**CFG.__dict__, "estimate_scale": True, "remap_lever": 100.0})
    res = icp(D1 * 1.03, K.astype(np.float32), ref, init.astype(np.float32), config=cfg)
    assert int(res.code) == RegistrationCode.SUCCESS and int(res.degenerate_dims) == 3
    np.testing.assert_allclose(float(res.scale), 1 / 1.03, rtol=3e-3)
    T = np.asarray(res.T_world_cam, np.float64)
    assert np.linalg.norm(_centre_in_camera(T) - _centre_in_camera(T1)) < 2e-4
    assert _angle(T[:3, :3].T @ init[:3, :3]) < 0.03  # measured 0.011: the directions come from depth normals
    # with live normals (exact here) the live surface is the one tested
    X = D1[..., None] * _rays()
    normals = X - _centre_in_camera(T1)
    normals = np.where(D1[..., None] > 0, normals / np.linalg.norm(normals, axis=-1, keepdims=True), 0.0)
    out = register_view(D1, K, ref, T0, T_world_prev_nominal=T0, T_world_cur_nominal=init, normals=normals,
                        config=TrackerConfig(icp=CFG, use_features=False))
    assert out.code == RegistrationCode.SUCCESS and out.degenerate_dims == 3 and out.min_eigenvalue < 1e-5
    assert np.linalg.norm(_centre_in_camera(out.T_world_cam) - _centre_in_camera(T1)) < 5e-5


def test_tilted_plane_has_three_degenerate_dims_and_keeps_the_in_plane_guess():
    """A plane: in-plane translation and rotation about its normal are degenerate. Starting off
    in all six directions, the distance to the plane and its tilt are recovered, while the camera
    centre's in-plane position and the rotation about the normal stay at the initial guess."""
    n_plane = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])  # faces the camera
    d0 = -0.1  # plane n . X = d0 in the reference (= true live) camera frame
    depth = (d0 / (_rays() @ n_plane)).astype(np.float32)
    ref = make_reference(depth, K.astype(np.float32), np.eye(4, dtype=np.float32))
    init = np.eye(4)
    init[:3, :3] = _rot([0.2, 1.0, -0.4], 1.5)
    init[:3, 3] = [0.002, -0.001, 0.0015]
    res = icp(depth, K.astype(np.float32), ref, init.astype(np.float32), config=CFG)
    T = np.asarray(res.T_world_cam, np.float64)
    assert int(res.code) == RegistrationCode.SUCCESS and int(res.degenerate_dims) == 3
    # live points land on the plane: distance and normal recovered
    Xw = (depth[..., None] * _rays()).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    assert np.abs(Xw @ n_plane - d0).max() < 2e-5
    # in-plane camera centre and the rotation about the normal: unchanged from the guess
    in_plane = np.eye(3) - np.outer(n_plane, n_plane)
    np.testing.assert_allclose(in_plane @ T[:3, 3], in_plane @ init[:3, 3], atol=2e-5)
    dR = T[:3, :3] @ init[:3, :3].T
    w = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    assert abs(w @ n_plane) < 2e-4 and np.linalg.norm(w) > np.radians(0.5)
    # more degenerate directions than allowed: the view fails
    strict = IcpConfig(**{**CFG.__dict__, "max_degenerate_dims": 2})
    assert int(icp(depth, K.astype(np.float32), ref, init.astype(np.float32), config=strict).code) == RegistrationCode.DEGENERATE


def test_sculpture_is_not_degenerate_and_registers_as_before():
    """The default object: no degenerate direction, and the same pose as with the remapping off."""
    mesh = sim.make_object("sculpture", seed=0, radius=RADIUS, subdivisions=4)
    poses = [look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.03], [0.0, 0.0, 0.0]) for a in np.radians([0.0, 12.0])]
    depths = []
    for T in poses:
        d = _rays().reshape(-1, 3) @ T[:3, :3].T
        loc, idx, _ = mesh.ray.intersects_location(np.broadcast_to(T[:3, 3], d.shape), d / np.linalg.norm(d, axis=1, keepdims=True), multiple_hits=False)
        z = np.zeros(H * W)
        z[idx] = ((loc - T[:3, 3]) @ T[:3, :3])[:, 2]
        depths.append(z.reshape(H, W).astype(np.float32))
    ref = make_reference(depths[0], K.astype(np.float32), poses[0].astype(np.float32))
    init = poses[1].copy()
    init[:3, :3] = _rot([1.0, 0.4, -0.3], 2.0) @ init[:3, :3]
    init[:3, 3] += [0.002, 0.003, -0.001]
    new = icp(depths[1], K.astype(np.float32), ref, init.astype(np.float32), config=CFG)
    old = icp(depths[1], K.astype(np.float32), ref, init.astype(np.float32), config=PLAIN)
    assert int(new.code) == RegistrationCode.SUCCESS and int(new.degenerate_dims) == 0
    assert float(new.min_eigenvalue) > 1e-3
    # the plain step is taken (the system is summed with the extra rows: float32 rounding only)
    np.testing.assert_allclose(np.asarray(new.T_world_cam), np.asarray(old.T_world_cam), **TOL[np.float32])
    T = np.asarray(new.T_world_cam, np.float64)
    assert _angle(T[:3, :3].T @ poses[1][:3, :3]) < 0.15 and np.linalg.norm(T[:3, 3] - poses[1][:3, 3]) < 2e-4


def test_config_checks():
    with pytest.raises(ValueError, match="degeneracy_threshold"):
        IcpConfig(degeneracy_threshold=1.5)
    with pytest.raises(ValueError, match="remap_lever"):
        IcpConfig(remap_lever=0.0)
