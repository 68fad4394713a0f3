"""TSDF integration: sparse = dense reference, block activation, truncation, weight cap, bad input."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import tsdf
from jmvps.geometry import look_at, pixel_rays

BOUNDS = np.array([[-0.05, -0.04, -0.045], [0.05, 0.05, 0.05]])  # cube of side 0.1 m around it


def _volume(resolution=64, **kw):
    return tsdf.init(BOUNDS, resolution, **kw)


def _wavy_depth(K, H, W, T_world_cam, seed=0, invalid_fraction=0.15):
    """Depth of a wavy surface ~0.01 m in front of the origin, with invalid pixels of every kind."""
    rng = np.random.default_rng(seed)
    rays = np.asarray(pixel_rays(K, H, W))
    C = T_world_cam[:3, 3]
    dist = np.linalg.norm(C)
    base = dist - 0.01
    wave = 0.004 * np.sin(rays[..., 0] * 9.0) * np.cos(rays[..., 1] * 7.0) + rng.normal(0, 0.0005, (H, W))
    depth = (base + wave).astype(np.float32)
    bad = rng.random((H, W)) < invalid_fraction
    kinds = rng.integers(0, 4, (H, W))
    depth[bad & (kinds == 0)] = np.nan
    depth[bad & (kinds == 1)] = np.inf
    depth[bad & (kinds == 2)] = -0.05
    depth[bad & (kinds == 3)] = 0.0
    mask = rng.random((H, W)) > 0.05
    return depth, mask


def _dense_reference(state, frames, active_per_frame, with_min_distance=False):
    """Plain Curless & Levoy over every voxel of the dense grid (float64), restricted per frame to
    the voxels of that frame's active blocks; returns dense (R,R,R) tsdf, weight, and a mask of
    voxels whose outcome float32 may decide differently (pixel-rounding or truncation ties), and
    with ``with_min_distance`` also the smallest |sdf| / mu of the samples (1 where none)."""
    cfg = state.config
    R, B = cfg.resolution, cfg.block_size
    vs = float(state.voxel_size)
    mu = cfg.truncation_voxels * vs
    origin = np.asarray(state.origin, np.float64)
    g = np.stack(np.meshgrid(*(np.arange(R),) * 3, indexing="ij"), -1).reshape(-1, 3)
    x = origin + (g + 0.5) * vs
    block_id = ((g[:, 0] // B) * cfg.grid_blocks + g[:, 1] // B) * cfg.grid_blocks + g[:, 2] // B
    V = np.ones(len(g))
    Wt = np.zeros(len(g))
    M = np.ones(len(g))
    tie = np.zeros(len(g), bool)
    for (depth, mask, K, T, w), active in zip(frames, active_per_frame):
        K = np.asarray(K, np.float64)
        H, W_ = depth.shape
        Xc = (x - T[:3, 3]) @ T[:3, :3]
        z = Xc[:, 2]
        ok = np.isin(block_id, list(active)) & (z > 1e-6)
        zs = np.where(ok, z, 1.0)
        uf = K[0, 0] * Xc[:, 0] / zs + K[0, 2] + 0.5
        vf = K[1, 1] * Xc[:, 1] / zs + K[1, 2] + 0.5
        tie |= ok & (np.minimum(np.abs(uf - np.round(uf)), np.abs(vf - np.round(vf))) < 1e-3)
        u, v = np.floor(uf).astype(int), np.floor(vf).astype(int)
        ok &= (u >= 0) & (u < W_) & (v >= 0) & (v < H)
        u, v = np.where(ok, u, 0), np.where(ok, v, 0)
        d = depth[v, u]
        ok &= np.isfinite(d) & (d > 0) & mask[v, u]
        sdf = np.where(ok, d - z, -np.inf)
        tie |= ok & (np.abs(sdf + mu) < 1e-6)
        ok &= sdf > -mu
        val = np.where(ok, np.minimum(sdf / mu, 1.0), 0.0)
        wi = np.full(len(g), float(w)) if np.ndim(w) == 0 else w[v, u]
        wi = np.where(ok, wi, 0.0)
        total = Wt + wi
        V = np.where(ok, (Wt * V + wi * val) / np.where(ok, total, 1.0), V)
        Wt = np.where(ok, np.minimum(total, cfg.max_weight), Wt)
        M = np.where(ok, np.minimum(M, np.abs(val)), M)
    out = V.reshape(R, R, R), Wt.reshape(R, R, R), tie.reshape(R, R, R)
    return out + (M.reshape(R, R, R),) if with_min_distance else out


def _to_dense(state, channel=None):
    """Dense (R,R,R) tsdf and weight of a sparse volume (unallocated: tsdf 1, weight 0), or of
    one pool channel (unallocated: 1)."""
    cfg = state.config
    R, B, G = cfg.resolution, cfg.block_size, cfg.grid_blocks
    n = int(state.num_blocks)
    coords = np.asarray(state.block_coords)[:n]
    if channel is not None:
        X = np.ones((R, R, R))
        for (bx, by, bz), xb in zip(coords, np.asarray(state.voxels)[:n, channel].reshape(n, B, B, B)):
            X[bx * B:(bx + 1) * B, by * B:(by + 1) * B, bz * B:(bz + 1) * B] = xb
        return X
    V = np.ones((R, R, R))
    Wt = np.zeros((R, R, R))
    t = np.asarray(state.tsdf)[:n].reshape(n, B, B, B)
    w = np.asarray(state.weight)[:n].reshape(n, B, B, B)
    for (bx, by, bz), tb, wb in zip(coords, t, w):
        V[bx * B:(bx + 1) * B, by * B:(by + 1) * B, bz * B:(bz + 1) * B] = tb
        Wt[bx * B:(bx + 1) * B, by * B:(by + 1) * B, bz * B:(bz + 1) * B] = wb
    return V, Wt


def _camera(asym_camera, angle, height=0.01):
    K, H, W = asym_camera
    T = look_at([0.1 * np.cos(angle), 0.1 * np.sin(angle), height], [0.0, 0.0, 0.0])
    return np.asarray(K), H, W, T


@jax.jit
def _jit_step(state, depth, mask, K, T):
    return tsdf.integrate(state, depth, mask, K, T)


def _active_set(state, depth, mask, K, T):
    ids, count, _ = tsdf.active_blocks(state, depth, mask, K, T)
    ids = np.asarray(ids)
    return set(ids[ids >= 0].tolist()), int(count)


@pytest.mark.parametrize("chunk_blocks, block_size", [(128, 8), (3, 8), (7, 4)])
def test_sparse_equals_dense_reference_on_random_depths(asym_camera, chunk_blocks, block_size):
    # chunk_blocks=3: a frame's ~20-40 active blocks run through many iterations of the chunk
    # loop (its look-ahead carry and the padded tail); 128: one chunk; 4^3 blocks: ~8x more.
    state = _volume(32, chunk_blocks=chunk_blocks, block_size=block_size)
    frames, actives = [], []
    for k, angle in enumerate([0.0, 0.35, 0.7]):
        K, H, W, T = _camera(asym_camera, angle)
        depth, mask = _wavy_depth(K, H, W, T, seed=k)
        weight = 1.0 if k != 1 else np.random.default_rng(5).uniform(0.2, 2.0, (H, W)).astype(np.float32)
        active, _ = _active_set(state, depth, mask, K, T)
        actives.append(active)
        frames.append((depth, mask, K, T, weight))
        state = tsdf.integrate(state, depth, mask, K, T, weight=weight)
        assert int(state.status) == 0
    V_ref, W_ref, tie = _dense_reference(state, frames, actives)
    V, Wt = _to_dense(state)
    assert W_ref.sum() > 100  # the frames do touch the volume
    assert tie.mean() < 0.01
    np.testing.assert_allclose(Wt[~tie], W_ref[~tie], rtol=1e-5, atol=1e-6)
    observed = (W_ref > 0) & ~tie
    np.testing.assert_allclose(V[observed], V_ref[observed], rtol=1e-4, atol=2e-5)


def test_min_distance_equals_the_dense_reference_and_changes_nothing_else(asym_camera):
    """track_min_distance keeps the smallest |sdf| / mu of each voxel's samples (the plain
    reference's), and leaves the TSDF, the weights and the fused attributes bit-identical."""
    states = {flag: _volume(32, chunk_blocks=5, track_min_distance=flag, fuse_normals=True) for flag in (False, True)}
    frames, actives = [], []
    for k, angle in enumerate([0.0, 0.35, 0.7]):
        K, H, W, T = _camera(asym_camera, angle)
        depth, mask = _wavy_depth(K, H, W, T, seed=k)
        normals = np.broadcast_to(np.array([0.0, 0.6, -0.8], np.float32), (H, W, 3))
        actives.append(_active_set(states[True], depth, mask, K, T)[0])
        frames.append((depth, mask, K, T, 1.0))
        states = {f: tsdf.integrate(s, depth, mask, K, T, normals=normals) for f, s in states.items()}
    plain, tracked = states[False], states[True]
    assert plain.min_distance is None and tracked.min_distance is not None
    F = plain.config.num_channels
    assert tracked.config.num_channels == F + 1 and tracked.config.min_distance_channel == F
    np.testing.assert_array_equal(np.asarray(tracked.voxels)[:, :F], np.asarray(plain.voxels))
    _, W_ref, tie, M_ref = _dense_reference(tracked, frames, actives, with_min_distance=True)
    M = _to_dense(tracked, tracked.config.min_distance_channel)
    observed = (W_ref > 0) & ~tie
    assert observed.sum() > 100 and np.sum(M_ref[observed] < 0.1) > 20
    np.testing.assert_allclose(M[~tie], M_ref[~tie], rtol=1e-4, atol=2e-5)
    assert np.all(M[W_ref == 0] == 1.0)
    # render's voxel reads use the pool's channel stride: the same samples either way
    points = np.random.default_rng(3).uniform(-0.02, 0.02, (500, 3)).astype(np.float32)
    a, b = tsdf.sample_tsdf(plain, points), tsdf.sample_tsdf(tracked, points)
    assert np.sum(np.asarray(a[2])) > 20
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


