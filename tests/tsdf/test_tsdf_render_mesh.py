"""TSDF ray casting and mesh extraction against an analytic sphere."""

import numpy as np
import pytest
import trimesh

from jmvps import tsdf
from jmvps.geometry import look_at, pixel_rays

RADIUS = 0.03
BOUNDS = np.array([[-0.04] * 3, [0.04] * 3])


def _sphere_depth(K, H, W, T_world_cam):
    """Analytic z-depth and camera-frame normals of the sphere (radius RADIUS at the origin)."""
    rays_c = np.asarray(pixel_rays(K, H, W), np.float64)
    rays = rays_c @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    a = np.sum(rays**2, -1)
    b = rays @ o
    disc = b**2 - a * (o @ o - RADIUS**2)
    hit = disc > 0
    z = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    p = o + z[..., None] * rays
    n_world = p / RADIUS
    n_cam = np.where(hit[..., None], n_world @ T_world_cam[:3, :3], 0.0)
    return z.astype(np.float32), hit, n_cam


def _poses(n=8, height=0.03, dist=0.1):
    poses = [look_at([dist * np.cos(a), dist * np.sin(a), height * (-1) ** k], [0, 0, 0])
             for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]
    poses.append(look_at([0.0, 0.0, dist], [0, 0, 0], up=(0.0, 1.0, 0.0)))
    poses.append(look_at([0.0, 0.0, -dist], [0, 0, 0], up=(0.0, 1.0, 0.0)))
    return poses


def _fuse_sphere(block_size=8):
    K = np.array([[70.0, 0, 27.3], [0, 61.0, 21.8], [0, 0, 1]])  # fx != fy, cx != cy
    H, W = 44, 56
    state = tsdf.init(BOUNDS, 64, fuse_normals=True, colour_channels=1, block_size=block_size)
    for T in _poses():
        z, hit, n = _sphere_depth(K, H, W, T)
        albedo = np.full((H, W, 1), 0.5, np.float32)
        state = tsdf.integrate(state, z, hit, K, T, normals=n.astype(np.float32), colours=albedo)
        assert int(state.status) == 0
    return state, K, (H, W)


@pytest.fixture(scope="module")
def fused_sphere():
    return _fuse_sphere()


