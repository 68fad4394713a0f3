"""Helpers of the end-of-capture stage (jmvps.pipeline._finish): the refilled / freshly built
empty volume equals tsdf.init bit for bit, and the background precompiler."""

import numpy as np
import pytest

from jmvps import tsdf
from jmvps.geometry import intrinsics
from jmvps.pipeline import _finish

BOUNDS = np.array([[-0.03, -0.025, 0.07], [0.035, 0.03, 0.13]])


def _fields(v):
    return {k: np.asarray(a) for k, a in _finish._pool_fields(v).items()}


def _assert_same(a, b):
    fa, fb = _fields(a), _fields(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k].dtype == fb[k].dtype and fa[k].shape == fb[k].shape, k
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    assert a.config == b.config


def _filled(config):
    """A volume with a fused plane (so that its pool is no longer empty)."""
    H, W = 24, 32
    K = intrinsics(30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
    v = tsdf.init(BOUNDS, config=config)
    depth = np.full((H, W), 0.1, np.float32)
    normals = np.broadcast_to(np.array([0.0, 0.0, -1.0], np.float32), (H, W, 3))
    v = tsdf.integrate(v, depth, np.ones((H, W), bool), K, np.eye(4, dtype=np.float32), normals=normals)
    assert int(v.num_blocks) > 0
    return v


@pytest.mark.parametrize("track_min_distance", [False, True])
def test_refilled_volume_equals_init(track_min_distance):
    config = tsdf.TsdfConfig(resolution=32, fuse_normals=True, track_min_distance=track_min_distance)
    other = np.array([[-0.05, -0.04, 0.05], [0.05, 0.05, 0.15]])  # bounds of the refill differ from the first
    ref = tsdf.init(other, config=config)
    # a fresh one from a volume that keeps its content
    used = _filled(config)
    before = _fields(used)
    _assert_same(_finish.fresh_volume(other, config, used), ref)
    for k, a in _fields(used).items():
        np.testing.assert_array_equal(a, before[k], err_msg=k)
    # a refill of the used volume (donated)
    _assert_same(_finish.refill_volume(used, other), ref)
    # (the comparison can fail: a used volume is not an empty one)
    with pytest.raises(AssertionError):
        _assert_same(_filled(config), ref)


def test_fresh_volume_checks_the_config():
    used = _filled(tsdf.TsdfConfig(resolution=32, fuse_normals=True))
    with pytest.raises(ValueError, match="config"):
        _finish.fresh_volume(BOUNDS, tsdf.TsdfConfig(resolution=32), used)


def test_precompiler_runs_every_job_and_keeps_errors():
    done = []

    def bad():
        raise RuntimeError("boom")

    with _finish.Precompiler([lambda: done.append(1), bad, lambda: done.append(2)]) as p:
        pass
    assert done == [1, 2]
    assert len(p.errors) == 1 and "boom" in str(p.errors[0])


def test_stopwatch_adds_up():
    t = {}
    for _ in range(2):
        with _finish.stopwatch(t, "a"):
            pass
    assert set(t) == {"a"} and t["a"] >= 0.0
    with _finish.stopwatch(None, "a"):  # no dict: nothing recorded, no error
        pass


def _gt_session(config):
    """A session holding the ground truth of a tiny simulated capture as its per-view results
    (no per-view stage runs), the poses knocked slightly off the truth."""
    import dataclasses

    from jmvps import pipeline, sim
    from jmvps.pipeline._session import ViewResult

    cfg = dataclasses.replace(sim.SimConfig(), num_stops=5, image_size=(64, 72), fx=64.0, fy=60.0, cx=35.2, cy=31.7)
    capture, gt = sim.simulate_capture(sim.make_object("blob", seed=3), cfg, seed=0)
    s = pipeline.Session(capture.K, capture.image_size, config)
    rng = np.random.default_rng(0)
    for i, g in enumerate(gt.views):
        T = np.asarray(g.T_world_cam, np.float64).copy()
        if i:
            T[:3, 3] += rng.normal(size=3) * 5e-4
        d = np.where(g.mask, g.depth, 0.0).astype(np.float32)
        s.results.append(ViewResult(f"v{i}", i, T, 0, "odometry", True, d, d, np.asarray(g.normals, np.float32),
                                    np.ones_like(d), np.asarray(g.light_directions, np.float32),
                                    np.asarray(g.light_intensities, np.float32), 1.0, 0.0, {}))
        s.integration_poses.append(T)
    s.volume = s.reintegrate(s.integration_poses)
    return s


@pytest.mark.slow  # (compiles the end stage's programs for these shapes: 50 s at load 5)
def test_finish_with_background_compilation_gives_the_same_mesh():
    """The end stage with the model rounds' programs compiled in a background thread
    (``precompile=True``) and without: the same poses and mesh; ``timings`` has every sub-step."""
    from jmvps import pipeline

    config = pipeline.PipelineConfig(tsdf_resolution=64, drift="global", model_rounds=1, lights="ground_truth",
                                     normals_method="least_squares", depth_prior="model")
    out = {}
    for spare in (False, True):
        s = _gt_session(config)
        timings = {}
        mesh = s.finish(timings=timings, precompile=spare)
        out[spare] = (np.stack([r.T_world_cam for r in s.results]), np.asarray(mesh.vertices))
        assert {"pose_graph", "model_fuse", "model_register", "reintegrate", "mesh", "compiles", "compile_s"} <= set(timings)
    np.testing.assert_array_equal(out[True][0], out[False][0])
    np.testing.assert_array_equal(out[True][1], out[False][1])
    assert len(out[True][1]) > 100
