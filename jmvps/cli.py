"""The ``jmvps`` command line: ``jmvps <command> [options]``.

Each command is one ``_add_<name>(subparsers)`` function that declares its options and sets
``run`` (a function ``args -> exit code``); :data:`COMMANDS` lists them in ``--help`` order. To
add a command, write its pair of functions (or import them from the package that owns the
stage) and put the ``_add_`` function into :data:`COMMANDS`; until then a placeholder prints
which issue will bring it and exits with 2.

Errors in the input (a missing mesh file, a bad ``--size``, an output folder that exists, a
broken capture) print one line ``jmvps <command>: error: <what, naming the file or value>`` on
stderr and exit with 2, without a traceback; nothing is left half-written.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from typing import Callable, Optional, Sequence

__all__ = ["main", "build_parser", "COMMANDS", "EXIT_OK", "EXIT_ERROR", "EXIT_INTERRUPTED"]

EXIT_OK = 0
EXIT_ERROR = 2  # bad input or not implemented (argparse uses 2 for usage errors too)
EXIT_INTERRUPTED = 130


class CommandError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


# ----------------------------------------------------------------------------------------------
# Argument types


def image_size(text: str) -> tuple[int, int]:
    """``"WxH"`` (e.g. ``"250x250"``, ``"64x48"``) → ``(H, W)``."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match:
        raise argparse.ArgumentTypeError(f"expected WxH such as 250x250, got {text!r}")
    W, H = int(match.group(1)), int(match.group(2))
    if W < 8 or H < 8:
        raise argparse.ArgumentTypeError(f"image size must be at least 8x8, got {W}x{H}")
    return H, W


def _count(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


def _add_progress_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="hide the progress bar")


# ----------------------------------------------------------------------------------------------
# jmvps simulate


def _add_simulate(subparsers) -> None:
    from .sim import MATERIAL_PRESETS, OBJECTS, TRAJECTORIES

    parser = subparsers.add_parser(
        "simulate",
        help="render a capture of the robotic LED rig into a capture folder (with ground truth)",
        description=(
            "Render a capture of the robotic MVPS rig (camera + LED ring on a robot arm) around a "
            "mesh or a built-in object and write it as a capture folder (docs/capture-format.md) "
            "with its ground truth in gt/. Defaults follow the paper: 36 stops 10 degrees apart, "
            "8 LEDs, 250x250 images."
        ),
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--mesh", metavar="PATH", help="any mesh file trimesh reads; centred and scaled to a 4 cm radius"
    )
    source.add_argument(
        "--object",
        metavar="NAME",
        choices=OBJECTS,
        default=None,
        help=f"built-in object: {', '.join(OBJECTS)} (default: sculpture)",
    )
    parser.add_argument("--trajectory", choices=TRAJECTORIES, default="smooth", help="robot path (default: smooth)")
    parser.add_argument(
        "--leds",
        metavar="N",
        type=_count(1),
        default=8,
        help="LEDs fired per stop, spread evenly around the ring of 8 (default: 8)",
    )
    parser.add_argument(
        "--external-lights",
        metavar="K",
        type=_count(0),
        default=0,
        help="world-fixed external lights, the paper's uncontrolled illumination (default: 0)",
    )
    parser.add_argument(
        "--dark-frame",
        action="store_true",
        help="also capture one image per stop with every LED off (views/NNN/ambient.png); "
        "reconstruct subtracts it from the LED images",
    )
    parser.add_argument(
        "--material",
        metavar="PRESET",
        choices=sorted(MATERIAL_PRESETS),
        default="matte",
        help=f"material preset: {', '.join(sorted(MATERIAL_PRESETS))} (default: matte)",
    )
    parser.add_argument(
        "--seed",
        metavar="S",
        type=int,
        default=0,
        help="seed of the object shape, odometry, external lights and sensor noise (default: 0)",
    )
    parser.add_argument("--views", metavar="N", type=_count(1), default=36, help="number of robot stops (default: 36)")
    parser.add_argument(
        "--size",
        metavar="WxH",
        type=image_size,
        default=(250, 250),
        help="image size; the focal length scales with the shorter side (default: 250x250)",
    )
    parser.add_argument("--out", metavar="DIR", required=True, help="capture folder to create")
    parser.add_argument("--overwrite", action="store_true", help="replace DIR if it is an earlier capture folder")
    _add_progress_option(parser)
    parser.set_defaults(run=_run_simulate)