@pytest.mark.parametrize("truncation, block_size", [(4.0, 8), (7.0, 8), (4.0, 4)])
def test_active_blocks_are_the_blocks_crossed_by_the_truncation_segments(asym_camera, truncation, block_size):
    # 8^3 blocks, truncation 7 voxels: segments of 1.75 blocks, some spanning 3 blocks along an
    # axis (the second crossings, computed only when a frame has such pixels; here 2 blocks only
    # they reach); 4: none. 4^3 blocks, truncation 4: segments of 2 blocks, second and third
    # crossings (max_crossings follows 4).
    from jmvps.tsdf._integrate import _band_candidates, max_crossings

    state = _volume(64, truncation_voxels=truncation, block_size=block_size)
    assert max_crossings(state.config) == {(4.0, 8): 2, (7.0, 8): 3, (4.0, 4): 4}[truncation, block_size]
    K, H, W, T = _camera(asym_camera, 0.0 if truncation > 4 else 0.4)
    depth, mask = _wavy_depth(K, H, W, T, seed=3)
    active, count = _active_set(state, depth, mask, K, T)
    d = np.where(mask & np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    _, _, needs, coarse = _band_candidates(state, jnp.asarray(d), jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32))
    assert bool(needs[0]) == (truncation > 4 or block_size == 4)
    assert not bool(coarse)
    # Brute force: march each valid pixel's centre-ray segment [d - mu, d + mu] finely.
    cfg = state.config
    mu = cfg.truncation_voxels * float(state.voxel_size)
    block_m = cfg.block_size * float(state.voxel_size)
    rays = np.asarray(pixel_rays(K, H, W)) @ T[:3, :3].T
    valid = np.isfinite(depth) & (depth > 0) & mask
    G = cfg.grid_blocks
    expected = set()
    for s in np.linspace(-1.0, 1.0, 801):
        z = depth[valid] + s * mu
        p = T[:3, 3] + z[:, None] * rays[valid]
        b = np.floor((p - np.asarray(state.origin)) / block_m).astype(int)
        inside = np.all((b >= 0) & (b < G), 1) & (z > 0)
        b = b[inside]
        expected.update(((b[:, 0] * G + b[:, 1]) * G + b[:, 2]).tolist())
    assert count == len(active)
    assert expected <= active
    assert len(active - expected) <= 0.01 * len(active)  # only corners clipped between samples


