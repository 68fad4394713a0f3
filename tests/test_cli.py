"""The jmvps command line: --help, simulate (tiny), errors without tracebacks."""

import os
import subprocess
import sys

import numpy as np
import pytest

from jmvps.cli import image_size, main
from jmvps.io import read_capture, read_ground_truth

sim = pytest.importorskip("jmvps.sim")

TINY = ["--views", "2", "--size", "48x40", "--no-progress"]


def test_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("simulate", "reconstruct", "evaluate", "train"):
        assert command in out
    assert main(["simulate", "--help"]) == 0
    out = capsys.readouterr().out
    for option in (
        "--mesh",
        "--object",
        "--trajectory",
        "--leds",
        "--external-lights",
        "--dark-frame",
        "--material",
        "--seed",
        "--out",
    ):
        assert option in out


def test_no_command_is_an_error(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().err


def test_planned_commands_say_which_issue(capsys):
    assert main(["train", "somewhere"]) == 2
    assert "not implemented yet" in capsys.readouterr().err


def test_reconstruct_rejects_a_folder_that_is_not_a_capture(tmp_path, capsys):
    assert main(["reconstruct", str(tmp_path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "not a capture folder" in capsys.readouterr().err


def test_reconstruct_default_rejects_an_unusable_out_before_simulating(tmp_path, capsys):
    # (before the simulation and the step's background compilation start: an error at once)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["reconstruct", "--out", str(blocker), "--no-progress"]) == 2
    assert "File exists" in capsys.readouterr().err
    assert not (tmp_path / "a_file" / "capture").exists()


def test_evaluate_missing_mesh(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nope.ply"), str(tmp_path / "gt.ply")]) == 2
    assert "no such mesh file" in capsys.readouterr().err


def test_size_argument():
    assert image_size("48x40") == (40, 48)
    assert image_size(" 250X250 ") == (250, 250)


def test_simulate_tiny(tmp_path, capsys):
    out = tmp_path / "cap"
    argv = ["simulate", "--object", "sphere", "--leds", "4", "--material", "glossy", "--seed", "3", "--out", str(out)]
    assert main(argv + TINY) == 0
    assert "wrote 2 views x 4 LEDs (48x40)" in capsys.readouterr().out
    capture = read_capture(out)
    assert capture.image_size == (40, 48) and len(capture.views) == 2
    assert capture.led_ids == sim.select_leds(4)
    assert capture.views[0].images.shape == (4, 40, 48) and capture.views[0].mask.any()
    assert capture.meta["seed"] == 3 and capture.meta["source"] == {"object": "sphere"}
    assert capture.meta["config"]["material"] == "glossy"
    K = capture.K
    assert K[0, 2] == pytest.approx(23.5) and K[1, 2] == pytest.approx(19.5)
    gt = read_ground_truth(out)
    assert len(gt.views) == 2 and gt.mesh is not None
    # the files hold what the library renders for the same settings
    config = sim.SimConfig(
        image_size=(40, 48),
        fx=K[0, 0],
        fy=K[1, 1],
        cx=K[0, 2],
        cy=K[1, 2],
        num_stops=2,
        led_ids=sim.select_leds(4),
        material="glossy",
    )
    expected, expected_gt = sim.simulate_capture(sim.make_object("sphere", seed=3), config, seed=3)
    for a, b in zip(expected.views, capture.views):
        np.testing.assert_allclose(b.images, a.images, atol=1e-7)
        np.testing.assert_array_equal(b.mask, a.mask)
        np.testing.assert_array_equal(b.T_world_cam_nominal, a.T_world_cam_nominal)
    np.testing.assert_array_equal(gt.views[1].depth, expected_gt.views[1].depth)
    assert capture.meta["exposure"] == pytest.approx(expected.meta["exposure"])


def test_simulate_dark_frame(tmp_path):
    out = tmp_path / "cap"
    assert main(["simulate", "--object", "sphere", "--external-lights", "1", "--dark-frame", "--out", str(out)] + TINY) == 0
    capture = read_capture(out)
    for v in capture.views:
        assert (out / "views" / v.name / "ambient.png").is_file()
        assert v.ambient.shape == (40, 48) and v.ambient[v.mask].mean() > 1e-3  # the external light, alone
    plain = main(["simulate", "--object", "sphere", "--out", str(tmp_path / "plain")] + TINY)
    assert plain == 0 and all(v.ambient is None for v in read_capture(tmp_path / "plain").views)


def test_simulate_refuses_existing_output_then_overwrites(tmp_path, capsys):
    out = tmp_path / "cap"
    assert main(["simulate", "--object", "sphere", "--out", str(out)] + TINY) == 0
    capsys.readouterr()
    assert main(["simulate", "--object", "sphere", "--out", str(out)] + TINY) == 2
    err = capsys.readouterr().err
    assert err.startswith("jmvps simulate: error: ") and str(out) in err and "--overwrite" in err
    assert "Traceback" not in err
    assert (
        main(["simulate", "--object", "blob", "--trajectory", "zigzag", "--overwrite", "--out", str(out)] + TINY) == 0
    )
    assert read_capture(out).meta["source"] == {"object": "blob"}
    assert os.listdir(tmp_path) == ["cap"]


def test_simulate_mesh_file(tmp_path):
    import trimesh

    mesh_path = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=3, radius=7.0).export(mesh_path)  # any unit: rescaled to 4 cm
    out = tmp_path / "cap"
    assert main(["simulate", "--mesh", str(mesh_path), "--leds", "3", "--out", str(out)] + TINY) == 0
    capture = read_capture(out)
    assert capture.meta["source"] == {"mesh": str(mesh_path)} and capture.num_lights == 3
    radius = np.linalg.norm(read_ground_truth(out).mesh.vertices, axis=1).max()
    assert radius == pytest.approx(0.04, rel=1e-3)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--mesh", "{tmp}/missing.obj"], "missing.obj"),
        (["--mesh", "{tmp}/broken.obj"], "broken.obj"),
        (["--leds", "9"], "--leds 9"),
        (["--size", "40"], "expected WxH"),
        (["--material", "velvet"], "velvet"),
        (["--object", "teapot"], "teapot"),
        (["--views", "0"], ">= 1"),
    ],
)
def test_simulate_bad_input(tmp_path, capsys, args, message):
    (tmp_path / "broken.obj").write_text("this is not a mesh\n")
    out = tmp_path / "cap"
    argv = ["simulate", *[a.format(tmp=tmp_path) for a in args], "--out", str(out), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists() and sorted(os.listdir(tmp_path)) == ["broken.obj"]


def test_python_dash_m_entry_point(tmp_path):
    result = subprocess.run([sys.executable, "-m", "jmvps", "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "simulate" in result.stdout


def test_compilation_cache_folder():
    """``jmvps reconstruct --compilation-cache``: the option, else $JMVPS_CACHE_DIR, else the XDG
    cache folder, else ~/.cache; "off" (either way) disables it."""
    from jmvps.cli import compilation_cache_dir

    home = os.path.expanduser("~")
    assert compilation_cache_dir(None, {}) == os.path.join(home, ".cache", "jmvps", "jax")
    assert compilation_cache_dir(None, {"XDG_CACHE_HOME": "/x/cache"}) == "/x/cache/jmvps/jax"
    assert compilation_cache_dir(None, {"JMVPS_CACHE_DIR": "/y", "XDG_CACHE_HOME": "/x"}) == "/y"
    assert compilation_cache_dir("/z", {"JMVPS_CACHE_DIR": "/y"}) == "/z"
    assert compilation_cache_dir("off", {"JMVPS_CACHE_DIR": "/y"}) is None
    assert compilation_cache_dir(None, {"JMVPS_CACHE_DIR": "OFF"}) is None


def test_reconstruct_default_compiles_the_step_while_simulating(tmp_path, monkeypatch, capsys):
    """README's main command (no CAPTURE: simulate the default object, reconstruct it), shrunk to
    3 views of 64 px: the step is compiled in the background during the simulation, so the first
    view compiles almost nothing."""
    import dataclasses
    import json

    from jmvps import cli

    real = cli._simulate_config

    def tiny(args):
        return dataclasses.replace(real(args), image_size=(64, 64), fx=62.0, fy=60.0, cx=31.7, cy=32.4, num_stops=3)

    monkeypatch.setattr(cli, "_simulate_config", tiny)
    out = tmp_path / "rec"
    # (seed 3: settings no other test compiles; with tests/pipeline's CONFIG the step would come
    # compiled into a test that checks that its first view compiles)
    assert main(["reconstruct", "--out", str(out), "--no-progress", "--resolution", "64", "--samples", "2",
                 "--drift", "none", "--seed", "3", "--compilation-cache", "off"]) == 0
    printed = capsys.readouterr().out
    assert "compiled the per-view step alongside the simulation" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["num_fused"] >= 2 and (out / "mesh.ply").is_file()
    first = report["compilations"]["seconds"][0]
    assert first < 2.0, report["compilations"]  # the step itself takes ~15 s to compile
