"""``jmvps.step``: the per-view pipeline as one jitted function, against the Session's per-view path.

A tiny capture (64 x 64 px, 4 stops, a 64^3 volume, S = 2 MC samples) with the shipped networks;
the Session runs the same stages as separate jitted calls with host glue, so both must give the
same poses, depths and codes up to float32 rounding differences of the two programs.
"""

import dataclasses

import jax
import numpy as np
import pytest

import jmvps
from jmvps import pipeline, sim
from jmvps.geometry import rotation_angle

CONFIG = pipeline.PipelineConfig(tsdf_resolution=64, num_samples=2, drift="none")


@pytest.fixture(scope="module")
def capture():
    cfg = dataclasses.replace(sim.SimConfig(), num_stops=4, image_size=(64, 64), fx=62.0, fy=60.0, cx=31.7, cy=32.4)
    mesh = sim.make_object("sculpture", seed=0)
    return sim.simulate_capture(mesh, cfg, seed=0)


@pytest.fixture(scope="module")
def models():
    return pipeline.load_models(CONFIG)


@pytest.fixture(scope="module")
def stepped(capture, models):
    cap, _ = capture
    params = pipeline.step_params(cap.K, cap.image_size, cap.led_positions, config=CONFIG, models=models)
    state = pipeline.init_state(params)
    outs, compiles = [], []
    for v in cap.views:
        with pipeline.CompileCounter() as cc:
            state, out = jmvps.step(params, state, pipeline.StepView.from_view(v))
            out = jax.tree_util.tree_map(np.asarray, out)
        outs.append(out)
        compiles.append(cc.count)
    return params, state, outs, compiles


def test_step_compiles_once(stepped):
    _, _, _, compiles = stepped
    assert compiles[0] > 0
    assert compiles[1:] == [0] * (len(compiles) - 1), compiles


def test_step_can_enter_the_persistent_compilation_cache(capture, stepped):
    """No host callback in the step's program: JAX never writes a program holding one to its
    persistent compilation cache (the CLI turns that cache on, so that a run after the first
    skips most of the compilation)."""
    from jmvps.pipeline import _step

    cap, _ = capture
    params, state, _, _ = stepped
    text = _step._step_jit.lower(params, state, pipeline.StepView.from_view(cap.views[0])).as_text()
    assert "callback" not in text


def test_step_matches_session(capture, models, stepped):
    # (accuracy against the ground truth is measured at full size by benchmarks/ and evaluate/:
    # on this 64-px capture sim(3) ICP leaves 1-3 deg, worse than the odometry it starts from)
    cap, gt = capture
    _, state, outs, _ = stepped
    stages = dataclasses.replace(CONFIG, engine="stages")
    session = pipeline.Session(cap.K, cap.image_size, stages, models, led_positions=cap.led_positions)
    assert not session.uses_step
    for v, g in zip(cap.views, gt.views):
        session.process(v, g)
    for r, o in zip(session.results, outs):
        assert int(o.code) == r.code
        assert bool(o.fused) == r.fused
        dR = np.degrees(float(rotation_angle(np.asarray(o.T_world_cam[:3, :3] @ r.T_world_cam[:3, :3].T, np.float32))))
        dt = np.linalg.norm(o.T_world_cam[:3, 3] - r.T_world_cam[:3, 3])
        m = r.depth > 0
        assert np.array_equal(o.depth > 0, m)
        rel = np.median(np.abs(o.depth[m] - r.depth[m]) / r.depth[m])
        # float32 rounding differs between the one program and the separate ones, and ICP and
        # the fusion amplify it from view to view (measured: 0.004 / 0.03 / 0.04 deg, 0.007 /
        # 0.05 / 0.06 mm, depth 3e-5 / 4e-4 / 3e-4 for views 1-3); a logic difference (a pass,
        # the pooling, a scale) moves the depth by percent and the pose by tenths of a degree
        assert dR < 0.1 and dt < 2e-4 and rel < 2e-3, (r.index, dR, dt, rel)
        np.testing.assert_allclose(o.light_directions, r.light_directions, atol=1e-5)
        np.testing.assert_allclose(o.light_intensities, r.light_intensities, rtol=1e-5)
    assert int(state.num_fused) == sum(r.fused for r in session.results) == len(outs)


def test_first_view_depth_is_metric(stepped):
    """The first view's refined depth at its absolute scale from the LED ring's inverse-square
    cue (``light_depth_scale="depth"``, the default), on a capture 5 % closer than the config's
    stand-off guess (0.10 m): within 1.5 % on this 64-px capture (measured 0.4 %), where the
    stand-off guess alone (``light_depth_scale="off"``) is 5.1 % off."""
    params, _, _, _ = stepped
    assert CONFIG.light_depth_scale == "depth" and CONFIG.standoff == 0.10
    cfg = dataclasses.replace(sim.SimConfig(), num_stops=1, image_size=(64, 64), fx=62.0, fy=60.0, cx=31.7, cy=32.4,
                              distance=0.095)
    cap, gt = sim.simulate_capture(sim.make_object("sculpture", seed=0), cfg, seed=0)
    _, out = jmvps.step(params, pipeline.init_state(params), pipeline.StepView.from_view(cap.views[0]))
    d, g = np.asarray(out.depth), gt.views[0]
    m = (d > 0) & g.mask
    assert m.sum() > 500
    assert abs(np.median(g.depth[m] / d[m]) - 1.0) < 1.5e-2


