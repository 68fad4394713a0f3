"""One simulated stop of the matte sphere on the default LED ring, shared by the tests of the
depth scale from the LED cue (tests/depth/test_photometric_scale.py,
tests/pipeline/test_light_scale.py)."""

import functools

import numpy as np

from jmvps import sim


@functools.lru_cache(maxsize=None)
def matte_sphere_view(image_size, fx, fy, cx, cy):
    """``(images, mask, depth, led_positions, K, led_intensities, SimConfig)`` of one stop (float32
    arrays; the true intensities of the fired LEDs)."""
    cfg = sim.SimConfig(num_stops=1, image_size=image_size, fx=fx, fy=fy, cx=cx, cy=cy, material="matte")
    capture, gt = sim.simulate_capture(sim.make_object("sphere", seed=0, radius=cfg.object_radius), cfg, seed=0, progress=False)
    e = cfg.ring.led_intensities(cfg.fired_led_ids)
    return (np.asarray(capture.views[0].images, np.float32), gt.views[0].mask, gt.views[0].depth.astype(np.float32),
            np.asarray(capture.led_positions, np.float32), np.asarray(capture.K, np.float32), np.asarray(e, np.float32), cfg)
