"""End-to-end checks of the incremental pipeline on a tiny simulated capture.

Small settings (64x72 images, 5 stops, a 64^3 volume, ground-truth lights, least-squares normals,
the model-based prior) keep this fast; the shipped networks are exercised by their own tests and
by the benchmarks.
"""

import dataclasses

import numpy as np
import pytest

from jmvps import io, pipeline, register, sim


@pytest.fixture(scope="module")
def tiny_capture():
    cfg = dataclasses.replace(sim.SimConfig(), num_stops=5, image_size=(64, 72), fx=64.0, fy=60.0, cx=35.2, cy=31.7,
                              odometry_rot_deg=0.5, odometry_trans_m=0.001)
    mesh = sim.make_object("blob", seed=3)
    return sim.simulate_capture(mesh, cfg, seed=0)


# the library's loose pose-jump gate and no odometry fallback: with the model-based prior the
# first view's depth scale is poor, and sim(3) ICP moves the camera by more than the pipeline's
# default odometry gate allows (3 deg / 1 cm) to make up for it; the gate has its own tests
CONFIG = pipeline.PipelineConfig(lights="ground_truth", normals_method="least_squares", depth_prior="model",
                                 tsdf_resolution=64, drift="none", lost_views="skip",
                                 tracker=register.TrackerConfig(icp=register.IcpConfig(estimate_scale=True)))


def _run(capture, gt, out, **kw):
    # the report's mesh metrics on 20k points (200k by default): on a 64-px capture the mesh is
    # coarse and the nearest-neighbour queries of 200k points took ~50 s per run
    return pipeline.reconstruct(capture, out, config=CONFIG, ground_truth=gt, progress=False, write_views=False,
                                metric_samples=20_000, **kw)


@pytest.fixture(scope="module")
def full_run(tiny_capture, tmp_path_factory):
    """One uninterrupted reconstruction, shared by the tests that inspect it (each run compiles
    the per-view stages for these shapes, which dominates the suite's time)."""
    capture, gt = tiny_capture
    out = tmp_path_factory.mktemp("full")
    return _run(capture, gt, out / "a"), out / "a"


def test_reconstruct_tiny_capture(tiny_capture, full_run):
    capture, gt = tiny_capture
    res, out = full_run
    assert res.mesh is not None and len(res.mesh.vertices) > 100
    assert all(c == 0 for c in res.codes), res.codes
    assert np.all(np.isfinite(res.poses))
    for r in res.session.results:
        m = r.depth > 0
        assert np.all(np.isfinite(r.depth)) and m.any()
    assert (out / "mesh.ply").is_file() and (out / "report.json").is_file()
    # the report's raw pose errors (no alignment) of the registration and of the robot's odometry
    from jmvps import metrics

    T_gt = np.stack([v.T_world_cam for v in gt.views])
    for key, T in (("raw_registered", res.poses), ("raw_odometry", np.stack([v.T_world_cam_nominal for v in capture.views]))):
        want = metrics.pose_errors(T, T_gt, mode="none")
        got = res.report["pose"][key]
        np.testing.assert_allclose(got["rotation_deg"], np.degrees(want.rotation), atol=1e-9)
        np.testing.assert_allclose(got["translation_mm"], want.translation * 1e3, atol=1e-9)
    assert res.report["pose"]["raw_registered"]["rotation_deg"][0] < 1e-6  # the first stop starts at the truth
    assert "raw pose error (no alignment), the robot's odometry alone" in (out / "report.md").read_text()
    mi = res.report["mesh_metrics_icp"]  # the ICP-refined alignment is reported next to the rigid one
    assert set(res.report["mesh_metrics"]) <= set(mi) and mi["icp_translation_mm"] >= 0
    assert "| ICP motion |" in (out / "report.md").read_text()
    # sanity, not accuracy (that is measured by the demo report and evaluate/eval_pipeline_views.py):
    # the mesh lies on the object (median distance to the true surface well below the object's 4 cm radius)
    import trimesh

    d = np.abs(trimesh.proximity.signed_distance(gt.mesh, res.mesh.vertices[::7]))
    assert np.median(d) < 0.01, np.median(d)


