"""TSDF options: the depth slope (sub-pixel depth, distance normal to the surface), the narrow
full-weight band behind the surface, and the vectorised marching cubes against scikit-image's."""

import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import tsdf
from jmvps.geometry import look_at, pixel_rays
from jmvps.tsdf._mc import _CORNERS, _EDGES, case_table

BOUNDS = np.array([[-0.04] * 3, [0.04] * 3])
K = np.array([[70.0, 0, 27.3], [0, 61.0, 21.8], [0, 0, 1]])
H, W = 44, 56


def _plane_depth(T, point, normal):
    """Exact z-depth of the plane through ``point`` with unit ``normal`` (world), seen from T."""
    rays = np.asarray(pixel_rays(K, H, W), np.float64) @ T[:3, :3].T
    o = T[:3, 3]
    t = ((point - o) @ normal) / (rays @ normal)
    return np.where(t > 0, t, 0.0).astype(np.float32)


def _dense(state):
    cfg = state.config
    R, B = cfg.resolution, cfg.block_size
    V, Wt = np.ones((R,) * 3), np.zeros((R,) * 3)
    n = int(state.num_blocks)
    for (bx, by, bz), t, w in zip(np.asarray(state.block_coords)[:n], np.asarray(state.tsdf)[:n],
                                  np.asarray(state.weight)[:n]):
        V[bx * B:(bx + 1) * B, by * B:(by + 1) * B, bz * B:(bz + 1) * B] = t.reshape(B, B, B)
        Wt[bx * B:(bx + 1) * B, by * B:(by + 1) * B, bz * B:(bz + 1) * B] = w.reshape(B, B, B)
    return V, Wt


def _centres(state):
    R = state.config.resolution
    g = np.stack(np.meshgrid(*(np.arange(R),) * 3, indexing="ij"), -1)
    return np.asarray(state.origin, np.float64) + (g + 0.5) * float(state.voxel_size)


def test_depth_slope_gives_the_distance_to_a_slanted_plane():
    """A plane at ~50 degrees to the view: with the slope the fused TSDF is the signed distance
    normal to the plane; without it the nearest pixel's projective distance, off by the slant."""
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    normal = np.array([np.sin(0.87), 0.0, np.cos(0.87)])  # towards the camera, tilted about y
    point = np.zeros(3)
    depth = _plane_depth(T, point, normal)
    mask = depth > 0
    errors = {}
    for slope in (False, True):
        state = tsdf.init(BOUNDS, 64, depth_slope=slope)
        state = tsdf.integrate(state, depth, mask, K, T)
        V, Wt = _dense(state)
        mu = state.config.truncation_voxels * float(state.voxel_size)
        sdf = (_centres(state) - point) @ normal
        inner = (np.abs(sdf) < 0.6 * mu) & (Wt > 0)
        inner[:8], inner[-8:], inner[:, :8], inner[:, -8:] = False, False, False, False  # away from the image rim
        assert inner.sum() > 2000
        errors[slope] = np.abs(V[inner] * mu - sdf[inner]) / float(state.voxel_size)
    # nearest pixel: the depth steps (~0.7 voxel per pixel at this slant) and the band is
    # stretched by 1/cos; with the slope both are gone up to second-order terms (a plane's depth is not linear in pixels)
    assert np.percentile(errors[False], 90) > 0.3
    assert np.percentile(errors[True], 99) < 0.05  # second order in the sub-pixel offset