def test_active_blocks_cover_the_band_of_a_fronto_parallel_plane():
    """Every voxel within the truncation band of a plane facing the camera is integrated."""
    state = _volume(64)
    K = np.array([[60.0, 0, 23.5], [0, 55.0, 17.5], [0, 0, 1]])
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = np.full((36, 48), 0.1, np.float32)
    state = tsdf.integrate(state, depth, np.ones_like(depth, bool), K, T)
    V, Wt = _to_dense(state)
    vs = float(state.voxel_size)
    mu = state.config.truncation_voxels * vs
    g = np.arange(64)
    zc = np.asarray(state.origin)[2] + (g + 0.5) * vs  # world z of voxel centres
    sdf = zc - 0.0  # camera at z=0.1 looking down -z: sdf = d - (0.1 - z_world) = z_world
    centre = slice(28, 36)  # voxels well inside the frustum
    band = np.abs(sdf) < mu - 1e-6
    for k in np.nonzero(band)[0]:
        assert np.all(Wt[centre, centre, k] == 1.0)
        np.testing.assert_allclose(V[centre, centre, k], sdf[k] / mu, atol=2e-5)


def test_truncation_and_weight_cap():
    state = _volume(64, max_weight=3.0)
    K = np.array([[60.0, 0, 23.5], [0, 55.0, 17.5], [0, 0, 1]])
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    mask = np.ones((36, 48), bool)
    vs = float(state.voxel_size)
    mu = state.config.truncation_voxels * vs
    zc = np.asarray(state.origin)[2] + (np.arange(64) + 0.5) * vs
    c = slice(28, 36)
    # Two frames at different depths and weights: running average (Curless & Levoy).
    d1, d2, w1, w2 = 0.1, 0.1 + 0.5 * vs, 1.0, 2.0
    state = tsdf.integrate(state, np.full((36, 48), d1, np.float32), mask, K, T, weight=w1)
    state = tsdf.integrate(state, np.full((36, 48), d2, np.float32), mask, K, T, weight=w2)
    V, Wt = _to_dense(state)
    s1 = d1 - (0.1 - zc)
    s2 = d2 - (0.1 - zc)
    for k in range(64):
        both = (s1[k] > -mu) and (s2[k] > -mu)
        if not both or not np.all(Wt[c, c, k] > 0):
            continue
        expect = (w1 * min(s1[k] / mu, 1.0) + w2 * min(s2[k] / mu, 1.0)) / (w1 + w2)
        np.testing.assert_allclose(V[c, c, k], expect, atol=2e-5)
        np.testing.assert_allclose(Wt[c, c, k], min(w1 + w2, 3.0))
    # Behind the band (sdf <= -mu) nothing is written; in front, values are truncated to +1.
    behind = (s1 <= -mu - 1e-6) & (s2 <= -mu - 1e-6)
    assert behind.sum() > 5
    assert np.all(Wt[c, c][:, :, behind] == 0)
    front = (s1 > mu) & (s2 > mu)
    assert np.all(V[c, c][:, :, front & (Wt[30, 30] > 0)] == 1.0)
    # The cap holds over many frames.
    for _ in range(3):
        state = tsdf.integrate(state, np.full((36, 48), d1, np.float32), mask, K, T)
    assert float(jnp.max(state.weight)) == 3.0