def test_compile_counter_counts_jit_and_eager_compilations():
    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)
    a, b = np.ones(7, np.float32), np.ones(9, np.float32)  # host arrays: no eager op compiles
    with pipeline.CompileCounter() as c:
        f(a), f(a)
    assert c.count == 1 and c.seconds > 0
    with pipeline.CompileCounter() as c2:
        f(a)
        f(b)  # a new shape compiles again
    assert c2.count == 1 and c.count == 1  # the first counter stopped at its block's end


def test_no_recompilation_from_the_third_view_on(full_run):
    """Every stage reuses its compiled programs once the first view (no model yet) and the second
    (first registration) have run: a new mask, pose or depth per view must not change a shape."""
    res, out = full_run
    counts = [r.timings["compiles"] for r in res.session.results]
    assert all(c == 0 for c in counts[2:]), counts
    import json

    assert json.loads((out / "report.json").read_text())["compilations"]["count"] == [int(c) for c in counts]


def test_resume_gives_the_same_mesh(tiny_capture, full_run, tmp_path):
    capture, gt = tiny_capture
    full, _ = full_run
    part = _run(capture, gt, tmp_path / "part", max_views=3)
    assert part.mesh is None and len(part.names) == 3
    resumed = _run(capture, gt, tmp_path / "part", resume=True)
    assert len(resumed.session.results) == len(capture.views)
    np.testing.assert_array_equal(np.asarray(resumed.mesh.vertices), np.asarray(full.mesh.vertices))
    np.testing.assert_array_equal(resumed.poses, full.poses)


def test_corrupt_view_is_skipped(tiny_capture, tmp_path):
    capture, gt = tiny_capture
    folder = tmp_path / "cap"
    io.write_capture(folder, capture, gt)
    bad = folder / "views" / capture.views[2].name / "led_03.png"
    assert bad.is_file()
    bad.write_bytes(b"not a png")
    res = pipeline.reconstruct(folder, tmp_path / "out", config=CONFIG, progress=False, write_views=False, metric_samples=20_000)
    assert [n for n, _ in res.skipped] == [capture.views[2].name]
    assert len(res.session.results) == len(capture.views) - 1
    assert res.mesh is not None


def test_session_rejects_bad_views(tiny_capture):
    capture, gt = tiny_capture
    s = pipeline.Session(capture.K, capture.image_size, CONFIG)
    v = capture.views[0]
    with pytest.raises(ValueError, match="mask is empty"):
        s.process(dataclasses.replace(v, mask=np.zeros_like(v.mask)), gt.views[0])
    with pytest.raises(ValueError, match="images must be"):
        s.process(dataclasses.replace(v, images=v.images[:, :10]), gt.views[0])
    with pytest.raises(ValueError, match=r"ambient \(dark frame\) must have shape \(64, 72\), got \(72, 64\)"):
        s.process(dataclasses.replace(v, ambient=np.zeros((72, 64), np.float32)), gt.views[0])
    assert s.results == []


def test_dark_frame_is_subtracted(tiny_capture):
    capture, gt = tiny_capture
    v = capture.views[0]
    rng = np.random.default_rng(0)
    room = (0.2 * rng.random(v.mask.shape) * v.mask).astype(np.float32)
    with_room = dataclasses.replace(v, images=v.images + room[None], ambient=room)
    a = pipeline.Session(capture.K, capture.image_size, CONFIG).process(with_room, gt.views[0])
    # the same view with the room light taken out by hand (the same float32 rounding of
    # images + room - room), and the view as simulated (that rounding only)
    by_hand = dataclasses.replace(v, images=np.maximum(with_room.images - room[None], 0.0))
    b = pipeline.Session(capture.K, capture.image_size, CONFIG).process(by_hand, gt.views[0])
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.normals, b.normals)
    c = pipeline.Session(capture.K, capture.image_size, CONFIG).process(v, gt.views[0])
    np.testing.assert_allclose(a.depth, c.depth, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.normals, c.normals, rtol=0, atol=1e-4)
    # the step's input too
    np.testing.assert_allclose(np.asarray(pipeline.StepView.from_view(with_room).images), v.images, rtol=0, atol=1e-6)