@pytest.mark.parametrize("block_size", [8, 4])
def test_render_matches_the_analytic_sphere(fused_sphere, block_size):
    state, K, (H, W) = fused_sphere if block_size == 8 else _fuse_sphere(block_size)
    T = look_at([0.07, -0.06, 0.04], [0.0, 0.0, 0.0])  # a view that was not integrated
    depth, normals = tsdf.render(state, K, T, (H, W))
    depth, normals = np.asarray(depth), np.asarray(normals)
    z, hit, n = _sphere_depth(K, H, W, T)
    vs = float(state.voxel_size)
    both = hit & (depth > 0)
    assert both.sum() >= 0.97 * hit.sum()
    # hits outside the silhouette only on its one-pixel rim (the voxel is about a pixel wide)
    rim = hit.copy()
    rim[1:] |= hit[:-1]
    rim[:-1] |= hit[1:]
    rim[:, 1:] |= hit[:, :-1]
    rim[:, :-1] |= hit[:, 1:]
    assert not np.any((depth > 0) & ~rim)
    # rendered points lie on the sphere (depth errors along grazing rays are ~1/cos larger)
    rays = np.asarray(pixel_rays(K, H, W)) @ T[:3, :3].T
    points = T[:3, 3] + depth[both][:, None] * rays[both]
    radial = np.abs(np.linalg.norm(points, axis=1) - RADIUS)
    assert radial.mean() < 0.2 * vs and np.percentile(radial, 95) < 0.6 * vs
    frontal = np.sum(n[both] * np.asarray(pixel_rays(K, H, W))[both], -1) < -0.6
    assert np.abs(depth[both] - z[both])[frontal].mean() < 0.25 * vs
    # The gradient of a projective TSDF fused from 10 views at 24 voxels per radius tilts by a
    # few degrees (each voxel averages a different subset of views' projective distances).
    cos = np.sum(normals[both] * n[both], -1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 8.0
    assert np.all(np.sum(normals[both] * np.asarray(pixel_rays(K, H, W))[both], -1) < 0)  # facing the camera


def test_render_of_an_empty_volume_is_empty():
    K = np.array([[70.0, 0, 27.3], [0, 61.0, 21.8], [0, 0, 1]])
    state = tsdf.init(BOUNDS, 64, fuse_normals=True, colour_channels=1)
    depth, normals = tsdf.render(state, K, look_at([0.1, 0, 0], [0, 0, 0]), (44, 56))
    assert np.all(np.asarray(depth) == 0) and np.all(np.asarray(normals) == 0)


def test_extract_mesh_of_the_fused_sphere(fused_sphere, tmp_path):
    state, _, _ = fused_sphere
    mesh = tsdf.extract_mesh(state)
    vs = float(state.voxel_size)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert len(mesh.vertices) > 1000
    err = np.abs(r - RADIUS)
    assert err.mean() < 0.25 * vs and np.percentile(err, 99) < 0.8 * vs and err.max() < 1.5 * vs
    outward = np.sum(mesh.face_normals * mesh.triangles_center, 1) > 0
    assert outward.mean() > 0.999
    cos = np.sum(mesh.vertex_normals * mesh.vertices / r[:, None], 1)  # fused (exact) normals
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 2.0
    assert np.all(mesh.visual.vertex_colors[:, :3] == 128)  # fused grey albedo 0.5
    # No vertex is duplicated across block faces: seen from all around the sphere is closed.
    assert mesh.is_watertight
    path = tmp_path / "sphere.ply"
    tsdf.export_ply(mesh, path)
    back = trimesh.load(path, process=False)
    assert back.vertices.shape == mesh.vertices.shape
    assert "nx" in path.read_bytes()[:400].decode("latin-1")


def test_single_view_mesh_has_no_back_surface():
    K = np.array([[70.0, 0, 27.3], [0, 61.0, 21.8], [0, 0, 1]])
    H, W = 44, 56
    T = look_at([0.1, 0.0, 0.0], [0, 0, 0])
    z, hit, _ = _sphere_depth(K, H, W, T)
    state = tsdf.init(BOUNDS, 64)
    state = tsdf.integrate(state, z, hit, K, T)
    mesh = tsdf.extract_mesh(state)
    assert len(mesh.vertices) > 100
    vs = float(state.voxel_size)
    # every vertex lies on the visible cap (x > 0, facing the camera), none at the far side of the band
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - RADIUS).max() < 1.0 * vs  # a back surface would sit ~mu = 4 voxels behind
    assert np.all(mesh.vertices[:, 0] > 0)
    to_cam = T[:3, 3] - mesh.vertices
    to_cam = to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)
    facing = np.sum(mesh.face_normals * to_cam[mesh.faces[:, 0]], 1)
    assert np.mean(facing > 0) > 0.95 and np.all(facing > -0.5)  # only grazing rim faces tilt away


def test_extract_mesh_of_an_empty_volume():
    mesh = tsdf.extract_mesh(tsdf.init(BOUNDS, 32))
    assert len(mesh.vertices) == 0 and len(mesh.faces) == 0


def test_block_surface_flags_and_no_recompilation(fused_sphere):
    state, K, (H, W) = fused_sphere
    # block_surface marks exactly the slots with an observed voxel inside the band (render skips the rest)
    vox = np.asarray(state.voxels)
    expected = np.any((vox[:, 1] > 0) & (vox[:, 0] < 1.0), axis=1)
    np.testing.assert_array_equal(np.asarray(state.block_surface), expected)
    assert expected[: int(state.num_blocks)].any() and not expected[int(state.num_blocks):].any()
    tsdf.render(state, K, look_at([0.08, 0.05, 0.02], [0, 0, 0]), (H, W))
    size = tsdf.render._cache_size()
    depth, _ = tsdf.render(state, K, look_at([-0.05, 0.08, -0.03], [0, 0, 0]), (H, W))
    assert tsdf.render._cache_size() == size and np.asarray(depth).max() > 0


def test_render_with_a_mask_casts_only_its_pixels(fused_sphere):
    state, K, (H, W) = fused_sphere
    T = look_at([0.07, -0.06, 0.04], [0.0, 0.0, 0.0])
    depth, normals = (np.asarray(x) for x in tsdf.render(state, K, T, (H, W)))
    mask = np.zeros((H, W), bool)
    mask[5:30, 10:40] = True  # a box across the silhouette: hits and misses inside it
    mask[::3] = False
    md, mn = (np.asarray(x) for x in tsdf.render(state, K, T, (H, W), mask=mask))
    assert (depth[mask] > 0).sum() > 50 and (depth[~mask] > 0).sum() > 50
    assert np.all(md[~mask] == 0) and np.all(mn[~mask] == 0)
    np.testing.assert_array_equal(md[mask], depth[mask])  # each ray is computed on its own
    np.testing.assert_array_equal(mn[mask], normals[mask])