def test_no_recompilation_on_second_integrate(asym_camera):
    from jmvps.tsdf import _integrate

    state = _volume(32)
    K, H, W, T = _camera(asym_camera, 0.0)
    depth, mask = _wavy_depth(K, H, W, T, seed=1)
    state = tsdf.integrate(state, depth, mask, K, T)
    size = _integrate._integrate_jit._cache_size()
    K2, _, _, T2 = _camera(asym_camera, 0.5)
    depth2, mask2 = _wavy_depth(K2, H, W, T2, seed=2)
    state = tsdf.integrate(state, depth2, mask2, K2, T2)
    assert _integrate._integrate_jit._cache_size() == size


def test_integrate_inside_jit_and_donation(asym_camera):
    K, H, W, T = _camera(asym_camera, 0.2)
    depth, mask = _wavy_depth(K, H, W, T, seed=4)
    a = tsdf.integrate(_volume(32), depth, mask, K, T)
    b = _jit_step(_volume(32), jnp.asarray(depth), jnp.asarray(mask), jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32))
    np.testing.assert_array_equal(np.asarray(a.voxels), np.asarray(b.voxels))
    old = _volume(32)
    new = tsdf.integrate(old, depth, mask, K, T)
    assert old.voxels.is_deleted() and not new.voxels.is_deleted()  # updated in place


