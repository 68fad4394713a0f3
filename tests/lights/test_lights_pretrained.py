"""The shipped LCNet weights load, round-trip, and estimate lights of a simulated rig view."""

import dataclasses

import jax
import numpy as np
import pytest

from jmvps import lights
from jmvps.metrics import light_direction_error

@pytest.mark.skipif(not lights.WEIGHTS_PATH.is_file(), reason="shipped weights not written yet")
def test_load_pretrained_and_run_on_a_simulated_view():
    from jmvps import sim

    params, config = lights.load_pretrained()
    assert lights.WEIGHTS_PATH.stat().st_size < 5e6
    assert config.input_size == 128
    # a procedural object never used in training (seed outside the training ranges), default rig
    mesh = sim.make_object("blob", seed=987_654, subdivisions=4)
    cfg = sim.SimConfig(image_size=(120, 136), fx=118.0, fy=112.0, cx=70.3, cy=57.1, num_stops=1, material="matte")
    view, gt = next(sim.simulate_views(mesh, cfg, seed=5))
    est = lights.apply(params, view.images, view.mask, config)
    err = light_direction_error(np.asarray(est.directions), gt.light_directions)
    assert err.mean() < 10.0, err
    est_a = lights.apply(params, view.images, view.mask, dataclasses.replace(config, decode="argmax"))
    assert light_direction_error(np.asarray(est_a.directions), gt.light_directions).mean() < 12.0


def test_save_load_round_trip(tmp_path):
    cfg = lights.LCNetConfig(width=0.125, input_size=32, window=None)
    # The parameters do not depend on the decoding window: initialised with the default window,
    # the config of test_lights_lcnet.py's tiny net, whose compiled init this reuses in a suite run
    # (the init is compiled per config: ~16 s on a loaded 2-core machine).
    params = lights.init_lcnet(jax.random.PRNGKey(0), dataclasses.replace(cfg, window=2))
    size = lights.save_weights(tmp_path / "w.msgpack", params, cfg)
    assert size > 0
    loaded, cfg2 = lights.load_weights(tmp_path / "w.msgpack")
    assert cfg2 == cfg
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded)):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)  # stored as float16
    with pytest.raises(FileNotFoundError):
        lights.load_weights(tmp_path / "missing.msgpack")
