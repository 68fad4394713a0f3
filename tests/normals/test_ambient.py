"""Room light estimated from a stop's LED images (no dark frame): jmvps.normals.estimate_ambient."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import sim
from jmvps.io import led_images
from jmvps.normals import NearLights, estimate_ambient, estimate_normals, subtract_ambient

CONFIG = sim.SimConfig(image_size=(72, 88), fx=80.0, fy=84.0, cx=45.3, cy=34.1, num_stops=1,
                       material="lambertian", read_noise=0.0, full_well=1e9, exposure=0.3, dark_frame=True)
MESH = sim.make_object("blob", seed=3, radius=CONFIG.object_radius)


def _view(external):
    cap, gt = sim.simulate_capture(MESH, dataclasses.replace(CONFIG, external_lights=external), seed=0)
    g = gt.views[0]
    e = np.asarray(CONFIG.ring.led_intensities(CONFIG.fired_led_ids)) * cap.meta["exposure"]
    lights = NearLights(jnp.asarray(cap.led_positions, jnp.float32), jnp.asarray(e, jnp.float32), float(CONFIG.ring.mu),
                        jnp.asarray(g.depth), jnp.asarray(cap.K, jnp.float32), 0.1)
    return cap.views[0], g, lights, cap.K


def _error(images, lights, g, K):
    n, _ = estimate_normals(jnp.asarray(images), lights, jnp.asarray(g.mask), key=jax.random.PRNGKey(0),
                            method="least_squares", K=K)
    return np.degrees(np.arccos(np.clip(np.sum(np.asarray(n) * g.normals, -1), -1, 1)))[g.mask].mean()


def test_recovers_the_room_light_and_the_normals():
    view, g, lights, K = _view(2)
    m = g.mask
    a = np.asarray(estimate_ambient(view.images, lights, m))
    level = view.images[:, m].mean()
    assert view.ambient[m].mean() > 0.1 * level  # the room light is a large part of the images
    assert np.all(a >= 0) and np.all(a[~m] == 0)
    # against the simulator's dark frame (the room light alone)
    assert np.abs(a[m] - view.ambient[m]).mean() < 0.02 * level  # measured 0.009
    raw = _error(view.images, lights, g, K)
    est = _error(subtract_ambient(view.images, a), lights, g, K)
    dark = _error(led_images(view), lights, g, K)
    assert raw > 8.0 and est < 1.5 and dark < est, (raw, est, dark)  # measured 18.6 / 0.96 / 0.01 deg


def test_no_room_light_estimates_next_to_nothing():
    view, g, lights, K = _view(0)
    m = g.mask
    a = np.asarray(estimate_ambient(view.images, lights, m))
    assert a[m].mean() < 0.002 * view.images[:, m].mean()
    assert _error(subtract_ambient(view.images, a), lights, g, K) < _error(view.images, lights, g, K) + 0.05


def test_jit_and_bad_input():
    view, g, lights, K = _view(1)
    a = estimate_ambient(view.images, lights, g.mask)
    b = jax.jit(estimate_ambient)(jnp.asarray(view.images), lights, jnp.asarray(g.mask))
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="L >= 4"):
        estimate_ambient(view.images[:3], lights, g.mask)
    with pytest.raises(ValueError, match=r"mask must have shape \(72, 88\)"):
        estimate_ambient(view.images, lights, g.mask[:, :80])
    with pytest.raises(ValueError, match="sigma must be > 0"):
        estimate_ambient(view.images, lights, g.mask, sigma=0.0)
    dark = view.images.copy()
    dark[:, g.mask] = 0.0  # all-dark pixels: no fit anywhere, 0 and never NaN
    assert np.all(np.asarray(estimate_ambient(dark, lights, g.mask)) == 0.0)
