"""The absolute depth scale from the LED ring with fixed (calibrated) intensities
(jmvps.pipeline._light_scale): a rendered matte sphere whose true depth is scaled by a known
factor gives that factor back; the residual is a plain per-pixel least-squares fit's; a factor
outside the grid is refused; wrong intensities bias it (it needs calibrated ones)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import normals as N
from jmvps.normals._lights import pixel_lights
from jmvps.pipeline._light_scale import fixed_intensity_residual, light_depth_scale_jit

from sphere_view import matte_sphere_view


def _view():
    return matte_sphere_view((96, 96), 93.0, 96.0, 47.3, 48.1)


def _lights(depth, e=None):
    images, mask, _, pos, K, e_true, cfg = _view()
    return N.NearLights(jnp.asarray(pos), jnp.asarray(e_true if e is None else e), jnp.float32(cfg.ring.mu),
                        jnp.asarray(depth), jnp.asarray(K), jnp.float32(cfg.distance))


@pytest.mark.parametrize("factor", [0.93, 1.0, 1.08])
def test_recovers_a_known_depth_scale(factor):
    images, mask, depth, *_ = _view()
    s, ok = light_depth_scale_jit(jnp.asarray(images), _lights(depth * np.float32(factor)), jnp.asarray(mask))
    assert bool(ok)
    assert abs(float(s) * factor - 1.0) < 5e-3, (float(s), factor)


def test_outside_the_grid_is_refused():
    images, mask, depth, *_ = _view()
    s, ok = light_depth_scale_jit(jnp.asarray(images), _lights(depth * np.float32(1.3)), jnp.asarray(mask))
    assert not bool(ok) and float(s) == 1.0


def test_wrong_intensities_bias_the_scale():
    # a first-harmonic intensity error around the ring (what an uncalibrated guess looks like)
    images, mask, depth, *_, e, _ = _view()
    theta = 2 * np.pi * np.arange(len(e)) / len(e)
    e_bad = (e * (1.0 + 0.1 * np.cos(theta))).astype(np.float32)
    s_true, _ = light_depth_scale_jit(jnp.asarray(images), _lights(depth), jnp.asarray(mask))
    s_bad, _ = light_depth_scale_jit(jnp.asarray(images), _lights(depth, e_bad), jnp.asarray(mask))
    assert abs(float(s_true) - 1.0) < 5e-3
    assert abs(float(s_bad) - 1.0) > 2 * abs(float(s_true) - 1.0)


def test_residual_is_a_plain_least_squares_fit():
    """At stride 1 with no observation rejected (dark = 0, cos_min = -1 and an outlier bound no
    relative residual reaches) the residual is that of independent per-pixel
    ``numpy.linalg.lstsq`` fits of ``I_k = e_k g_k (l_k . b)`` over every positive observation."""
    images, mask, depth, pos, K, e, cfg = _view()
    lights = _lights(depth)
    s = np.float32(1.02)
    r = float(fixed_intensity_residual(jnp.asarray(images), lights, jnp.asarray(mask), s, stride=1, dark=0.0,
                                       cos_min=-1.0, outlier=1e30))
    unit = lights._replace(depth=jnp.asarray(s * depth), intensities=jnp.ones_like(lights.intensities))
    d, gain = (np.asarray(a, np.float64) for a in pixel_lights(unit, mask.shape))
    obs = np.moveaxis(images, 0, -1).astype(np.float64)
    m = mask & (depth > 0)
    num = den = 0.0
    for i, j in zip(*np.nonzero(m)):
        u = obs[i, j] > 0
        A = (e[:, None] * gain[i, j][:, None] * d[i, j])[u]
        y = obs[i, j][u]
        b = np.linalg.lstsq(A, y, rcond=None)[0] if u.sum() >= 3 else np.zeros(3)  # too few: no fit
        num += np.sum((y - A @ b) ** 2)
        den += np.sum(y**2)
    assert r == pytest.approx(np.sqrt(num / den), rel=2e-3)
    # and the rejection of unlit / inconsistent observations lowers it
    r_default = float(fixed_intensity_residual(jnp.asarray(images), lights, jnp.asarray(mask), s, stride=1))
    assert r_default < r


# ------------------------------------------------------------------ in the pipeline
# (both engines with the default light_depth_scale="depth", and the first view's metric depth:
# tests/pipeline/test_step.py, test_step_matches_session and test_first_view_depth_is_metric)


def test_config_checks_light_depth_scale():
    from jmvps import pipeline

    assert pipeline.PipelineConfig(light_depth_scale="depth").light_depth_scale == "depth"
    with pytest.raises(ValueError, match="light_depth_scale"):
        pipeline.PipelineConfig(light_depth_scale="on")
    with pytest.raises(ValueError, match="calibrate_intensities"):
        pipeline.PipelineConfig(light_depth_scale="lights", calibrate_intensities=False)
    with pytest.raises(ValueError, match="near"):
        pipeline.PipelineConfig(light_depth_scale="lights", light_model="distant")
