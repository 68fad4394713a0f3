"""Depth edges from the LEDs' cast shadows and the mask islands they cut off (jmvps.refine._edges)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage
import trimesh

from jmvps import refine as R
from jmvps import sim
from jmvps.pipeline import CompileCounter


def _full_links(H, W):
    return np.ones((H, W - 1), bool), np.ones((H - 1, W), bool)


def _same_partition(a, b, mask):
    """Both labellings split the mask pixels into the same sets (a bijection of labels)."""
    pa, pb = a[mask], b[mask]
    pairs = set(zip(pa.tolist(), pb.tolist()))
    return len(pairs) == len(set(pa.tolist())) == len(set(pb.tolist()))


def _union_find_labels(mask, link_h, link_v):
    """Plain reference: union-find over the linked mask pairs, label = smallest flat index."""
    H, W = mask.shape
    parent = list(range(H * W))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(i, j):
        a, b = find(i), find(j)
        parent[max(a, b)] = min(a, b)

    for v in range(H):
        for u in range(W):
            if u + 1 < W and link_h[v, u] and mask[v, u] and mask[v, u + 1]:
                union(v * W + u, v * W + u + 1)
            if v + 1 < H and link_v[v, u] and mask[v, u] and mask[v + 1, u]:
                union(v * W + u, (v + 1) * W + u)
    lab = np.array([find(i) for i in range(H * W)]).reshape(H, W)
    return np.where(mask, lab, -1)


@pytest.mark.parametrize("density", [0.45, 0.6, 0.8])
def test_components_equal_scipy_label_on_random_masks(density):
    rng = np.random.default_rng(int(density * 100))
    H, W = 23, 31  # H != W: a transposed axis fails
    for _ in range(3):
        mask = rng.random((H, W)) < density
        lab = np.asarray(R.connected_components(mask, *_full_links(H, W)))
        ref, count = scipy.ndimage.label(mask)  # 4-connectivity by default
        assert _same_partition(lab, ref, mask) and len(np.unique(lab[mask])) == count
        assert np.all(lab[~mask] == -1)
        # canonical: the smallest flat index of each component
        flat = np.arange(H * W).reshape(H, W)
        for k in range(1, count + 1):
            assert np.all(lab[ref == k] == flat[ref == k].min())


def test_components_through_cut_links_and_a_spiral():
    rng = np.random.default_rng(3)
    H, W = 20, 26
    mask = rng.random((H, W)) < 0.85
    link_h, link_v = rng.random((H, W - 1)) < 0.7, rng.random((H - 1, W)) < 0.7
    lab = np.asarray(R.connected_components(mask, link_h, link_v))
    np.testing.assert_array_equal(lab, _union_find_labels(mask, link_h, link_v))
    # a one-pixel-wide serpentine (the slow case of plain label propagation) is one component
    S = 21
    spiral = np.zeros((S, S), bool)
    spiral[::2] = True
    spiral[1::4, -1] = True
    spiral[3::4, 0] = True
    ref, count = scipy.ndimage.label(spiral)
    lab = np.asarray(R.connected_components(spiral, *_full_links(S, S)))
    assert count == 1 and spiral.sum() > S * S / 2
    assert _same_partition(lab, ref, spiral)


def test_island_inside_a_closed_cut_and_none_for_an_open_cut():
    m = np.zeros((12, 14), bool)
    m[1:11, 1:13] = True
    inner = np.zeros_like(m)
    inner[4:8, 5:9] = True
    cut_h = (inner[:, 1:] != inner[:, :-1]) & m[:, 1:] & m[:, :-1]
    cut_v = (inner[1:] != inner[:-1]) & m[1:] & m[:-1]
    np.testing.assert_array_equal(np.asarray(R.edge_islands(m, cut_h, cut_v)), inner)
    # one side of the loop left open: nothing is cut off
    open_h = cut_h.copy()
    open_h[4:8, 4] = False
    assert not np.asarray(R.edge_islands(m, open_h, cut_v)).any()


def test_islands_keep_the_largest_region_of_every_mask_component():
    m = np.zeros((10, 21), bool)
    m[1:9, 1:8] = True  # component A: cut into column 1 (8 px) | columns 2-7 (48 px)
    m[1:9, 11:20] = True  # component B: columns 11-13 (24 px) | 14-19 (48 px)
    cut_h = np.zeros((10, 20), bool)
    cut_v = np.zeros((9, 21), bool)
    cut_h[1:9, 1] = True
    cut_h[1:9, 13] = True
    isl = np.asarray(R.edge_islands(m, cut_h, cut_v))
    want = np.zeros_like(m)
    want[1:9, 1] = True
    want[1:9, 11:14] = True
    np.testing.assert_array_equal(isl, want)
    # a tie keeps the region holding the smallest flat index
    t = np.zeros((4, 6), bool)
    t[1:3, :] = True
    ch = np.zeros((4, 5), bool)
    ch[1:3, 2] = True  # 2 x 3 | 2 x 3
    want = np.zeros_like(t)
    want[1:3, 3:] = True
    np.testing.assert_array_equal(np.asarray(R.edge_islands(t, ch, np.zeros((3, 6), bool))), want)


def test_shadow_directions_follow_the_projected_shadow_ray():
    K = np.array([[70.0, 0.0, 27.3], [0.0, 61.0, 15.8], [0.0, 0.0, 1.0]])
    P = np.array([[0.04, 0.0, 0.0], [0.0, -0.03, 0.0], [0.02, 0.01, 0.015], [-0.01, 0.02, -0.01]])
    uv = np.array([[3.0, 40.0], [20.0, 5.0], [51.0, 30.0]])
    d = np.asarray(R.shadow_directions(P, K, uv[:, 0], uv[:, 1]))
    assert d.shape == (4, 3, 2)
    for k, p in enumerate(P):
        for i, (u, v) in enumerate(uv):
            X = 0.1 * np.linalg.solve(K, [u, v, 1.0])  # occluder point at depth 0.1 m
            Y = X + 1e-4 * (X - p)  # a point of its shadow ray, just behind
            y = K @ Y
            step = y[:2] / y[2] - [u, v]
            np.testing.assert_allclose(d[k, i], step / np.linalg.norm(step), atol=1e-4)
    # a ring in the camera plane: away from the LED, the same at every pixel
    np.testing.assert_allclose(d[0], [[-1.0, 0.0]] * 3, atol=1e-6)
    np.testing.assert_allclose(d[1], [[0.0, 1.0]] * 3, atol=1e-6)


def test_shadow_of_a_step_is_cut_on_the_far_side_of_the_led():
    # LED 0 at +x shadows the far surface to the left of an occluder whose edge is at u = 6; the
    # dark band's other border (u = 1 | 2) is lit-to-dark towards the LED: no edge
    L, H, W = 2, 6, 12
    K = np.array([[50.0, 0.0, 5.5], [0.0, 50.0, 2.5], [0.0, 0.0, 1.0]])
    img = np.ones((L, H, W))
    img[0, :, 2:6] = 0.05
    leds = np.array([[0.04, 0, 0], [-0.04, 0, 0]])
    ch, cv = (np.asarray(c) for c in R.shadow_edges(img, np.ones((H, W), bool), leds, K))
    assert ch[:, 5].all() and not np.delete(ch, 5, axis=1).any() and not cv.any()
    # outside the mask nothing is cut
    mask = np.ones((H, W), bool)
    mask[:3] = False
    ch, _ = (np.asarray(c) for c in R.shadow_edges(img, mask, leds, K))
    assert ch[3:, 5].all() and not ch[:3].any()


def _quad(x0, x1, y0, y1, z):
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def _render(mesh, H=56, W=64):
    K = np.array([[60.0, 0.0, 31.7], [0.0, 58.0, 27.2], [0.0, 0.0, 1.0]])
    ring = sim.LedRing()
    P = ring.positions()
    view = sim.render_view(mesh, K, (H, W), np.eye(4), light_positions=P, light_intensities=ring.led_intensities(),
                           irradiance_scale=sim.led_normalization(ring, 0.1))
    return view, P, K


def test_window_in_a_plane_is_an_island_and_a_sphere_has_none():
    # a square frame 9 cm from the camera with a window onto a plane 2.5 cm behind it: the mask is
    # one component, the surface seen through the window (and its cast shadows) the only island
    frame = trimesh.util.concatenate([
        _quad(-0.03, 0.03, -0.03, -0.008, 0.09), _quad(-0.03, 0.03, 0.01, 0.03, 0.09),
        _quad(-0.03, -0.01, -0.008, 0.01, 0.09), _quad(0.007, 0.03, -0.008, 0.01, 0.09)])
    back = _quad(-0.02, 0.02, -0.02, 0.02, 0.115)
    view, P, K = _render(trimesh.util.concatenate([frame, back]))
    far = view.mask & (view.depth > 0.1)
    isl = np.asarray(R.shadow_edge_islands(view.radiance, view.mask, P, K))
    assert far.sum() > 100 and scipy.ndimage.label(view.mask)[1] == 1
    assert (isl & far).sum() >= 0.95 * far.sum()  # the window is cut off
    assert (isl & ~far).sum() <= 0.02 * far.sum()  # and (almost) nothing of the frame
    # a sphere (no occluding edge inside its mask): nothing
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    ball.apply_translation([0.003, -0.002, 0.1])
    view, P, K = _render(ball)
    assert view.mask.sum() > 500
    assert not np.asarray(R.shadow_edge_islands(view.radiance, view.mask, P, K)).any()


def test_jit_compiles_once_for_different_masks_and_vmaps():
    rng = np.random.default_rng(0)
    L, H, W = 4, 18, 22
    K = np.array([[40.0, 0.0, 10.2], [0.0, 38.0, 8.9], [0.0, 0.0, 1.0]])
    P = np.array([[0.04, 0, 0], [0, 0.04, 0], [-0.04, 0, 0], [0, -0.04, 0]], np.float32)
    fn = jax.jit(lambda i, m, p, k: R.shadow_edge_islands(i, m, p, k))
    imgs = rng.random((3, L, H, W)).astype(np.float32)
    masks = rng.random((3, H, W)) < np.array([0.5, 0.7, 0.9])[:, None, None]
    counts, outs = [], []
    for i, m in zip(imgs, masks):
        with CompileCounter() as cc:
            outs.append(np.asarray(fn(i, m, P, K)))
        counts.append(cc.count)
    assert counts[0] > 0 and counts[1:] == [0, 0], counts
    batched = np.asarray(jax.vmap(R.shadow_edge_islands, in_axes=(0, 0, None, None))(imgs, masks, P, K))
    np.testing.assert_array_equal(batched, np.stack(outs))


def test_bad_shapes_raise_clear_errors():
    K = np.eye(3)
    img = np.ones((3, 8, 9))
    m = np.ones((8, 9), bool)
    P = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"images must have shape \(L, H, W\)"):
        R.shadow_edges(img[:, :, :8], m, P, K)
    with pytest.raises(ValueError, match=r"led_positions must have shape \(L, 3\) = \(3, 3\)"):
        R.shadow_edges(img, m, P[:2], K)
    with pytest.raises(ValueError, match=r"K must have shape \(3, 3\)"):
        R.shadow_edges(img, m, P, K[:2])
    with pytest.raises(ValueError, match=r"mask must have shape \(H, W\)"):
        R.connected_components(m[None], np.ones((8, 8), bool), np.ones((7, 9), bool))
    with pytest.raises(ValueError, match=r"pair maps must have shapes \(8, 8\) / \(7, 9\)"):
        R.edge_islands(m, np.ones((8, 9), bool), np.ones((7, 9), bool))
    with pytest.raises(ValueError, match=r"images must have shape"):
        jax.jit(R.shadow_edge_islands)(jnp.ones((3, 8, 8)), m, P, K)