def _simulate_config(args):
    from .sim import LedRing, SimConfig, select_leds

    defaults = SimConfig()
    H, W = args.size
    # Same field of view as the default rig for any size: f scales with the shorter side.
    f = defaults.fx * min(H, W) / min(defaults.image_size)
    ring = defaults.ring if isinstance(defaults.ring, LedRing) else LedRing()
    if args.leds > ring.num_leds:
        raise CommandError(f"--leds {args.leds}: the ring has {ring.num_leds} LEDs")
    return SimConfig(
        image_size=(H, W),
        fx=f,
        fy=f,
        cx=(W - 1) / 2.0,
        cy=(H - 1) / 2.0,
        num_stops=args.views,
        trajectory=args.trajectory,
        ring=ring,
        led_ids=select_leds(args.leds, ring.num_leds),
        material=args.material,
        external_lights=args.external_lights,
        dark_frame=args.dark_frame,
    )


def _run_simulate(args, on_ready: Optional[Callable[[], None]] = None) -> int:
    from tqdm.auto import tqdm

    from .io import CaptureWriter
    from .sim import load_mesh, make_object, simulate_capture

    config = _simulate_config(args)
    if args.mesh is not None:
        mesh = load_mesh(args.mesh, radius=config.object_radius)
        source = {"mesh": os.path.abspath(args.mesh)}
    else:
        name = args.object or "sculpture"
        mesh = make_object(name, seed=args.seed, radius=config.object_radius)
        source = {"object": name}
    led_positions = config.ring.positions(config.fired_led_ids)
    # Checks the output folder before any time is spent on rendering.
    writer = CaptureWriter(
        args.out,
        K=config.K,
        image_size=config.image_size,
        led_ids=config.fired_led_ids,
        led_positions=led_positions,
        mesh=mesh,
        gt_led_positions=led_positions,
        overwrite=args.overwrite,
    )
    if on_ready is not None:  # (the output folder is usable)
        on_ready()
    # simulate_capture rather than the simulate_views stream: the auto exposure and the
    # external lights that go into Capture.meta only come back with the whole capture.
    capture, gt = simulate_capture(mesh, config, seed=args.seed, progress=args.progress)
    writer.update_meta({**capture.meta, "source": source})
    pairs = zip(capture.views, gt.views)
    if args.progress:
        pairs = tqdm(pairs, total=len(capture.views), desc="write", unit="view")
    with writer:
        for view, gt_view in pairs:
            writer.add_view(view, gt_view)
    print(
        f"wrote {len(capture.views)} views x {capture.num_lights} LEDs ({config.image_size[1]}x{config.image_size[0]}) to {writer.out_dir}"
    )
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# Commands that later issues implement


def _placeholder(name: str, summary: str, issue: str) -> Callable:
    def add(subparsers) -> None:
        parser = subparsers.add_parser(name, help=f"{summary} (not implemented yet, {issue})", description=summary)
        parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

        def run(args) -> int:
            print(f"jmvps {name}: not implemented yet ({issue})", file=sys.stderr)
            return EXIT_ERROR

        parser.set_defaults(run=run)

    add.__name__ = f"_add_{name}"
    return add


# ----------------------------------------------------------------------------------------------
# jmvps reconstruct