def test_step_bad_input(capture, stepped):
    cap, _ = capture
    params, _, _, _ = stepped
    state = pipeline.init_state(params)
    v = pipeline.StepView.from_view(cap.views[0])
    with pytest.raises(ValueError, match=r"\(8, 64, 64\)"):
        pipeline.step(params, state, v._replace(images=v.images[:, :32]))
    with pytest.raises(ValueError, match="mask"):
        pipeline.step(params, state, v._replace(mask=v.mask[:10]))
    with pytest.raises(ValueError, match="LED positions"):
        pipeline.step_params(cap.K, cap.image_size, None, config=CONFIG)
    with pytest.raises(ValueError, match="ground_truth"):
        pipeline.step_params(cap.K, cap.image_size, cap.led_positions, config=dataclasses.replace(CONFIG, lights="ground_truth"))


def test_session_on_the_step_and_resume(capture, models, stepped, tmp_path):
    """``Session`` with ``engine="step"`` runs the same program (no new compilation of the step:
    same static settings) and gives the step's poses exactly; killed after two views and
    resumed from its checkpoint it ends with the same poses and volume as the uninterrupted run,
    bit for bit."""
    cap, gt = capture
    _, state, outs, _ = stepped
    cfg = dataclasses.replace(CONFIG, engine="step")
    a = pipeline.Session(cap.K, cap.image_size, cfg, models, checkpoint_dir=tmp_path / "a", led_positions=cap.led_positions)
    assert a.uses_step
    for v in cap.views:
        a.process(v)
    for r, o in zip(a.results, outs):
        assert r.source in ("nominal", "odometry")
        np.testing.assert_array_equal(r.T_world_cam, np.asarray(o.T_world_cam, np.float64))
        np.testing.assert_array_equal(r.depth, o.depth)
    b = pipeline.Session(cap.K, cap.image_size, cfg, models, checkpoint_dir=tmp_path / "b", led_positions=cap.led_positions)
    for v in cap.views[:2]:
        b.process(v)
    killed_volume = np.asarray(b.volume.voxels)
    del b  # "killed"
    c = pipeline.Session.resume(tmp_path / "b", cap.K, cap.image_size, cfg, models, views=cap.views,
                                led_positions=cap.led_positions)
    assert len(c.results) == 2
    # the resumed session re-integrates the stored depths with the stand-alone jitted integration
    # into a volume placed as the step placed it (the checkpoint's volume_placement; tsdf.init's
    # float64 voxel size is 1 ulp from the step's float32 one, which moved the poses by 2e-6
    # after the resume and by 1e-4 once the depth alignment's summation order changed)
    np.testing.assert_array_equal(np.asarray(c.volume.voxels), killed_volume)
    for v in cap.views[2:]:
        c.process(v)
    for r, q in zip(a.results, c.results):
        assert q.fused == r.fused and q.code == r.code
        np.testing.assert_array_equal(q.T_world_cam, r.T_world_cam)
        np.testing.assert_array_equal(q.depth, r.depth)
    np.testing.assert_array_equal(np.asarray(c.volume.voxels), np.asarray(a.volume.voxels))


def test_engine_choice(capture, models):
    cap, _ = capture
    stages = dataclasses.replace(CONFIG, lights="ground_truth")
    assert not pipeline.Session(cap.K, cap.image_size, stages, models, led_positions=cap.led_positions).uses_step
    assert not pipeline.Session(cap.K, cap.image_size, CONFIG, models).uses_step  # LED positions unknown
    with pytest.raises(ValueError, match="ground_truth"):
        pipeline.Session(cap.K, cap.image_size, dataclasses.replace(stages, engine="step"), models, led_positions=cap.led_positions)


def test_lcnet_symmetrisation_follows_the_config(capture, models):
    """The step knows the LED positions, so it runs LCNet once per view (no test-time
    symmetrisation) unless the config asks for it; the shipped LCNet config itself is unchanged."""
    cap, _ = capture
    assert models.lcnet[1].symmetrize  # the shipped default (jmvps.lights.apply users)
    for value, want in ((None, False), (False, False), (True, True)):
        cfg = dataclasses.replace(CONFIG, lcnet_symmetrize=value)
        params = pipeline.step_params(cap.K, cap.image_size, cap.led_positions, config=cfg, models=models)
        assert params.static.lcnet_config.symmetrize is want
    with pytest.raises(ValueError, match="lcnet_symmetrize"):
        dataclasses.replace(CONFIG, lcnet_symmetrize="yes")


