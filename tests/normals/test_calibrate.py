"""LED intensity self-calibration (near-field rig) on a simulated Lambertian view."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import sim
from jmvps.normals import NearLights, calibrate_intensities, estimate_normals


@pytest.fixture(scope="module")
def lambertian_view():
    config = sim.SimConfig(image_size=(72, 88), fx=80.0, fy=84.0, cx=45.3, cy=34.1, num_stops=1,
                           material="lambertian", read_noise=0.0, full_well=1e9)
    mesh = sim.make_object("blob", seed=3, radius=config.object_radius)
    cap, gt = sim.simulate_capture(mesh, config, seed=0)
    e_true = np.asarray(config.ring.led_intensities(config.fired_led_ids), np.float64)
    return cap, gt.views[0], e_true


MU = float(sim.LedRing().mu)  # the fixture's ring is the default one


def _lights(cap, g, e):
    return NearLights(jnp.asarray(cap.led_positions, jnp.float32), jnp.asarray(e, jnp.float32), MU,
                      jnp.asarray(g.depth), jnp.asarray(cap.K, jnp.float32), 0.1)


def _angle(a, b, mask):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)))[mask]


def test_recovers_first_harmonic_intensity_error(lambertian_view):
    cap, g, e_true = lambertian_view
    L = len(e_true)
    theta = 2 * np.pi * np.arange(L) / L
    e0 = e_true * (1 + 0.08 * np.cos(theta - 0.7)) * 3.0  # a tilt-like error and a common scale
    cal = calibrate_intensities(np.asarray(cap.views[0].images), _lights(cap, g, e0), g.mask)
    ratio = np.asarray(cal.intensities) / e_true
    assert np.all(np.isfinite(ratio))
    assert np.max(np.abs(ratio / np.exp(np.mean(np.log(ratio))) - 1)) < 0.01
    # the common scale is that of the initial guess (geometric mean kept)
    np.testing.assert_allclose(np.exp(np.mean(np.log(np.asarray(cal.intensities)))), np.exp(np.mean(np.log(e0))), rtol=1e-4)
    key = jax.random.PRNGKey(0)
    images = jnp.asarray(cap.views[0].images)
    before, _ = estimate_normals(images, _lights(cap, g, e0), jnp.asarray(g.mask), key=key, method="least_squares", K=cap.K)
    after, _ = estimate_normals(images, cal.lights, jnp.asarray(g.mask), key=key, method="least_squares", K=cap.K)
    err_before = _angle(np.asarray(before), g.normals, g.mask).mean()
    err_after = _angle(np.asarray(after), g.normals, g.mask).mean()
    assert err_after < 0.5 * err_before, (err_before, err_after)


def test_exact_intensities_stay(lambertian_view):
    cap, g, e_true = lambertian_view
    cal = calibrate_intensities(np.asarray(cap.views[0].images), _lights(cap, g, e_true), g.mask)
    np.testing.assert_allclose(np.asarray(cal.intensities), e_true, rtol=5e-3)
    assert float(cal.residual) < 0.05 and int(cal.num_used) > 0


def test_bad_input(lambertian_view):
    cap, g, e_true = lambertian_view
    images = np.asarray(cap.views[0].images)
    with pytest.raises(ValueError, match="images must be"):
        calibrate_intensities(images[:, :10], _lights(cap, g, e_true), g.mask)
    with pytest.raises(ValueError, match="LEDs"):
        calibrate_intensities(images, _lights(cap, g, e_true[:7])._replace(positions=jnp.asarray(cap.led_positions[:7])), g.mask)
    with pytest.raises(ValueError, match="settings"):
        calibrate_intensities(images, _lights(cap, g, e_true), g.mask, iterations=0)


def _full_grid_calibration(images, lights, mask, iterations=4, dark=0.05, cos_min=0.1, outlier=0.25):
    """The calibration as first written: every pixel of the grid in each sum (weight 0 outside
    the mask), the reference of the chunked sums over the mask's pixels."""
    from jmvps.normals._calibrate import _residual_and_jacobian, _solve_b
    from jmvps.normals._lights import pixel_lights

    e0 = jnp.asarray(lights.intensities, jnp.float32)
    d, gain = pixel_lights(lights._replace(intensities=jnp.ones_like(e0)), mask.shape)
    obs = jnp.moveaxis(jnp.asarray(images, jnp.float32), 0, -1)
    m = mask[..., None] & jnp.isfinite(obs) & (obs > 0)
    obs = jnp.where(m, obs, 0.0)
    bright = obs >= dark * jnp.max(obs, axis=-1, keepdims=True)
    w0 = (m & bright).astype(jnp.float32)
    obs = obs / jnp.maximum(jnp.sum(w0 * obs) / jnp.maximum(jnp.sum(w0), 1.0), 1e-12)

    def weights(log_e):
        b = _solve_b(log_e, w0, obs, gain, d)[0]
        shade = jnp.einsum("hwli,hwi->hwl", d, b)
        cos = shade / jnp.maximum(jnp.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
        pred = jnp.exp(log_e) * gain * jnp.maximum(shade, 0.0)
        rel = jnp.abs(obs - pred) / jnp.maximum(pred, 1e-12)
        return (m & bright & (jnp.sum(w0, -1, keepdims=True) >= 3) & (cos > cos_min) & (rel < outlier)).astype(jnp.float32)

    L = e0.shape[0]
    log_e = jnp.log(e0)
    for it in range(iterations):
        if it in (0, iterations // 2):
            w = weights(log_e)
        r, J = _residual_and_jacobian(log_e, w, obs, gain, d)
        JtJ = J.T @ J
        JtJ = JtJ + 1e-6 * jnp.trace(JtJ) / L * jnp.eye(L) + jnp.trace(JtJ) / L**2 * jnp.ones((L, L))
        step = -jnp.linalg.solve(JtJ, J.T @ r)
        log_e = log_e + jnp.clip(step - jnp.mean(step), -0.2, 0.2)
    return np.asarray(jnp.exp(log_e)), float(jnp.sum(w))


@pytest.mark.parametrize("chunk", [97, 1024])
def test_chunked_sums_equal_the_full_grid(lambertian_view, monkeypatch, chunk):
    """Summing over chunks of the mask's pixels gives the full-grid calibration (float32
    summation order only); chunk 97: many chunks, the last one partly padding."""
    from jmvps.normals import _calibrate

    cap, g, e_true = lambertian_view
    L = len(e_true)
    e0 = e_true * (1 + 0.06 * np.cos(2 * np.pi * np.arange(L) / L - 0.3))
    images, lights = np.asarray(cap.views[0].images), _lights(cap, g, e0)
    mask = g.mask & (np.arange(g.mask.shape[1]) < 0.8 * g.mask.shape[1])  # not the whole object
    if chunk == 97:
        assert mask.sum() % chunk and mask.sum() > 3 * chunk
    monkeypatch.setattr(_calibrate, "_CHUNK", chunk)
    got = jax.jit(_calibrate._calibrate.__wrapped__, static_argnums=(3, 4, 5, 6))(
        jnp.asarray(images), lights, jnp.asarray(mask), 4, 0.05, 0.1, 0.25)
    want, used = _full_grid_calibration(images, lights, jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(got[0]), want, rtol=2e-6)
    assert int(got[2]) == int(used)