def test_depth_slope_volume_does_not_depend_on_the_chunking():
    """With several pixel features (depth slope, per-pixel weight) the chunk loop reads each chunk's
    pixel ids two chunks ahead: chunks of 3 blocks (many iterations, the prologue and the padded
    tail) give the volume of one 128-block chunk, whose fusion the slanted-plane test checks."""
    normal = np.array([np.sin(0.87), 0.0, np.cos(0.87)])
    weight = np.random.default_rng(0).uniform(0.5, 2.0, (H, W)).astype(np.float32)
    states = {}
    for chunk in (3, 128):
        state = tsdf.init(BOUNDS, 64, depth_slope=True, behind_voxels=2.0, track_min_distance=True,
                          chunk_blocks=chunk)
        for k, eye in enumerate(([0.0, 0.0, 0.1], [0.03, 0.0, 0.09])):
            T = look_at(eye, [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
            depth = _plane_depth(T, np.zeros(3), normal)
            state = tsdf.integrate(state, depth, depth > 0, K, T, weight=weight if k else 1.0)
        states[chunk] = state
    a, b = states[3], states[128]
    n = int(b.num_blocks)
    assert n > 40 and int(a.num_blocks) == n  # many 3-block chunks
    np.testing.assert_array_equal(np.asarray(a.block_coords), np.asarray(b.block_coords))
    assert float(np.min(np.asarray(b.tsdf)[:n])) < -0.5 and float(np.max(np.asarray(b.weight))) > 2.0
    np.testing.assert_allclose(np.asarray(a.voxels), np.asarray(b.voxels), rtol=0, atol=1e-6)


def test_min_cos_drops_grazing_samples():
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    normal = np.array([np.sin(1.3), 0.0, np.cos(1.3)])  # ~75 degrees to the view
    depth = _plane_depth(T, np.zeros(3), normal)
    kept = tsdf.integrate(tsdf.init(BOUNDS, 64, depth_slope=True, min_cos=0.1), depth, depth > 0, K, T)
    # the rays span +-21 degrees across the image: cos(ray, normal) <= cos(75 - 21 degrees) < 0.6
    dropped = tsdf.integrate(tsdf.init(BOUNDS, 64, depth_slope=True, min_cos=0.65), depth, depth > 0, K, T)
    assert float(np.max(np.asarray(kept.weight))) == 1.0
    assert float(np.max(np.asarray(dropped.weight))) == 0.0


def test_behind_band_weights():
    """Samples deeper than behind_voxels behind the surface get behind_weight times the weight."""
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = np.full((H, W), 0.1, np.float32)
    state = tsdf.init(BOUNDS, 64, behind_voxels=1.5, behind_weight=0.05)
    state = tsdf.integrate(state, depth, np.ones((H, W), bool), K, T, weight=2.0)
    V, Wt = _dense(state)
    vs = float(state.voxel_size)
    mu = state.config.truncation_voxels * vs
    sdf = _centres(state)[30, 30, :, 2]  # camera on +z looking at the plane z = 0
    column = Wt[30, 30]
    for k, s in enumerate(sdf):
        if s <= -mu - 1e-6:
            assert column[k] == 0
        elif -mu + 1e-6 < s < -1.5 * vs - 1e-6:
            assert column[k] == pytest.approx(0.1)
            assert V[30, 30, k] == pytest.approx(s / mu, abs=1e-5)
        elif -1.5 * vs + 1e-6 < s < mu:
            assert column[k] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="behind_voxels"):
        tsdf.TsdfConfig(behind_voxels=0.0)
    with pytest.raises(ValueError, match="behind_weight"):
        tsdf.TsdfConfig(behind_weight=0.0)
    with pytest.raises(ValueError, match="min_cos"):
        tsdf.TsdfConfig(min_cos=1.0)


def test_front_weight_scales_samples_in_front():
    """Samples in front of the surface (sdf > 0) get front_weight times the weight; the band
    behind it keeps the full weight and the deep samples behind_weight times it."""
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = np.full((H, W), 0.1, np.float32)
    state = tsdf.init(BOUNDS, 64, behind_voxels=1.5, behind_weight=0.05, front_weight=0.25)
    state = tsdf.integrate(state, depth, np.ones((H, W), bool), K, T, weight=2.0)
    V, Wt = _dense(state)
    vs = float(state.voxel_size)
    mu = state.config.truncation_voxels * vs
    sdf = _centres(state)[30, 30, :, 2]
    checked = 0
    for k, s in enumerate(sdf):
        if -mu + 1e-6 < s < -1.5 * vs - 1e-6:
            assert Wt[30, 30, k] == pytest.approx(0.1)
        elif -1.5 * vs + 1e-6 < s < -1e-6:
            assert Wt[30, 30, k] == pytest.approx(2.0)
        elif 1e-6 < s < mu:
            assert Wt[30, 30, k] == pytest.approx(0.5)
            assert V[30, 30, k] == pytest.approx(s / mu, abs=1e-5)
            checked += 1
    assert checked >= 3
    with pytest.raises(ValueError, match="front_weight"):
        tsdf.TsdfConfig(front_weight=0.0)
    with pytest.raises(ValueError, match="front_weight"):
        tsdf.TsdfConfig(front_weight=1.5)


def test_weight_threshold_skips_cells_with_a_light_corner():
    """extract_mesh meshes a cell only if all 8 of its voxels have weight above the threshold:
    a plane fused once with weight 2 (the behind band 1.5 voxels, deeper samples 0.1) keeps its
    surface up to a threshold just below 2 and loses it at 2."""
    T = look_at([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = np.full((H, W), 0.1, np.float32)
    state = tsdf.init(BOUNDS, 64, behind_voxels=1.5, behind_weight=0.05)
    state = tsdf.integrate(state, depth, np.ones((H, W), bool), K, T, weight=2.0)
    for method in ("skimage", "blocks"):
        kept = tsdf.extract_mesh(state, weight_threshold=1.9, method=method)
        assert len(kept.faces) > 100
        assert np.max(np.abs(kept.vertices[:, 2])) < float(state.voxel_size)
        assert len(tsdf.extract_mesh(state, weight_threshold=2.0, method=method).faces) == 0


def _sheet_views(state, normal):
    """Fuses a zero-thickness plane through the origin seen from both sides (3 views on the
    +normal side, 2 on the other); its depth only where the rays hit the disc of radius 2 cm."""
    rest = np.cross(normal, [0.0, 1.0, 0.0])
    for k, (side, tilt) in enumerate([(1, 0.0), (1, 0.4), (1, -0.4), (-1, 0.3), (-1, -0.3)]):
        direction = side * (np.cos(tilt) * normal + np.sin(tilt) * rest)
        T = look_at(0.1 * direction, [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
        depth = _plane_depth(T, np.zeros(3), normal)
        rays = np.asarray(pixel_rays(K, H, W), np.float64) @ T[:3, :3].T
        hit = T[:3, 3] + depth[..., None] * rays
        mask = (depth > 0) & (np.linalg.norm(hit, axis=-1) < 0.02)
        state = tsdf.integrate(state, depth, mask, K, T)
    return state


def test_narrow_behind_band_keeps_a_two_sided_sheet_close():
    """A sheet seen from both sides: with the full band the two sides' "behind" samples cancel
    each other's "in front" ones and the surface drifts towards the truncation; with a narrow
    full-weight band it stays within about that band."""
    normal = np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])
    offsets = {}
    for behind in (None, 1.5):
        state = _sheet_views(tsdf.init(BOUNDS, 64, behind_voxels=behind, depth_slope=True), normal)
        mesh = tsdf.extract_mesh(state)
        central = np.linalg.norm(mesh.vertices, axis=1) < 0.012
        assert central.sum() > 300
        offsets[behind] = np.abs(mesh.vertices[central] @ normal) / float(state.voxel_size)
    assert np.percentile(offsets[1.5], 99) < 1.6
    assert np.percentile(offsets[None], 99) > np.percentile(offsets[1.5], 99)


SHEET_NORMAL = np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])


@pytest.fixture(scope="module")
def two_sided_sheet():
    """The sheet of ``_sheet_views`` fused with a 2-voxel behind band, normal distances and the
    min_distance channel (which changes no other channel)."""
    return _sheet_views(tsdf.init(BOUNDS, 64, behind_voxels=2.0, depth_slope=True, track_min_distance=True),
                        SHEET_NORMAL)


def test_max_edge_step_removes_the_band_edge_of_a_two_sided_sheet(two_sided_sheet):
    """A sheet seen from both sides (3 views on one side, 2 on the other) with a 2-voxel behind
    band and normal distances: the band's plateau near 0 ends in a step to the other side's "in
    front" values, meshed as a second surface about 2 voxels off the sheet; max_edge_step=2
    voxels leaves most of it out and keeps the sheet, for both marching cubes. A plane seen from one
    side (a distance field, steps of at most 1 voxel) loses nothing."""
    normal, state = SHEET_NORMAL, two_sided_sheet
    vs = float(state.voxel_size)
    for method in ("blocks", "skimage"):
        offsets = {}
        for step in (None, 2.0):
            mesh = tsdf.extract_mesh(state, method=method, max_edge_step=step, max_seen_voxels=np.inf)
            central = np.linalg.norm(mesh.vertices, axis=1) < 0.012
            assert central.sum() > 300
            offsets[step] = np.abs(mesh.vertices[central] @ normal) / vs
        far = {step: np.mean(off > 1.5) for step, off in offsets.items()}
        assert far[None] > 0.2  # the second surface, at the band's edge (measured 0.35)
        assert far[2.0] < 0.25 * far[None]  # mostly gone (measured 0.04)
    T = look_at([0.02, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    plane = tsdf.init(BOUNDS, 64, behind_voxels=2.0, depth_slope=True)
    plane = tsdf.integrate(plane, _plane_depth(T, np.zeros(3), normal), np.ones((H, W), bool), K, T)
    for method in ("blocks", "skimage"):
        full = tsdf.extract_mesh(plane, method=method)
        cut = tsdf.extract_mesh(plane, method=method, max_edge_step=2.0)
        assert len(full.faces) > 100
        np.testing.assert_array_equal(cut.vertices, full.vertices)
        np.testing.assert_array_equal(cut.faces, full.faces)


def test_min_distance_meshes_a_two_sided_sheet_once(two_sided_sheet):
    """A sheet seen from both sides (3 views on one side, 2 on the other), 2-voxel behind band,
    normal distances: without the sheet filter the band edge's sign step is meshed as a second
    surface ~2 voxels off the sheet; with track_min_distance, extract_mesh keeps only crossings
    some view saw within 1 voxel: one surface, on the sheet, covering its disc."""
    normal, state = SHEET_NORMAL, two_sided_sheet
    vs = float(state.voxel_size)
    # points of the sheet's disc (radius 1.2 cm, away from its rim)
    a = np.cross(normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    s, t = np.meshgrid(np.linspace(-0.012, 0.012, 41), np.linspace(-0.012, 0.012, 41))
    keep = s**2 + t**2 < 0.012**2
    disc = s[keep][:, None] * a + t[keep][:, None] * b
    for method in ("blocks", "skimage"):
        offsets = {}
        # inf, 0: the old extraction; None, 0: the default, the sheet filter; None, 0.05: and the
        # voxels seen within 0.05 voxel of a surface taken as inside
        for limit, inside in ((np.inf, 0.0), (None, 0.0), (None, 0.05)):
            mesh = tsdf.extract_mesh(state, method=method, max_seen_voxels=limit, seen_inside_voxels=inside)
            central = np.linalg.norm(mesh.vertices, axis=1) < 0.012
            assert central.sum() > 300
            offsets[limit, inside] = np.abs(mesh.vertices[central] @ normal) / vs
            gap = np.min(np.linalg.norm(disc[:, None] - mesh.vertices[None], axis=-1), axis=1) / vs
            assert np.max(gap) < 1.0  # no hole in the sheet
        assert np.mean(offsets[np.inf, 0.0] > 1.5) > 0.2  # two surfaces (measured 0.35)
        assert np.max(offsets[None, 0.0]) < 0.1  # one, on the sheet (measured 0.001 voxel mean)
        assert np.max(offsets[None, 0.05]) < 0.25  # one, on the sheet (measured max 0.2 voxel)
    mesh = tsdf.extract_mesh(state, method="blocks")  # the default is the filter alone
    np.testing.assert_array_equal(mesh.vertices, tsdf.extract_mesh(state, method="blocks", max_seen_voxels=0.75).vertices)
    with pytest.raises(ValueError, match="track_min_distance"):
        tsdf.extract_mesh(tsdf.init(BOUNDS, 64), max_seen_voxels=1.0)
    with pytest.raises(ValueError, match="track_min_distance"):
        tsdf.extract_mesh(tsdf.init(BOUNDS, 64), seen_inside_voxels=0.1)


def test_min_distance_of_a_plane_seen_from_one_side():
    """A slanted plane seen once: min_distance is the voxel's |sdf| / mu (normal distances with
    the depth slope, clipped to 1), the sheet filter leaves its mesh unchanged, and
    seen_inside_voxels moves it by at most that much, outwards."""
    normal = np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])
    T = look_at([0.02, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = _plane_depth(T, np.zeros(3), normal)
    plane = tsdf.init(BOUNDS, 64, behind_voxels=2.0, depth_slope=True, track_min_distance=True)
    plane = tsdf.integrate(plane, depth, np.ones((H, W), bool), K, T)
    vs = float(plane.voxel_size)
    mu = plane.config.truncation_voxels * vs
    V, Wt = _dense(plane)
    M = _dense(plane.replace(voxels=plane.voxels[:, [2, 1]]))[0]  # the min_distance channel as "tsdf"
    sdf = (_centres(plane) @ normal) / mu
    inner = (Wt > 0) & (np.abs(sdf) < 0.9)
    inner[:8], inner[-8:], inner[:, :8], inner[:, -8:] = False, False, False, False  # away from the image rim
    assert inner.sum() > 2000
    np.testing.assert_allclose(M[inner], np.abs(sdf[inner]), atol=0.05 * vs / mu)  # as the TSDF itself
    np.testing.assert_array_equal(M[Wt == 0], 1.0)
    for method in ("blocks", "skimage"):
        full = tsdf.extract_mesh(plane, method=method, max_seen_voxels=np.inf)
        cut = tsdf.extract_mesh(plane, method=method)
        assert len(full.faces) > 100
        np.testing.assert_array_equal(cut.vertices, full.vertices)
        np.testing.assert_array_equal(cut.faces, full.faces)
        moved = tsdf.extract_mesh(plane, method=method, seen_inside_voxels=0.2)
        height = (moved.vertices @ normal) / vs
        central = np.linalg.norm(moved.vertices, axis=1) < 0.01
        assert central.sum() > 100
        # the field min(tsdf, min_distance - 0.2 voxel) steps by 0.2 voxel at the plane, so an edge
        # across it interpolates a crossing between 0 and 0.2 voxel out; edges in front, at 0.2
        assert np.all(height[central] > -1e-3) and np.all(height[central] < 0.2 + 1e-3)
        assert np.mean(np.abs(height[central] - 0.2) < 1e-3) > 0.3


def test_seen_inside_voxels_meshes_a_sheet_without_zero_crossing():
    """Where the two sides of a sheet see it equally and views passing it add a small positive
    bias, the TSDF stays above 0 on both sides with no zero crossing (the beetle's holes): a
    volume holding such a field (built by hand around a plane, min_distance = the distance to
    it) has no surface without seen_inside_voxels, and with it a slab of that half-thickness."""
    normal = np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])
    T = look_at([0.02, 0.0, 0.1], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    state = tsdf.init(BOUNDS, 64, behind_voxels=2.0, depth_slope=True, track_min_distance=True)
    state = tsdf.integrate(state, _plane_depth(T, np.zeros(3), normal), np.ones((H, W), bool), K, T)
    vs = float(state.voxel_size)
    cfg = state.config
    B, n = cfg.block_size, int(state.num_blocks)
    local = np.stack(np.meshgrid(*(np.arange(B),) * 3, indexing="ij"), -1).reshape(-1, 3)
    g = np.asarray(state.block_coords)[:n, None] * B + local[None]  # (n, B^3, 3) voxels
    x = ((np.asarray(state.origin) + (g + 0.5) * vs) @ normal) / vs  # signed distance, voxels
    tsdf_ = np.minimum(0.01 + np.abs(x) / 4.0, 1.0)  # above 0 on both sides: no zero crossing
    voxels = np.asarray(state.voxels).copy()
    voxels[:n, 0], voxels[:n, 1], voxels[:n, 2] = tsdf_, 10.0, np.minimum(np.abs(x) / 4.0, 1.0)
    state = state.replace(voxels=jnp.asarray(voxels))
    for method in ("blocks", "skimage"):
        assert len(tsdf.extract_mesh(state, method=method).faces) == 0
        # 0.6 voxel: every grid edge crossing the plane has an end inside the slab
        new = tsdf.extract_mesh(state, method=method, seen_inside_voxels=0.6)
        height = (new.vertices @ normal) / vs
        central = np.linalg.norm(new.vertices, axis=1) < 0.01
        assert np.sum(central & (height > 0)) > 100 and np.sum(central & (height < 0)) > 100
        # at 0.6 voxel where both ends of the edge are on its side, nearer across the kink at 0
        assert np.all((np.abs(height[central]) > 0.3) & (np.abs(height[central]) < 0.6 + 1e-4))
        assert np.mean(np.abs(np.abs(height[central]) - 0.6) < 1e-4) > 0.3


def test_case_table_is_consistent():
    """Every triangle edge of a case crosses the sign change, every crossing edge is used, and
    every edge of the case's surface is shared by exactly two of its triangles (closed loops
    fanned) or lies on the cell's faces (where the neighbour continues it)."""
    table = case_table()
    assert table.shape == (256, 16) and np.all(table[0] == -1) and np.all(table[255] == -1)
    for case in range(1, 255):
        neg = np.array([(case >> c) & 1 for c in range(8)], bool)
        crossing = {i for i, (a, b) in enumerate(_EDGES) if neg[a] != neg[b]}
        tris = table[case][table[case] >= 0].reshape(-1, 3)
        assert set(tris.reshape(-1).tolist()) == crossing
        for tri in tris:
            for e in tri:
                a, b = _EDGES[e]
                assert neg[a] != neg[b]
        # orientation: the triangle normal (on edge midpoints) points from negative to positive
        mid = np.array([(_CORNERS[a] + _CORNERS[b]) / 2 for a, b in _EDGES])
        inside = _CORNERS[neg].mean(0)
        for tri in tris:
            p = mid[tri]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            if np.linalg.norm(n) > 1e-9 and neg.sum() == 1:
                assert np.dot(n, p.mean(0) - inside) > 0


@pytest.fixture(scope="module")
def fused_sphere():
    from test_tsdf_render_mesh import _poses, _sphere_depth

    state = tsdf.init(BOUNDS, 64)
    for T in _poses():
        z, hit, _ = _sphere_depth(K, H, W, T)
        state = tsdf.integrate(state, z, hit, K, T)
    return state


def test_blocks_mesh_independent_of_chunks_and_threads(fused_sphere):
    """The "blocks" back end meshes the pool a chunk of blocks at a time on a few threads; edges on
    a chunk's boundary belong to blocks of other chunks. Any chunking gives the same mesh."""
    from jmvps.tsdf import _mesh

    assert int(fused_sphere.num_blocks) > 20
    for step in (None, 0.5):  # with max_edge_step the cells are filtered per chunk too
        ref = _mesh._blocks_surface(fused_sphere, 0.0, step, None, None, chunk=1 << 20, workers=1)
        for chunk, workers in ((5, 1), (7, 3), (1, 2)):
            got = _mesh._blocks_surface(fused_sphere, 0.0, step, None, None, chunk=chunk, workers=workers)
            for a, b in zip(ref, got):
                np.testing.assert_array_equal(a, b)
    # and extract_mesh's mesh is that one
    mesh = tsdf.extract_mesh(fused_sphere, method="blocks")
    verts, faces, _ = _mesh._blocks_surface(fused_sphere, 0.0, None, None, None, chunk=3, workers=2)
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_allclose(mesh.vertices, np.asarray(fused_sphere.origin) + (verts + 0.5) * float(fused_sphere.voxel_size))


def test_blocks_marching_cubes_matches_skimage(fused_sphere):
    ours = tsdf.extract_mesh(fused_sphere, method="blocks")
    ref = tsdf.extract_mesh(fused_sphere, method="skimage")
    # the same vertices (one per crossed grid edge, at the same interpolated place) ...
    a = np.unique(np.round(ours.vertices, 9), axis=0)
    b = np.unique(np.round(ref.vertices, 9), axis=0)
    assert len(a) == len(ours.vertices) and a.shape == b.shape
    np.testing.assert_allclose(a, b, atol=1e-7)
    # ... and the same closed, outward surface (ambiguous cells may be split differently)
    assert ours.is_watertight and ours.is_winding_consistent
    assert ours.volume > 0 and ours.area == pytest.approx(ref.area, rel=2e-3)
    assert ours.volume == pytest.approx(ref.volume, rel=1e-3)
    # area-weighted face normals: no worse than skimage's TSDF gradient (the projective TSDF of
    # 10 views at 24 voxels per radius is itself tilted by several degrees)
    def angle(mesh):
        radial = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
        return np.degrees(np.arccos(np.clip(np.sum(mesh.vertex_normals * radial, 1), -1, 1))).mean()

    assert angle(ours) <= angle(ref)
    with pytest.raises(ValueError, match="method"):
        tsdf.extract_mesh(fused_sphere, method="lewiner")
    for bad in (-0.5, float("nan")):  # unobserved voxels would count as seen
        with pytest.raises(ValueError, match="weight_threshold"):
            tsdf.extract_mesh(fused_sphere, weight_threshold=bad)
