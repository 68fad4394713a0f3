"""The LED-ring prior: exact on ring directions, reduces per-LED noise, matches scipy, bad input."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from jmvps import lights, sim


def _angle_deg(a, b):
    # atan2(|a x b|, a . b) in float64: arccos of a float32 dot product cannot resolve 0.01 deg
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def _true_directions(positions, centre):
    v = positions - centre[None]
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_exact_on_the_rig_with_an_off_axis_centre():
    ring = sim.LedRing(radius=0.04)
    c = np.array([0.006, -0.004, 0.11])
    d = _true_directions(ring.positions(), c)
    fit = lights.fit_ring(d)
    assert np.max(_angle_deg(np.asarray(fit.directions), d)) < 0.01
    a, b, r, phi = np.asarray(fit.params)
    np.testing.assert_allclose([a, b, r], [c[0] / c[2], c[1] / c[2], 0.04 / c[2]], atol=2e-4)
    assert abs(np.angle(np.exp(1j * phi))) < 1e-3
    assert int(fit.orientation) == 1


def test_clockwise_slots_rotated_phase_and_subsets():
    ring = sim.LedRing(radius=0.03)
    c = np.array([-0.002, 0.003, 0.09])
    rot = 0.4
    pos = ring.positions()
    R = np.array([[np.cos(rot), -np.sin(rot), 0.0], [np.sin(rot), np.cos(rot), 0.0], [0.0, 0.0, 1.0]])
    d = _true_directions((pos @ R.T)[::-1], c)  # rotated ring, slots running the other way
    fit = lights.fit_ring(d)
    assert int(fit.orientation) == -1
    assert np.max(_angle_deg(np.asarray(fit.directions), d)) < 0.01
    ids = sim.select_leds(3)
    sub = _true_directions(pos[list(ids)], c)
    fit3 = lights.fit_ring(sub, slots=ids, num_slots=8)
    assert np.max(_angle_deg(np.asarray(fit3.directions), sub)) < 0.01
    # the same three directions read as 3 consecutive slots of a 3-LED ring are not a ring
    assert float(lights.fit_ring(sub).rms_deg) > 1.0


def test_reduces_independent_per_led_noise():
    rng = np.random.default_rng(0)
    ring = sim.LedRing()
    raw, fitted = [], []
    for _ in range(40):
        c = np.array([*rng.normal(0.0, 0.005, 2), rng.uniform(0.08, 0.12)])
        d = _true_directions(ring.positions(), c)
        noisy = d + rng.normal(0.0, np.radians(4.0) / np.sqrt(2.0), d.shape)
        fit = lights.fit_ring(noisy)
        raw.append(_angle_deg(noisy, d).mean())
        fitted.append(_angle_deg(np.asarray(fit.directions), d).mean())
    # 16 numbers, 4 parameters: the projection keeps about sqrt(4 / 16) of the error
    assert np.mean(fitted) < 0.65 * np.mean(raw)


def _ring(p, angles, s):
    t = p[3] + s * angles
    v = np.stack([p[2] * np.cos(t) - p[0], p[2] * np.sin(t) - p[1], -np.ones_like(t)], axis=1)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_matches_a_plain_scipy_least_squares():
    rng = np.random.default_rng(1)
    ring = sim.LedRing()
    angles = 2.0 * np.pi * np.arange(8) / 8
    for _ in range(5):
        c = np.array([*rng.normal(0.0, 0.01, 2), 0.1])
        d = _true_directions(ring.positions(), c) + rng.normal(0.0, 0.05, (8, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        fit = lights.fit_ring(d)
        ref = least_squares(lambda p: (_ring(p, angles, 1.0) - d).ravel(), np.array([0.0, 0.0, 0.4, 0.0]))
        np.testing.assert_allclose(np.asarray(fit.directions), _ring(ref.x, angles, 1.0), atol=2e-4)


def test_weights_ignore_an_outlier():
    ring = sim.LedRing()
    c = np.array([0.003, 0.0, 0.1])
    d = _true_directions(ring.positions(), c)
    bad = d.copy()
    bad[2] = [0.6, 0.0, -0.8]
    w = np.ones(8)
    w[2] = 0.0
    fit = lights.fit_ring(bad, weights=w)
    assert np.max(_angle_deg(np.asarray(fit.directions), d)) < 0.01
    assert np.max(_angle_deg(np.asarray(lights.fit_ring(bad).directions), d)) > 0.1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(directions=np.ones((2, 3))), "L >= 3"),
        (dict(directions=np.ones((8, 2))), "L >= 3"),
        (dict(directions=np.full((8, 3), np.nan)), "non-finite"),
        (dict(directions=np.ones((8, 3)), slots=[0, 0, 1, 2, 3, 4, 5, 6]), "distinct"),
        (dict(directions=np.ones((3, 3)), slots=[0, 3, 8], num_slots=8), r"\[0, 8\)"),
        (dict(directions=np.ones((8, 3)), weights=-np.ones(8)), "non-negative"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        lights.fit_ring(**kwargs)
