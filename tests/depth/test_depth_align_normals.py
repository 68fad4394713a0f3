import numpy as np
import pytest

from jmvps import depth, geometry


def _sphere(K, H, W, c, R):
    r = np.asarray(geometry.pixel_rays(K, H, W), np.float64)
    d = r / np.linalg.norm(r, axis=-1, keepdims=True)
    b = d @ c
    disc = b**2 - (c @ c - R**2)
    m = disc > 0
    t = np.where(m, b - np.sqrt(np.where(m, disc, 0)), 0)
    X = t[..., None] * d
    n = np.where(m[..., None], (X - c) / R, 0)
    return np.where(m, X[..., 2], 0), n, m


def test_affine_prior_recovered_from_normals_and_standoff():
    H, W = 120, 152
    K = np.array([[140.0, 0, 74.2], [0, 128.0, 58.1], [0, 0, 1]])
    c = np.array([0.002, -0.001, 0.1])
    z, n, m = _sphere(K, H, W, c, 0.04)
    p = np.where(m, 3.0 / np.where(m, z, 1) - 20.0, 0)  # inverse depth up to scale 3 and shift -20
    out, info = depth.align_with_normals(p, n, np.ones((H, W)), m, K, float(np.linalg.norm(c)))
    # z = 3 / (p + 20): ratio t/s = 20, scale 3
    assert info["ratio"] == pytest.approx(20.0, rel=2e-2)
    # the scale comes from the centre of the normal lines, which jmvps.lights.object_centre
    # regularises towards the centroid (ridge 1e-2): a bias below 1 %
    assert np.median(np.abs(out[m] / z[m] - 1)) < 1e-2


def test_scale_from_reference_depth():
    H, W = 60, 76
    K = np.array([[70.0, 0, 37.2], [0, 64.0, 29.1], [0, 0, 1]])
    z, n, m = _sphere(K, H, W, np.array([0.0, 0.0, 0.1]), 0.04)
    p = np.where(m, 1.0 / np.where(m, z, 1), 0)
    ref_mask = m.copy()
    ref_mask[:, : W // 2] = False  # the reference overlaps half of the view
    out, _ = depth.align_with_normals(p, n, np.ones((H, W)), m, K, reference_depth=z, reference_mask=ref_mask)
    assert np.median(np.abs(out[m] / z[m] - 1)) < 5e-3


def test_occlusion_edges_do_not_flatten_the_view():
    """A small sphere in front of a large one: the pairs across the occlusion edge (a log-depth
    step of ~0.3 per pixel) must not pull the shift towards compressing the depth range. With the
    former hard cap (0.1 per pixel) the fit flattened the view: ratio 24.8 instead of 20, ARD 1.3 %
    after the scale."""
    H, W = 120, 152
    K = np.array([[150.0, 0, 77.4], [0, 141.0, 58.6], [0, 0, 1]])
    z1, n1, m1 = _sphere(K, H, W, np.array([0.0, 0.0, 0.13]), 0.04)
    z2, n2, m2 = _sphere(K, H, W, np.array([0.012, 0.008, 0.085]), 0.014)
    front = m2 & (~m1 | (z2 < z1))
    z = np.where(front, z2, z1)
    n = np.where(front[..., None], n2, n1)
    m = m1 | m2
    p = np.where(m, 3.0 / np.where(m, z, 1) - 20.0, 0)
    out, info = depth.align_with_normals(p, n, np.ones((H, W)), m, K, 0.12)
    assert info["ratio"] == pytest.approx(20.0, rel=2e-2)
    s = np.median(out[m] / z[m])  # the scale (object-centre heuristic) is not under test here
    assert np.mean(np.abs(out[m] / (s * z[m]) - 1)) < 2e-3
    _, loose = depth.align_with_normals(p, n, np.ones((H, W)), m, K, 0.12, max_misfit=0.1 * 145.3)
    assert abs(loose["ratio"] - 20.0) > 1.0  # the failure the cap prevents (so the test can fail)


def test_bad_input():
    m = np.zeros((8, 9), bool)
    with pytest.raises(ValueError, match="empty"):
        depth.align_with_normals(np.ones((8, 9)), np.zeros((8, 9, 3)), np.ones((8, 9)), m, np.eye(3), 0.1)
    m[2:5, 2:5] = True
    p = np.ones((8, 9))
    p[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        depth.align_with_normals(p, np.zeros((8, 9, 3)), np.ones((8, 9)), m, np.eye(3), 0.1)


def test_pair_cost_sums_the_used_slots_chunk_by_chunk():
    """The chunked candidate cost equals a plain loop over the first ``count`` pair slots; the
    chunks wholly beyond ``count`` are not read (junk there changes nothing)."""
    import jax.numpy as jnp

    from jmvps.depth._align_normals import _PAIR_CHUNK, _pair_cost

    rng = np.random.default_rng(3)
    n, count = 4 * _PAIR_CHUNK, int(2.5 * _PAIR_CHUNK) + 7
    dp = rng.normal(scale=0.05, size=n).astype(np.float32)
    pp = rng.uniform(1.0, 2.0, n).astype(np.float32)
    gg = rng.normal(scale=0.1, size=n).astype(np.float32)
    ww = rng.uniform(0.0, 1.0, n).astype(np.float32)
    ww[count:] = 0.0  # what _align stores in the unused slots of the last chunk read
    ww[3 * _PAIR_CHUNK:] = 1e6  # a chunk never read
    r = np.array([-0.5, 0.0, 0.3, 2.0, 40.0], np.float32)
    cap = 0.01
    got = np.asarray(_pair_cost(jnp.asarray(r), *(jnp.asarray(a) for a in (dp, pp, gg, ww)), jnp.int32(count), cap))
    def gm(e):
        return cap * e * e / (e * e + cap)

    want = [sum(float(ww[i]) * gm(-float(dp[i]) / (float(pp[i]) + float(rk)) - float(gg[i])) for i in range(count))
            for rk in r]
    np.testing.assert_allclose(got, want, rtol=1e-5)