def test_session_symmetrises_lcnet_only_without_led_positions(capture, models, monkeypatch):
    """Session's stages: LCNet's directions place the LEDs when the rig's positions are unknown
    (then the symmetrised estimate), else only its pooled intensities are used (one pass)."""
    from jmvps.pipeline import _session

    cap, _ = capture
    seen = []
    real = _session.lights_mod.apply

    def spy(params, images, mask, config):
        seen.append(config.symmetrize)
        return real(params, images, mask, config)

    monkeypatch.setattr(_session.lights_mod, "apply", spy)
    v = cap.views[0]
    for P, value, want in ((cap.led_positions, None, False), (None, None, True), (cap.led_positions, True, True)):
        cfg = dataclasses.replace(CONFIG, engine="stages", lcnet_symmetrize=value)
        s = pipeline.Session(cap.K, cap.image_size, cfg, models, led_positions=P)
        s._lights(v.images, v.mask, None)
        assert seen[-1] is want


def test_ring_prior_feeds_the_led_estimate_ring_directions(capture, models, monkeypatch):
    """``PipelineConfig.ring_prior``: without known LED positions the pooled directions are
    projected onto the LED ring before the positions are estimated from them."""
    from jmvps import lights
    from jmvps.pipeline import _session

    cap, gt = capture
    seen = []
    real = _session.lights_mod.estimate_led_positions

    def spy(directions, centres, **kw):
        seen.append(np.array(directions))
        return real(directions, centres, **kw)

    monkeypatch.setattr(_session.lights_mod, "estimate_led_positions", spy)
    rng = np.random.default_rng(0)
    g = gt.views[0]
    noisy = g.light_directions + rng.normal(0.0, 0.03, g.light_directions.shape)
    for ring in (False, True):
        cfg = dataclasses.replace(CONFIG, engine="stages", ring_prior=ring, calibrate_intensities=False, light_depth_scale="off")
        s = pipeline.Session(cap.K, cap.image_size, cfg, models, led_positions=None)
        s._light_model(noisy, g.light_intensities, g.depth, cap.views[0].mask)
    raw, fitted = seen
    assert float(lights.fit_ring(raw[0]).rms_deg) > 0.5
    assert float(lights.fit_ring(fitted[0]).rms_deg) < 0.05


def test_warmup_compiles_the_step_ahead(capture, models):
    """``Session.warmup`` compiles the step before any view (nothing runs); a later session with
    the same settings then runs its first view on that program instead of compiling it. No
    earlier test compiles these settings (the next test reuses the program)."""
    cap, _ = capture
    cfg = dataclasses.replace(CONFIG, refine_mode="prior_only")
    a = pipeline.Session(cap.K, cap.image_size, cfg, models, led_positions=cap.led_positions)
    with pipeline.CompileCounter() as warm:
        assert a.warmup() > 0
    assert a.results == [] and a.volume is None
    b = pipeline.Session(cap.K, cap.image_size, cfg, models, led_positions=cap.led_positions)
    with pipeline.CompileCounter() as first:
        r = b.process(cap.views[0])
    assert r.fused
    assert warm.count >= 1 and first.seconds < 0.2 * warm.seconds, (warm.count, warm.seconds, first.count, first.seconds)
    stages = pipeline.Session(cap.K, cap.image_size, dataclasses.replace(cfg, engine="stages"), models,
                              led_positions=cap.led_positions)
    with pipeline.CompileCounter() as none:
        assert stages.warmup() == 0.0
    assert none.count == 0


def test_prior_only_fuses_the_object_pixels_only(capture, models):
    """``refine_mode="prior_only"`` (paper Fig. 6a's ablation): the step's prior is filled outside
    its usable pixels, and that filler was once fused as a wall 1 m away (the volume then spanned
    1.3 m and Fig. 6a's Chamfer was 501 mm)."""
    cap, _ = capture
    config = dataclasses.replace(CONFIG, refine_mode="prior_only")
    params = pipeline.step_params(cap.K, cap.image_size, cap.led_positions, config=config, models=models)
    state = pipeline.init_state(params)
    for v in cap.views[:2]:
        state, out = jmvps.step(params, state, pipeline.StepView.from_view(v))
        depth = np.asarray(out.depth)
        assert np.all(depth[~v.mask] == 0) and np.all(depth[v.mask & (depth > 0)] < 0.2)
    side = float(state.volume.voxel_size) * config.tsdf_resolution
    assert side < 6 * config.object_radius, side  # the volume is placed around the object
    cfg_stages = dataclasses.replace(config, engine="stages")
    session = pipeline.Session(cap.K, cap.image_size, cfg_stages, models, led_positions=cap.led_positions)
    r = session.process(cap.views[0])
    assert np.all(r.depth[~cap.views[0].mask] == 0)

