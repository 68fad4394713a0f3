"""``PipelineConfig.later_scale="photometric"``: each later view's absolute near-field depth scale
(the step's ``_absolute_log_scale``, shared by both engines) undoes a known scale error of a
rendered matte sphere's true depth, refuses corrections beyond its limit, and the config checks
the option."""

import functools

import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import normals as N
from jmvps import pipeline, sim
from jmvps.pipeline import _step


@functools.lru_cache(maxsize=None)
def _view():
    cfg = sim.SimConfig(num_stops=1, image_size=(96, 96), fx=92.0, fy=95.0, cx=47.3, cy=48.1, material="matte")
    capture, gt = sim.simulate_capture(sim.make_object("sphere", seed=0, radius=cfg.object_radius), cfg, seed=0, progress=False)
    e = np.asarray(cfg.ring.led_intensities(cfg.fired_led_ids), np.float32)
    lights = N.NearLights(jnp.asarray(capture.led_positions, jnp.float32), jnp.asarray(e), jnp.float32(cfg.ring.mu),
                          jnp.asarray(gt.views[0].depth, jnp.float32), jnp.asarray(capture.K, jnp.float32),
                          jnp.float32(cfg.distance))
    return jnp.asarray(capture.views[0].images, jnp.float32), lights, jnp.asarray(gt.views[0].mask)


@pytest.mark.parametrize("factor", [0.96, 1.05])
def test_absolute_scale_undoes_a_depth_scale_error(factor):
    images, lights, mask = _view()
    log_s, good = _step.absolute_log_scale_jit(images, lights._replace(depth=lights.depth * np.float32(factor)), mask)
    assert bool(good)
    # the corrected depth is the true one within 1 % at 96 px (photometric_depth_scale's own test:
    # 0.1 % at 128 px, 0.7 % at 72 px)
    assert abs(float(np.exp(float(log_s))) * factor - 1.0) < 1e-2, (float(log_s), factor)


def test_absolute_scale_beyond_its_limit_is_refused():
    images, lights, mask = _view()
    # a 20 % error: the photometric grid (+-10 %) has no interior minimum or |log s| > 0.1
    log_s, good = _step.absolute_log_scale_jit(images, lights._replace(depth=lights.depth * np.float32(1.2)), mask)
    assert not bool(good) and float(log_s) == 0.0


def test_config_checks_later_scale():
    assert pipeline.PipelineConfig(later_scale="photometric").later_scale == "photometric"
    with pytest.raises(ValueError, match="later_scale"):
        pipeline.PipelineConfig(later_scale="model")