def _add_reconstruct(subparsers) -> None:
    parser = subparsers.add_parser(
        "reconstruct",
        help="reconstruct a capture folder (or the built-in default) into a mesh",
        description=(
            "Incremental reconstruction of a capture folder (paper Algorithm 1): lights, normals with "
            "confidence, depth prior, Eq. 3 refinement, registration, TSDF fusion, drift correction, "
            "marching cubes. With no CAPTURE, the built-in default object is simulated on the default "
            "rig into DIR/capture first. Writes mesh.ply, poses.json, per-view PNGs, plots and "
            "report.md/report.json into DIR."
        ),
    )
    parser.add_argument("capture", nargs="?", metavar="CAPTURE", help="capture folder (default: simulate the built-in object)")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder")
    parser.add_argument("--lights", choices=("lcnet", "lcnet_single", "ground_truth"), default="lcnet",
                        help="light estimation: pooled LCNet (default), single-view LCNet, or the capture's ground truth")
    parser.add_argument("--normals", choices=("sparse", "cnnps", "least_squares"), default="sparse",
                        help="normal estimator (default: sparse)")
    parser.add_argument("--samples", metavar="S", type=_count(1), default=10, help="MC-dropout samples (default: 10)")
    parser.add_argument("--refine", choices=("eq3", "eq2", "constant", "prior_only"), default="eq3",
                        help="depth refinement (default: eq3, the paper's Eq. 3)")
    parser.add_argument("--drift", choices=("none", "incremental", "global", "incremental+global"),
                        default="global",
                        help="pose drift correction: IBA-like after each view, MVR-like over all views at the "
                             "end, or both (default: global)")
    parser.add_argument("--resolution", metavar="R", type=_count(16), default=512, help="TSDF voxels along the object's bounding box (default: 512)")
    parser.add_argument("--max-views", metavar="N", type=_count(1), default=None, help="stop after N views (resume later)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run from DIR/checkpoint")
    parser.add_argument("--seed", metavar="S", type=int, default=0, help="seed (MC dropout; and the simulated default object)")
    parser.add_argument("--object", metavar="NAME", default="sculpture", help="built-in object when simulating (default: sculpture)")
    parser.add_argument("--compilation-cache", metavar="DIR", default=None,
                        help="JAX's persistent compilation cache, so that the per-view step compiles once per machine "
                             "instead of once per run (default: $JMVPS_CACHE_DIR, else $XDG_CACHE_HOME/jmvps/jax or "
                             "~/.cache/jmvps/jax; 'off' disables it; a cache set up through JAX's own configuration wins)")
    _add_progress_option(parser)
    parser.set_defaults(run=_run_reconstruct)


def compilation_cache_dir(value: Optional[str] = None, environ=None) -> Optional[str]:
    """The folder of JAX's persistent compilation cache for ``jmvps reconstruct``: ``value``
    (``--compilation-cache``), else ``$JMVPS_CACHE_DIR``, else ``$XDG_CACHE_HOME/jmvps/jax``, else
    ``~/.cache/jmvps/jax``; None for ``"off"`` (either way)."""
    environ = os.environ if environ is None else environ
    value = value or environ.get("JMVPS_CACHE_DIR")
    if value:
        return None if value.strip().lower() == "off" else os.path.abspath(os.path.expanduser(value))
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jmvps", "jax")


