"""The depth-prior stages inside an outer ``jax.jit`` with every array traced: same numbers as the
eager calls, static shapes, eager input checks skipped under a trace; the exact order statistics
behind the robust fits against a plain sort."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import depth as D
from jmvps.depth._order import _masked_median, _masked_order_statistics
from tolerances import TOL

from test_depth_align_normals import _sphere

from test_depth_prior import H, W  # noqa: E402
from test_depth_prior import _scene as _scene64


def _scene(seed=0):
    z, mask = _scene64(seed)  # the prior tests' scene, in float32
    return z.astype(np.float32), mask


@pytest.mark.parametrize("case", ["normal", "ties", "tiny", "empty", "one"])
def test_order_statistics_match_a_plain_sort(case):
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((17, 23)) * 10.0 ** rng.uniform(-4, 4, (17, 23))).astype(np.float32)
    m = rng.uniform(size=x.shape) < 0.6
    if case == "ties":
        x = np.round(x).astype(np.float32)
    elif case == "tiny":
        x = (x * 1e-38).astype(np.float32)  # subnormals
    elif case == "empty":
        m[:] = False
    elif case == "one":
        m[:] = False
        m[4, 5] = True
    vals = np.sort(x[m])
    n = len(vals)
    ranks = np.array([0, n // 3, max(n - 1, 0), n + 5])  # the last is clipped to n - 1
    got = np.asarray(jax.jit(_masked_order_statistics)(x, m, ranks))
    want = vals[np.clip(ranks, 0, max(n - 1, 0))] if n else np.zeros(4, np.float32)
    np.testing.assert_array_equal(got, want)
    if case != "tiny":  # XLA's CPU arithmetic flushes subnormal sums to zero
        want_med = np.float32(0.5) * (vals[(n - 1) // 2] + vals[n // 2]) if n else 0.0
        assert float(jax.jit(_masked_median)(x, m)) == float(want_med)


@pytest.mark.parametrize("robust", [False, True])
def test_align_depth_prior_under_outer_jit_matches_eager(robust):
    z, m = _scene(1)
    rng = np.random.default_rng(2)
    p = (1.7 / z + 3.0 + 0.05 * rng.standard_normal(z.shape)).astype(np.float32)
    p[5:8, 10:20] += 40.0  # an outlier region
    ref = np.where(rng.uniform(size=z.shape) < 0.8, z, 0.0).astype(np.float32)
    a0 = D.align_depth_prior(p, ref, m, robust=robust)
    a1 = jax.jit(lambda p, r, m: D.align_depth_prior(p, r, m, robust=robust))(p, ref, m)
    for x0, x1 in zip(a0, a1):
        np.testing.assert_allclose(np.asarray(x1), np.asarray(x0), **TOL[np.float32])
    d = jax.jit(lambda p, m, s, t: D.inverse_depth_to_depth(s * p + t, m))(p, m, a0.scale, a0.shift)
    np.testing.assert_allclose(np.asarray(d), np.asarray(a0.depth), **TOL[np.float32])


@pytest.mark.parametrize("extent", [None, 0.02])
def test_align_to_standoff_under_outer_jit_matches_eager(extent):
    z, m = _scene(4)
    p = (2.0 / z).astype(np.float32)
    a0 = D.align_to_standoff(p, m, 0.1, depth_extent=extent)
    f = jax.jit(lambda p, m, dist, e: D.align_to_standoff(p, m, dist, depth_extent=e))
    a1 = f(p, m, jnp.float32(0.1), None if extent is None else jnp.float32(extent))
    for x0, x1 in zip(a0, a1):
        np.testing.assert_allclose(np.asarray(x1), np.asarray(x0), **TOL[np.float32])
    # the median of the aligned inverse depth is 1 / distance (plain numpy)
    assert np.median(1.0 / np.asarray(a0.depth)[m]) == pytest.approx(10.0, rel=1e-5)


def test_traced_calls_skip_the_value_checks():
    z, m = _scene(5)
    p = (1.0 / z).astype(np.float32)
    p[6, 6] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        D.align_depth_prior(p, z, m)
    a = jax.jit(lambda p, r, m: D.align_depth_prior(p, r, m))(p, z, m)  # no error under jit
    assert not np.all(np.isfinite(np.asarray(a.depth)[m]))  # the NaN propagates (documented)
    with pytest.raises(ValueError, match="NaN"):
        D.align_to_standoff(p, m, 0.1)


def test_depth_net_prediction_under_outer_jit_matches_eager():
    model = D.DepthModel(D.DepthNetConfig(input_size=32, widths=(8, 8, 8, 8), decoder_width=8, groups=4))
    params = model.init(jax.random.PRNGKey(0))
    z, m = _scene(6)
    image = (0.5 + 0.3 * np.sin(np.arange(H * W).reshape(H, W) / 7.0)).astype(np.float32)
    y0 = model.predict(params, image, m)
    y1 = jax.jit(lambda prm, im, mk: model.predict(prm, D.median_image(jnp.stack([im, im * 2, im * 0.5])), mk))(params, image, m)
    np.testing.assert_allclose(np.asarray(y1), np.asarray(y0), **TOL[np.float32])
    assert np.all(np.asarray(y1)[~m] == 0)


def _sphere_inputs():
    Hs, Ws = 40, 52
    K = np.array([[46.0, 0, 25.2], [0, 43.0, 19.1], [0, 0, 1]], np.float32)
    z, n, msk = _sphere(K, Hs, Ws, np.array([0.002, -0.001, 0.1]), 0.04)
    p = np.where(msk, 3.0 / np.where(msk, z, 1) - 20.0, 0).astype(np.float32)
    conf = np.where(msk, 0.9, 0.0).astype(np.float32)
    return p, n.astype(np.float32), conf, msk, K, z


@pytest.mark.parametrize("reference", [False, True])
def test_align_with_normals_under_outer_jit_matches_eager(reference):
    p, n, conf, msk, K, z = _sphere_inputs()
    ref_mask = msk.copy()
    ref_mask[:, :20] = False
    kw = dict(reference_depth=z, reference_mask=ref_mask) if reference else {}
    d0, i0 = D.align_with_normals(p, n, conf, msk, K, 0.1, max_pairs=4000, **kw)

    @jax.jit
    def f(p, n, conf, msk, K, standoff, z, ref_mask):
        kw = dict(reference_depth=z, reference_mask=ref_mask) if reference else {}
        return D.align_with_normals(p, n, conf, msk, K, standoff, max_pairs=4000, **kw)

    d1, i1 = f(p, n, conf, msk, K, jnp.float32(0.1), z, ref_mask)
    np.testing.assert_allclose(np.asarray(d1), d0, **TOL[np.float32])
    assert bool(i1["from_reference"]) == reference == i0["from_reference"]
    for k in ("ratio", "scale", "residual"):
        assert float(i1[k]) == pytest.approx(i0[k], rel=1e-5)


def test_align_with_normals_pair_capacity_is_counted():
    p, n, conf, msk, K, z = _sphere_inputs()
    # the pairs of neighbouring valid pixels, counted plainly (all sphere pixels face the camera)
    pairs = int((msk[:, 1:] & msk[:, :-1]).sum() + (msk[1:, :] & msk[:-1, :]).sum())
    _, full = D.align_with_normals(p, n, conf, msk, K, 0.1)
    assert full["num_pairs"] == pairs and full["dropped_pairs"] == 0
    d, cut = jax.jit(lambda p: D.align_with_normals(p, n, conf, msk, K, 0.1, max_pairs=pairs - 100))(p)
    assert int(cut["dropped_pairs"]) == 100 and int(cut["num_pairs"]) == pairs - 100
    assert float(cut["ratio"]) == pytest.approx(full["ratio"], rel=2e-2) and np.all(np.isfinite(np.asarray(d)))


def test_align_with_normals_traced_needs_a_standoff():
    p, n, conf, msk, K, z = _sphere_inputs()
    with pytest.raises(ValueError, match="standoff"):
        jax.jit(lambda z: D.align_with_normals(p, n, conf, msk, K, reference_depth=z, reference_mask=msk))(z)


def test_order_statistics_gradient_is_that_of_a_sort():
    """The selected element is gathered from ``x``: its gradient is the indicator of that pixel,
    as through ``jnp.sort`` (align_to_standoff's scale is differentiable in the prior)."""
    rng = np.random.default_rng(8)
    x = rng.standard_normal((9, 11)).astype(np.float32)
    m = rng.uniform(size=x.shape) < 0.7
    g = np.asarray(jax.grad(lambda x: _masked_median(x, m))(jnp.asarray(x)))
    ref = np.asarray(jax.grad(lambda x: jnp.median(x[m]))(jnp.asarray(x)))
    np.testing.assert_allclose(g, ref, **TOL[np.float32])


def test_median_over_axis_matches_jnp_median():
    from jmvps.depth._order import median_over_axis

    rng = np.random.default_rng(9)
    for L in (3, 8):
        x = rng.standard_normal((L, 6, 7)).astype(np.float32)
        x[:, 0, 0] = 1.0  # ties
        x[1, 2, 3] = np.nan
        np.testing.assert_array_equal(np.asarray(jax.jit(lambda x: median_over_axis(x, 0))(x)), np.asarray(jnp.median(x, axis=0)))