def test_failed_registration_is_reported_and_not_fused(tiny_capture):
    capture, gt = tiny_capture

    cfg = dataclasses.replace(CONFIG, tracker=register.TrackerConfig(use_features=False))
    s = pipeline.Session(capture.K, capture.image_size, cfg)
    s.process(capture.views[0], gt.views[0])
    before = [np.asarray(x).copy() for x in (s.volume.voxels, s.volume.block_index)]
    # the robot claims the next stop is 120 degrees further round and 5 cm off: tracking from
    # there cannot converge, the view is reported, and the model is untouched
    T_bad = np.asarray(capture.views[1].T_world_cam_nominal).copy()
    c, s_ = np.cos(2.1), np.sin(2.1)
    T_bad[:3, :3] = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]) @ T_bad[:3, :3]
    T_bad[:3, 3] += [0.05, 0.0, 0.0]
    res = s.process(dataclasses.replace(capture.views[1], T_world_cam_nominal=T_bad), gt.views[1])
    assert res.code != 0 and not res.fused
    assert np.all(np.isfinite(res.T_world_cam))
    after = [np.asarray(x) for x in (s.volume.voxels, s.volume.block_index)]
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)


def test_global_correction_pulls_a_displaced_view_back(tiny_capture):
    """The MVR-like correction (pose graph, then re-registration to the whole model) repairs a view
    whose pose was knocked 1.5 degrees / 1.5 mm off after tracking; view 0 (the gauge) stays put."""
    capture, gt = tiny_capture
    cfg = dataclasses.replace(CONFIG, drift="incremental+global", model_rounds=2)
    s = pipeline.Session(capture.K, capture.image_size, cfg)
    for v, g in zip(capture.views, gt.views):
        s.process(v, g)
    fused = [r.index for r in s.results if r.fused]
    assert len(fused) >= 4, [r.code for r in s.results]

    def err(T, g):
        d = np.linalg.inv(g.T_world_cam) @ T
        return np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))), np.linalg.norm(d[:3, 3])

    tracked = [err(r.T_world_cam, g) for r, g in zip(s.results, gt.views)]
    bad = fused[2]
    T = s.results[bad].T_world_cam.copy()
    c, s_ = np.cos(np.radians(1.5)), np.sin(np.radians(1.5))
    T[:3, :3] = T[:3, :3] @ np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
    T[:3, 3] += [0.0015, 0.0, 0.0]
    s.results[bad] = s.results[bad]._replace(T_world_cam=T)
    displaced = err(T, gt.views[bad])
    T0 = s.results[0].T_world_cam.copy()
    volume = s.global_correction()
    assert volume is not None
    np.testing.assert_array_equal(s.results[0].T_world_cam, T0)
    fixed = err(s.results[bad].T_world_cam, gt.views[bad])
    assert displaced[0] > 1.0
    # back to the accuracy tracking had before the knock (within a margin), far below the knock
    assert fixed[0] < max(0.5, 2 * tracked[bad][0]), (fixed, tracked[bad], displaced)
    assert fixed[1] < max(0.0008, 2 * tracked[bad][1]), (fixed, tracked[bad], displaced)
    for r in s.results:
        assert np.all(np.isfinite(r.T_world_cam))


def test_config_rejects_unknown_drift():
    with pytest.raises(ValueError, match="drift"):
        pipeline.PipelineConfig(drift="sometimes")
    with pytest.raises(ValueError, match="model_rounds"):
        pipeline.PipelineConfig(model_rounds=-1)