def test_bad_depth_pixels_are_ignored(asym_camera):
    K, H, W, T = _camera(asym_camera, 0.3)
    depth, mask = _wavy_depth(K, H, W, T, seed=6, invalid_fraction=0.3)
    bad = ~(np.isfinite(depth) & (depth > 0))
    assert bad.sum() > 50
    a = tsdf.integrate(_volume(32), depth, mask, K, T)
    clean = np.where(bad, 0.0, depth).astype(np.float32)
    b = tsdf.integrate(_volume(32), clean, mask & ~bad, K, T)
    assert np.all(np.isfinite(np.asarray(a.voxels)))
    np.testing.assert_array_equal(np.asarray(a.voxels), np.asarray(b.voxels))
    np.testing.assert_array_equal(np.asarray(a.block_index), np.asarray(b.block_index))


@pytest.mark.parametrize("kind", ["nan", "scaled", "reflection", "last_row"])
def test_bad_pose_is_rejected_and_volume_unchanged(asym_camera, kind):
    K, H, W, T = _camera(asym_camera, 0.1)
    depth, mask = _wavy_depth(K, H, W, T, seed=7)
    state = tsdf.integrate(_volume(32), depth, mask, K, T)
    before = np.asarray(state.voxels).copy()
    bad = T.copy()
    if kind == "nan":
        bad[0, 3] = np.nan
    elif kind == "scaled":
        bad[:3, :3] *= 1.1
    elif kind == "reflection":
        bad[:3, 0] *= -1
    else:
        bad[3, 0] = 0.5
    with pytest.raises(ValueError, match="T_world_cam"):
        tsdf.integrate(state, depth, mask, K, bad)
    np.testing.assert_array_equal(np.asarray(state.voxels), before)  # not donated, not changed
    # Inside jit the pose cannot be checked on the host: nothing is integrated, a code is set.
    out = _jit_step(state, jnp.asarray(depth), jnp.asarray(mask), jnp.asarray(K, jnp.float32), jnp.asarray(bad, jnp.float32))
    assert int(out.status) & tsdf.STATUS_BAD_POSE
    np.testing.assert_array_equal(np.asarray(out.voxels), before)
    assert "rigid" in tsdf.status_message(int(out.status))


def test_depth_outside_the_volume_changes_nothing(asym_camera):
    K, H, W, T = _camera(asym_camera, 0.0)
    far = np.full((H, W), 5.0, np.float32)  # 5 m away: far behind the 0.1 m volume
    state = _volume(32)
    before = np.asarray(state.voxels).copy()
    state = tsdf.integrate(state, far, np.ones((H, W), bool), K, T)
    assert int(state.num_blocks) == 0 and int(state.status) == 0
    np.testing.assert_array_equal(np.asarray(state.voxels), before)


def test_block_pool_overflow_is_reported(asym_camera):
    K, H, W, T = _camera(asym_camera, 0.0)
    depth, mask = _wavy_depth(K, H, W, T, seed=8)
    state = _volume(32, block_capacity=4)
    with pytest.warns(RuntimeWarning, match="pool is full"):
        state = tsdf.integrate(state, depth, mask, K, T)
    assert int(state.num_blocks) == 4
    assert int(state.num_dropped) > 0
    assert int(state.status) & tsdf.STATUS_POOL_FULL
    with pytest.raises(RuntimeError, match="pool is full"):
        tsdf.integrate(state, depth, mask, K, T, on_error="raise")


def test_shape_errors_name_the_shapes(asym_camera):
    K, H, W, T = _camera(asym_camera, 0.0)
    state = _volume(32)
    with pytest.raises(ValueError, match=r"mask must have shape \(36, 52\)"):
        tsdf.integrate(state, np.ones((H, W), np.float32), np.ones((H, W + 1), bool), K, T)
    with pytest.raises(ValueError, match="weight"):
        tsdf.integrate(state, np.ones((H, W), np.float32), np.ones((H, W), bool), K, T, weight=np.ones(3))
    with pytest.raises(ValueError, match="multiple of block_size"):
        tsdf.init(BOUNDS, 60)


