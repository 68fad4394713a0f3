"""Simulated captures (sensor model, GT lights, determinism, LED subsets) and built-in objects."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from jmvps.io._types import Capture, CaptureView, GroundTruth, ViewGroundTruth
from jmvps.sim import (
    OBJECTS,
    LedRing,
    SimConfig,
    apply_sensor,
    led_normalization,
    load_mesh,
    make_object,
    select_leds,
    simulate_capture,
    simulate_views,
)

# Small asymmetric rig: H != W, fx != fy, cx != cy.
SMALL = SimConfig(image_size=(48, 64), fx=62.0, fy=70.0, cx=31.2, cy=23.7, num_stops=3, material="glossy")


@pytest.fixture(scope="module")
def blob():
    return make_object("blob", seed=2, subdivisions=4)


@pytest.fixture(scope="module")
def small_capture(blob):
    return simulate_capture(blob, SMALL, seed=4)


def test_capture_structure(small_capture, blob):
    cap, gt = small_capture
    assert isinstance(cap, Capture) and isinstance(gt, GroundTruth)
    assert [v.name for v in cap.views] == ["000", "001", "002"]
    assert cap.image_size == (48, 64) and cap.led_ids == tuple(range(8)) and cap.num_lights == 8
    np.testing.assert_array_equal(cap.K, [[62.0, 0, 31.2], [0, 70.0, 23.7], [0, 0, 1]])
    np.testing.assert_allclose(cap.led_positions, LedRing().positions())
    assert gt.mesh is blob
    for view, g in zip(cap.views, gt.views):
        assert isinstance(view, CaptureView) and isinstance(g, ViewGroundTruth)
        assert view.images.shape == (8, 48, 64) and view.images.dtype == np.float32
        assert view.mask.shape == (48, 64) and view.mask.dtype == bool and view.mask.any()
        assert g.depth.shape == (48, 64) and g.normals.shape == (48, 64, 3) and g.albedo.shape == (48, 64)
        assert g.light_directions.shape == (8, 3) and g.light_intensities.shape == (8,)
        # 16-bit quantised, saturating at 1.
        assert view.images.min() >= 0 and view.images.max() <= 1
        codes = view.images.astype(np.float64) * 65535
        np.testing.assert_allclose(codes, np.round(codes), atol=1e-3)
    np.testing.assert_array_equal(cap.views[0].T_world_cam_nominal, gt.views[0].T_world_cam)
    assert not np.allclose(cap.views[2].T_world_cam_nominal, gt.views[2].T_world_cam)
    json.dumps(cap.meta)
    assert cap.meta["config"]["image_size"] == [48, 64] and cap.meta["seed"] == 4


def test_auto_exposure_puts_the_percentile_at_target(small_capture):
    cap, _ = small_capture
    first = cap.views[0]
    level = np.percentile(first.images[:, first.mask], 99.5)
    assert abs(level - 0.8) < 0.02  # noise and quantisation move it slightly


def test_gt_lights_seen_from_the_centre(small_capture):
    cap, gt = small_capture
    ring = SMALL.ring
    e0 = ring.led_intensities()
    scale = led_normalization(ring, SMALL.distance)
    for g in gt.views:
        c = np.linalg.inv(g.T_world_cam)[:3, 3]  # object centre (world origin) in the camera frame
        d = cap.led_positions - c
        r = np.linalg.norm(d, axis=1)
        np.testing.assert_allclose(g.light_directions, d / r[:, None], rtol=1e-6, atol=1e-7)
        cos = -d[:, 2] / r
        np.testing.assert_allclose(g.light_intensities, scale * e0 * cos**ring.mu / r**2, rtol=1e-6)
    # Nominal LED at the default stand-off: close to 1 up to its own intensity.
    np.testing.assert_allclose(gt.views[0].light_intensities / e0, 1.0, rtol=1e-6)


def test_determinism_by_seed(blob):
    cfg = dataclasses.replace(SMALL, num_stops=2)
    a, _ = simulate_capture(blob, cfg, seed=11)
    b, _ = simulate_capture(blob, cfg, seed=11)
    c, _ = simulate_capture(blob, cfg, seed=12)
    for va, vb, vc in zip(a.views, b.views, c.views):
        np.testing.assert_array_equal(va.images, vb.images)
        np.testing.assert_array_equal(va.T_world_cam_nominal, vb.T_world_cam_nominal)
        assert not np.array_equal(va.images, vc.images)
        np.testing.assert_array_equal(va.mask, vc.mask)


def test_views_generator_matches_capture(blob, small_capture):
    cap, gt = small_capture
    for (view, g), ref, ref_gt in zip(simulate_views(blob, SMALL, seed=4), cap.views, gt.views):
        np.testing.assert_array_equal(view.images, ref.images)
        np.testing.assert_array_equal(g.depth, ref_gt.depth)


def test_led_subset_images_are_the_fired_leds(blob):
    clean = dataclasses.replace(SMALL, num_stops=1, read_noise=0.0, full_well=0.0, exposure=2e-2)
    full, _ = simulate_capture(blob, clean)
    ids = select_leds(3)
    sub, sub_gt = simulate_capture(blob, dataclasses.replace(clean, led_ids=ids))
    assert sub.led_ids == (0, 3, 5) and sub.views[0].images.shape[0] == 3
    np.testing.assert_array_equal(sub.views[0].images, full.views[0].images[list(ids)])
    np.testing.assert_allclose(sub.led_positions, LedRing().positions(ids))
    assert sub_gt.views[0].light_directions.shape == (3, 3)


def test_external_lights_brighten_every_image(blob):
    clean = dataclasses.replace(SMALL, num_stops=1, read_noise=0.0, full_well=0.0, exposure=2e-2, material="lambertian")
    base, _ = simulate_capture(blob, clean)
    lit, _ = simulate_capture(blob, dataclasses.replace(clean, external_lights=2))
    diff = lit.views[0].images - base.views[0].images
    assert np.all(diff >= -1e-6)
    assert all(diff[k][base.views[0].mask].mean() > 1e-3 for k in range(8))
    assert len(lit.meta["external_lights"]) == 2


def test_dark_frame_cancels_the_external_lights(blob):
    from jmvps.io import led_images

    clean = dataclasses.replace(SMALL, num_stops=2, read_noise=0.0, full_well=0.0, exposure=2e-2, material="lambertian")
    base, _ = simulate_capture(blob, clean)
    assert all(v.ambient is None for v in base.views)  # off by default
    lit, _ = simulate_capture(blob, dataclasses.replace(clean, external_lights=2, dark_frame=True))
    for b, v in zip(base.views, lit.views):
        m = v.mask
        assert v.ambient.shape == m.shape and v.ambient.dtype == np.float32
        assert v.ambient[m].mean() > 1e-3 and np.all(v.ambient[~m] == 0.0)  # the room light on the object only
        # noiseless: LED image = own light + room light, each quantised once
        assert np.abs(led_images(v) - b.images).max() <= 1.5 / 65535
    noisy, _ = simulate_capture(blob, dataclasses.replace(SMALL, num_stops=1, dark_frame=True))
    amb = noisy.views[0].ambient
    assert 0.5e-3 < amb.std() < 2e-3  # no external light: read noise (1e-3) only, clipped at 0


def test_sensor_model():
    rng = np.random.default_rng(0)
    x = np.full((200, 200), 0.5)
    out = apply_sensor(x, 1.0, rng, read_noise=0.01, full_well=0.0)
    assert abs(out.std() - 0.01) < 0.001 and abs(out.mean() - 0.5) < 0.001
    shot = apply_sensor(x, 1.0, rng, read_noise=0.0, full_well=5000.0)
    assert abs(shot.std() - np.sqrt(0.5 / 5000)) < 1e-3
    sat = apply_sensor(np.array([2.0, -1.0, 0.25]), 1.0, rng, read_noise=0.0, full_well=0.0, bit_depth=8)
    np.testing.assert_allclose(sat, [1.0, 0.0, 64 / 255])


def test_config_validation():
    with pytest.raises(ValueError, match="trajectory"):
        SimConfig(trajectory="line")
    with pytest.raises(ValueError, match="material"):
        SimConfig(material="velvet")
    with pytest.raises(ValueError, match="led_ids"):
        SimConfig(led_ids=(0, 9))
    with pytest.raises(ValueError, match="mesh"):
        simulate_capture("bunny.obj", SMALL)
    defaults = SimConfig()
    assert defaults.image_size == (250, 250) and defaults.num_stops == 36 and defaults.ring.num_leds == 8
    assert defaults.ring.radius == 0.04 and defaults.object_radius == 0.04
    json.dumps(defaults.to_dict())


def test_empty_first_view_is_reported(blob):
    far_left = dataclasses.replace(SMALL, cx=-500.0, num_stops=1)
    with pytest.raises(ValueError, match="empty mask"):
        simulate_capture(blob, far_left)


@pytest.mark.parametrize("name", OBJECTS)
def test_objects_are_centred_scaled_and_deterministic(name):
    a = make_object(name, seed=3, radius=0.05, subdivisions=4)
    b = make_object(name, seed=3, radius=0.05, subdivisions=4)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    centre, radius = trimesh.nsphere.minimum_nsphere(a.vertices)
    np.testing.assert_allclose(radius, 0.05, rtol=1e-6)
    np.testing.assert_allclose(centre, 0.0, atol=1e-6)
    assert a.is_watertight
    if name != "sphere":
        c = make_object(name, seed=4, radius=0.05, subdivisions=4)
        assert not np.allclose(c.vertices, a.vertices)


def test_default_object_sizes():
    for name in OBJECTS:
        assert len(make_object(name).faces) <= 200_000
    with pytest.raises(ValueError, match="unknown object"):
        make_object("teapot")


def test_load_mesh_normalises_and_reports_bad_files(tmp_path):
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    box.apply_translation([3.0, -1.0, 2.0])
    path = tmp_path / "box.ply"
    box.export(path)
    mesh = load_mesh(path, radius=0.04)
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1).max(), 0.04, rtol=1e-6)
    np.testing.assert_allclose(mesh.vertices.mean(axis=0), 0.0, atol=1e-9)
    tall = trimesh.creation.box(extents=(0.5, 3.0, 1.0))  # y-up file
    tall.export(tmp_path / "tall.obj")
    extents = load_mesh(tmp_path / "tall.obj", up="y").extents
    np.testing.assert_allclose(extents / extents.max(), [0.5 / 3, 1.0 / 3, 1.0], rtol=1e-6)
    with pytest.raises(ValueError, match="up"):
        load_mesh(tmp_path / "tall.obj", up="w")
    with pytest.raises(ValueError, match="missing.obj"):
        load_mesh(tmp_path / "missing.obj")
    bad = tmp_path / "garbage.stl"
    bad.write_bytes(b"\x00\x01 this is not a mesh")
    with pytest.raises(ValueError, match="garbage.stl"):
        load_mesh(bad)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(ValueError, match="empty.obj"):
        load_mesh(empty)
