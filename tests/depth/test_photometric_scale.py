"""Metric depth scale from the near-field LED ring (jmvps.depth.photometric_depth_scale): a
rendered matte sphere with its true depth scaled by a known factor gives that factor back; the
residual curve is the LED self-calibration's residual at each grid scale; bad settings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import depth as D
from jmvps import normals as N

from sphere_view import matte_sphere_view


def _view():
    return matte_sphere_view((128, 128), 124.2, 128.0, 63.2, 64.1)


def _lights(depth):
    images, mask, _, pos, K, e, cfg = _view()
    # intensities 20 % off on half the LEDs: the calibration inside must fit them out
    e = e * np.where(np.arange(len(e)) % 2 == 0, 1.2, 1.0).astype(np.float32)
    return N.NearLights(jnp.asarray(pos), jnp.asarray(e), jnp.float32(cfg.ring.mu), jnp.asarray(depth), jnp.asarray(K),
                        jnp.float32(cfg.distance))


_scale = jax.jit(lambda images, lights, mask: D.photometric_depth_scale(images, lights, mask))


@pytest.mark.parametrize("factor", [0.95, 1.0, 1.06])
def test_recovers_a_known_depth_scale(factor):
    images, mask, depth, *_ = _view()
    res = _scale(jnp.asarray(images), _lights(depth * np.float32(factor)), jnp.asarray(mask))
    assert bool(res.valid)
    # the estimate undoes the factor (measured: within 0.1 % at 128 px, 0.7 % at 72 px, 0.005 % at 250 px)
    assert abs(float(res.scale) * factor - 1.0) < 5e-3, (float(res.scale), factor)
    assert float(res.contrast) > 0.02


def test_residual_curve_is_the_calibration_residual():
    images, mask, depth, *_ = _view()
    lights = _lights(depth)
    res = _scale(jnp.asarray(images), lights, jnp.asarray(mask))
    for s, r in zip(np.asarray(res.scales)[::8], np.asarray(res.residuals)[::8]):
        cal = N.calibrate_intensities(jnp.asarray(images), lights._replace(depth=jnp.asarray(depth) * jnp.float32(s)),
                                      jnp.asarray(mask), stride=2)
        np.testing.assert_allclose(r, float(cal.residual), rtol=1e-4)
    # the last grid brackets the minimum
    i = int(np.argmin(np.asarray(res.residuals)))
    assert 0 < i < len(res.residuals) - 1


def test_no_interior_minimum_is_not_valid():
    images, mask, depth, *_ = _view()
    # the depth 30 % too far: the true scale lies outside the +-10 % grid
    res = _scale(jnp.asarray(images), _lights(depth * np.float32(1.3)), jnp.asarray(mask))
    assert not bool(res.valid) and float(res.scale) == 1.0


@pytest.mark.parametrize("kw", [dict(num=4), dict(num=8), dict(span=0.0), dict(span=0.6), dict(refine=-1)])
def test_bad_settings(kw):
    images, mask, depth, *_ = _view()
    with pytest.raises(ValueError):
        D.photometric_depth_scale(images, _lights(depth), mask, **kw)