@pytest.mark.parametrize("chunk_blocks", [128, 5])
def test_fused_attributes_are_weighted_averages_in_the_band(chunk_blocks):
    state = _volume(64, fuse_normals=True, colour_channels=3, chunk_blocks=chunk_blocks)
    K = np.array([[60.0, 0, 23.5], [0, 55.0, 17.5], [0, 0, 1]])
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = np.full((36, 48), 0.1, np.float32)
    mask = np.ones_like(depth, bool)
    n_cam = np.broadcast_to(np.array([0.0, 0.0, -1.0], np.float32), (36, 48, 3))
    c1 = np.broadcast_to(np.array([0.2, 0.4, 0.6], np.float32), (36, 48, 3))
    c2 = np.broadcast_to(np.array([0.8, 0.4, 0.0], np.float32), (36, 48, 3))
    state = tsdf.integrate(state, depth, mask, K, T, normals=n_cam, colours=c1, weight=1.0)
    state = tsdf.integrate(state, depth, mask, K, T, normals=n_cam, colours=c2, weight=3.0)
    aw = np.asarray(state.attr_weight)
    band = aw > 0
    assert band.sum() > 100
    colour = np.asarray(state.colour)[band]
    np.testing.assert_allclose(colour, np.broadcast_to([0.65, 0.4, 0.15], colour.shape), atol=1e-5)
    # camera -z looks down the world -z axis; its -z_cam normal is world +z
    normal = np.asarray(state.normal)[band]
    np.testing.assert_allclose(normal, np.broadcast_to([0.0, 0.0, 1.0], normal.shape), atol=1e-5)
    # attributes only inside the band |sdf| < mu, the TSDF weight also in front of it
    assert np.sum(np.asarray(state.weight) > 0) > band.sum()
    with pytest.raises(ValueError, match="normals"):
        tsdf.integrate(state, depth, mask, K, T, colours=c1)


def test_bounds_from_depth_contains_the_object(asym_camera):
    K, H, W = asym_camera
    K = np.asarray(K)
    T = look_at([0.0, -0.1, 0.0], [0.0, 0.0, 0.0])
    rays = np.asarray(pixel_rays(K, H, W)) @ T[:3, :3].T
    # analytic sphere of radius 0.03 at the origin
    o = T[:3, 3]
    b = rays @ o
    a = np.sum(rays**2, -1)
    disc = b**2 - a * (o @ o - 0.03**2)
    depth = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    bounds = tsdf.bounds_from_depth(depth, depth > 0, K, T, margin=0.1)
    assert np.all(bounds[0] <= -0.0) and np.all(bounds[1] >= 0.0)
    assert bounds[1][1] >= 0.02  # the back of the sphere, seen from -y, is inside
    with pytest.raises(ValueError, match="valid depth"):
        tsdf.bounds_from_depth(np.zeros((H, W)), np.ones((H, W), bool), K)


def test_touch_stride_activates_a_subset(asym_camera):
    K, H, W, T = _camera(asym_camera, 0.4)
    depth, mask = _wavy_depth(K, H, W, T, seed=9)
    full, _ = _active_set(_volume(64), depth, mask, K, T)
    strided, _ = _active_set(_volume(64, touch_stride=4), depth, mask, K, T)
    # stride 4 = the full rule applied to every 4th row and column only
    sub = np.zeros_like(mask)
    sub[::4, ::4] = mask[::4, ::4]
    expected, _ = _active_set(_volume(64), depth, sub, K, T)
    assert strided == expected and strided < full


@pytest.mark.parametrize("n, size, p", [(4096, 512, 0.05), (4096, 64, 0.5), (100, 128, 0.3), (96, 96, 1.0), (64, 16, 0.0)])
def test_compact_lists_the_true_entries_in_order(n, size, p):
    from jmvps.tsdf._integrate import _compact

    flags = np.random.default_rng(n + size).random(n) < p
    expected = np.full(size, -1)
    first = np.flatnonzero(flags)[:size]  # more True entries than size: the first size of them
    expected[:len(first)] = first
    ids, count = jax.jit(_compact, static_argnums=1)(jnp.asarray(flags), size)
    np.testing.assert_array_equal(np.asarray(ids), expected)
    assert int(count) == int(flags.sum())