def _use_compilation_cache(value: Optional[str]) -> Optional[str]:
    """Points JAX's persistent compilation cache at :func:`compilation_cache_dir` unless JAX
    already has one (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``); returns the folder used.
    Measured on the demo (load 5): first view 75 s -> 16 s on a run after the first."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    folder = compilation_cache_dir(value)
    if folder is not None:
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as e:  # a read-only home: run without the cache rather than fail
            print(f"warning: compilation cache {folder}: {e}; compiling without it", file=sys.stderr)
            return None
        jax.config.update("jax_compilation_cache_dir", folder)
    return folder


def _run_reconstruct(args) -> int:
    from .pipeline import PipelineConfig, Session, load_models, reconstruct
    from .pipeline._finish import Precompiler

    capture = args.capture
    out = os.path.abspath(args.out)
    config = PipelineConfig(lights=args.lights, normals_method=args.normals, num_samples=args.samples,
                            refine_mode=args.refine, drift=args.drift, tsdf_resolution=args.resolution, seed=args.seed)
    models = None
    if capture is None:
        os.makedirs(out, exist_ok=True)  # (reconstruct makes it anyway; an unusable --out fails here, at once)
        capture = os.path.join(out, "capture")
        if not os.path.isfile(os.path.join(capture, "capture.json")):
            sim_args = build_parser().parse_args(["simulate", "--object", args.object, "--seed", str(args.seed),
                                                  "--out", capture] + ([] if args.progress else ["--no-progress"]))
            _use_compilation_cache(args.compilation_cache)
            # the per-view step compiles (and the TSDF kernel builds, once per machine) in a
            # background thread while the capture is simulated: the rig's intrinsics, image size
            # and LEDs are known before a single image is rendered
            sim_cfg = _simulate_config(sim_args)
            models = load_models(config)
            warm = Session(sim_cfg.K, sim_cfg.image_size, config, models,
                           led_positions=sim_cfg.ring.positions(sim_cfg.fired_led_ids))
            # not a daemon thread (started once the output folder is checked): an interrupted
            # run waits for XLA rather than aborting the process at exit
            pre = Precompiler([warm.warmup] if warm.uses_step else [], daemon=False)
            t0 = time.perf_counter()
            try:
                code = _run_simulate(sim_args, on_ready=pre.start if pre.jobs else None)
            except BaseException:
                if pre.running:
                    print("jmvps reconstruct: waiting for the background compilation to end ...", file=sys.stderr)
                raise
            pre.join()
            for e in pre.errors:  # the first view then compiles the step itself
                print(f"warning: compiling the step ahead failed ({type(e).__name__}: {e}); the first view compiles it",
                      file=sys.stderr)
            if pre.jobs and not pre.errors and code == EXIT_OK:
                print(f"compiled the per-view step alongside the simulation ({time.perf_counter() - t0:.1f} s for both)")
            del warm
            if code != EXIT_OK:
                return code
    elif not os.path.isfile(os.path.join(capture, "capture.json")):
        raise CommandError(f"{capture}: not a capture folder (no capture.json)")
    _use_compilation_cache(args.compilation_cache)  # (keeps a cache already set up above)
    res = reconstruct(capture, out, config=config, models=models, resume=args.resume, progress=args.progress,
                      max_views=args.max_views)
    if res.mesh is None:
        print(f"stopped after {len(res.names)} views; continue with --resume")
        return EXIT_OK
    r = res.report
    print(f"fused {r['num_fused']}/{r['num_views']} views; mesh {r['mesh']['vertices']} vertices -> {os.path.join(out, 'mesh.ply')}")
    if "mesh_metrics" in r:
        m = r["mesh_metrics"]
        print("F-score@0.5mm {:.4f}  precision {:.4f}  recall {:.4f}  Chamfer-L1 {:.4f} mm".format(
            m.get("fscore", float("nan")), m.get("precision", float("nan")), m.get("recall", float("nan")),
            m.get("chamfer_l1_mm", float("nan"))))
    print(f"report: {os.path.join(out, 'report.md')}")
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# jmvps evaluate


def _add_evaluate(subparsers) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="compare a reconstruction with a ground-truth mesh (F-score, Chamfer, poses)",
        description=(
            "F-score (at --threshold-mm), precision, recall and Chamfer-L1 between a reconstructed mesh "
            "(a mesh file or a reconstruction folder with mesh.ply) and a ground-truth mesh (a mesh file, "
            "or a simulated capture folder whose gt/ holds the mesh, poses and depth maps; then the "
            "ground truth is limited to the surface the views saw and pose errors are printed too)."
        ),
    )
    parser.add_argument("reconstruction", metavar="RECON_DIR_OR_MESH")
    parser.add_argument("ground_truth", metavar="GT_MESH_OR_CAPTURE")
    parser.add_argument("--threshold-mm", type=float, default=0.5, help="F-score distance threshold in mm (default: 0.5)")
    parser.add_argument("--points", type=_count(1000), default=100_000, help="points sampled per mesh (default: 100000)")
    parser.add_argument("--json", metavar="PATH", default=None, help="also write the figures as JSON")
    parser.set_defaults(run=_run_evaluate)


def _similarity(T, scale):
    import numpy as np

    S = np.asarray(T, np.float64).copy()
    S[:3, :3] *= scale
    return S


def _run_evaluate(args) -> int:
    import json

    import numpy as np
    import trimesh

    from . import metrics
    from .io import read_ground_truth

    rec = args.reconstruction
    mesh_path = os.path.join(rec, "mesh.ply") if os.path.isdir(rec) else rec
    if not os.path.isfile(mesh_path):
        raise CommandError(f"{mesh_path}: no such mesh file")
    try:
        mesh = trimesh.load(mesh_path, force="mesh")
    except Exception as e:  # trimesh raises many types
        raise CommandError(f"{mesh_path}: could not read the mesh ({e})") from None
    gt_views = None
    K = None
    T_gt = None
    if os.path.isdir(args.ground_truth):
        gt = read_ground_truth(args.ground_truth)
        if gt is None or gt.mesh is None:
            raise CommandError(f"{args.ground_truth}: no ground truth (gt/) in this capture folder")
        from .io import read_manifest

        K = read_manifest(args.ground_truth).K
        gt_mesh, gt_views = gt.mesh, gt.views
        T_gt = np.stack([v.T_world_cam for v in gt.views])
    else:
        try:
            gt_mesh = trimesh.load(args.ground_truth, force="mesh")
        except Exception as e:
            raise CommandError(f"{args.ground_truth}: could not read the mesh ({e})") from None
    out = {}
    poses_path = os.path.join(rec, "poses.json") if os.path.isdir(rec) else None
    if T_gt is not None and poses_path and os.path.isfile(poses_path):
        views = json.loads(open(poses_path).read())["views"]
        T_est = np.stack([np.asarray(v["T_world_cam"]) for v in views.values()])
        if len(T_est) == len(T_gt):
            pe = metrics.pose_errors(T_est, T_gt)
            mesh = mesh.copy()
            mesh.apply_transform(_similarity(pe.T_gt_est, pe.scale))
            out.update(max_rotation_deg=float(np.degrees(pe.rotation).max()), max_translation_mm=float(pe.translation.max() * 1e3),
                       mean_rotation_deg=float(np.degrees(pe.rotation).mean()), mean_translation_mm=float(pe.translation.mean() * 1e3))
    from .pipeline._report import evaluate_mesh

    out = {**evaluate_mesh(mesh, gt_mesh, gt_views=gt_views, K=K, tau_mm=args.threshold_mm, num_samples=args.points), **out}
    for k, v in out.items():
        print(f"{k:>22s}: {v:.5f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return EXIT_OK


_add_train = _placeholder("train", "train the shipped networks on simulated data", "issues 3, 4 and 5")

# --help order. Later issues replace a placeholder by the real _add_<name>.
COMMANDS: tuple[Callable, ...] = (_add_simulate, _add_reconstruct, _add_evaluate, _add_train)


# ----------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The ``jmvps`` parser with every command of :data:`COMMANDS`."""
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="jmvps",
        description="Incremental, uncalibrated multi-view photometric stereo for a moving camera with a ring of LEDs.",
    )
    parser.add_argument("--version", action="version", version=f"jmvps {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for add in COMMANDS:
        add(subparsers)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Runs ``jmvps`` with ``argv`` (default ``sys.argv[1:]``) and returns the exit code.

    Returns:
        0 on success, 2 on bad input (message on stderr) or a command not implemented yet,
        130 when interrupted.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help, --version and usage errors
        return int(exit_.code or 0) if isinstance(exit_.code, (int, type(None))) else EXIT_ERROR
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_ERROR
    try:
        return int(args.run(args))
    except (CommandError, ValueError, OSError) as error:
        # ValueError covers jmvps.io.CaptureFormatError and the simulator's checks; OSError
        # covers FileExistsError from the writer and disk errors.
        print(f"jmvps {args.command}: error: {error}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"jmvps {args.command}: interrupted; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
