"""The paper's pipeline experiments on our simulated captures (issue 8), and evaluate/RESULTS.md.

One subcommand per experiment, ``all`` runs them in turn; every reconstruction is a
:func:`jmvps.pipeline.reconstruct` run whose ``report.json`` gives the figures (mesh in the frame
of the ground-truth trajectory after the rigid trajectory alignment; F-score at 0.5 mm and
Chamfer-L1 against the surface the views saw). Each experiment writes
``evaluate/results/tables/<name>.json``; ``results`` (also run by ``all``) turns every JSON found
there, plus the component evaluations in ``evaluate/results/*.json``, into ``evaluate/RESULTS.md``
with the command that made each table.

Experiments (paper table / figure):

- ``table1``: F-score per object: ours (no drift correction), ours + IBA (incremental
  sliding-window pose graph), ours + MVR (global correction at the end), with Table 2's timing per
  object and per frame and Fig. 4 / Appendix C's per-frame pose errors;
- ``table4``: predicted (LCNet, pooled) vs ground-truth lights, Chamfer and F per object;
- ``table5``: 0-3 uncontrolled external lights, without and with a dark frame per stop;
- ``table6``: 3-8 LEDs fired;
- ``fig6a``: fusing the refined depths vs the raw aligned priors (``refine_mode="prior_only"``);
- ``fig6b``: smooth / square / zigzag trajectories;
- ``seeds``: README's demo (the built-in sculpture, matte, the CLI's defaults) for several seeds
  (``--seeds``; the seed draws the object, the capture's noise and the MC dropout, as
  ``jmvps reconstruct --seed``): the spread of the headline figure.
(Fig. 5b, the uncertainty ablation, is ``evaluate/eval_refine.py``; it is listed in RESULTS.md.)

Objects: the shared meshes (``--meshes``, never used for training) and the sphere, each with a
material preset in the spirit of DiLiGenT-MV (:data:`MATERIALS`). ``--quick`` runs every
experiment small (fewer views, smaller images, coarser TSDF) to check the machinery; its figures
are marked as such in RESULTS.md.

Usage:
    python evaluate/eval_tables.py all [--quick] [--objects bunny spot ...]
    python evaluate/eval_tables.py table1 --objects sphere --views 12
    python evaluate/eval_tables.py seeds --seeds 0 1 2 3 [--set light_iterations=1]
    python evaluate/eval_tables.py results

``--set KEY=VALUE`` (repeatable) overrides a :class:`jmvps.pipeline.PipelineConfig` field in every
reconstruction of the run (a Python literal; recorded in the table's command).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import glob
import json
import os
import pathlib
import shlex
import shutil
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
TABLES = HERE / "results" / "tables"
RESULTS_MD = HERE / "RESULTS.md"
MESH_DIR = "/work/shared/data/meshes"
#: material preset per object, in the spirit of DiLiGenT-MV (matte, glossy and metallic objects)
MATERIALS = {"sphere": "matte", "stanford-bunny": "matte", "spot": "glossy", "suzanne": "glossy",
             "beetle": "glossy", "teapot": "metallic"}
EXPERIMENTS = ("table1", "table4", "table5", "table6", "fig6a", "fig6b", "seeds")


def _objects(args):
    names = args.objects or (["sphere"] + sorted(pathlib.Path(p).stem for p in glob.glob(os.path.join(args.meshes, "*.obj"))))
    return names


def _mesh(name, args, radius, *, object_seed=0):
    from jmvps import sim

    if name in ("sphere", "sculpture", "blob"):
        return sim.make_object(name, seed=object_seed, radius=radius)
    path = os.path.join(args.meshes, name + ".obj")
    if not os.path.isfile(path):
        raise SystemExit(f"{path}: no such mesh (pass --meshes DIR or a built-in name)")
    return sim.load_mesh(path, radius=radius)


def _sim_config(args, **kw):
    from jmvps import sim

    d = sim.SimConfig()
    H = W = args.size
    f = d.fx * args.size / min(d.image_size)
    return dataclasses.replace(d, image_size=(H, W), fx=f, fy=f, cx=(W - 1) / 2.0, cy=(H - 1) / 2.0,
                               num_stops=args.views, **kw)


def _pipeline_config(args, **kw):
    from jmvps.pipeline import PipelineConfig

    return PipelineConfig(tsdf_resolution=args.resolution, num_samples=args.samples, **{**kw, **dict(args.set or {})})


#: the last simulated capture, keyed by (object, simulator settings): runs that differ only in the
#: reconstruction (Table 1's variants, Table 4, Fig. 6a) render it once
_CAPTURE_CACHE: dict = {}


def _capture(name, args, sim_kw, *, object_seed=0):
    from jmvps import sim

    key = (name, args.seed, object_seed, repr(sorted((sim_kw or {}).items())))
    if key not in _CAPTURE_CACHE:
        _CAPTURE_CACHE.clear()
        sim_cfg = _sim_config(args, material=MATERIALS.get(name, "matte"), **(sim_kw or {}))
        mesh = _mesh(name, args, sim_cfg.object_radius, object_seed=object_seed)
        _CAPTURE_CACHE[key] = (sim_cfg,) + sim.simulate_capture(mesh, sim_cfg, seed=args.seed, progress=False)
    return _CAPTURE_CACHE[key]


def _reconstruct(name, args, tag, *, sim_kw=None, config_kw=None, resume_from=None, object_seed=0):
    """One simulated capture of ``name`` reconstructed; returns the report's figures."""
    from jmvps import pipeline

    sim_cfg, capture, gt = _capture(name, args, sim_kw, object_seed=object_seed)
    out = pathlib.Path(args.work) / f"{name}-{tag}"
    if resume_from is not None:  # same per-view stages, another end-of-capture stage
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(resume_from / "checkpoint", out / "checkpoint")
    t0 = time.perf_counter()
    res = pipeline.reconstruct(capture, out, config=_pipeline_config(args, **(config_kw or {})), ground_truth=gt,
                               progress=args.progress, write_views=False, resume=resume_from is not None)
    wall = time.perf_counter() - t0
    r = res.report
    m = r.get("mesh_metrics", {})
    t = r["timing_per_view_s"]
    row = dict(object=name, tag=tag, material=sim_cfg.material if isinstance(sim_cfg.material, str) else "custom",
               views=len(capture.views), fused=r["num_fused"], fscore=m.get("fscore"), precision=m.get("precision"),
               recall=m.get("recall"), chamfer_mm=m.get("chamfer_l1_mm"), wall_s=wall,
               fscore_icp=r.get("mesh_metrics_icp", {}).get("fscore"),
               per_view_median_s=t["total"]["median"], first_view_s=t["total"]["first"], mesh_s=r["mesh_extraction_s"],
               stages_median_s={k: v["median"] for k, v in t.items() if k != "total"},
               rotation_deg=r.get("pose", {}).get("rotation_deg"), translation_mm=r.get("pose", {}).get("translation_mm"),
               light_error_deg=r.get("lights", {}).get("direction_error_deg"), ard=r.get("depth", {}).get("ard_refined"),
               seed=args.seed, normal_mae_deg=r.get("normals", {}).get("mae_deg"),
               mean_rotation_deg=r.get("pose", {}).get("mean_rotation_deg"),
               mean_translation_mm=r.get("pose", {}).get("mean_translation_mm"))
    row["registered"] = registered_views(out)
    print(f"  {name:>15s} {tag:<18s} F {_f(row['fscore'])}  Chamfer {_f(row['chamfer_mm'])} mm  "
          f"{row['fused']}/{row['views']} fused  {wall:.0f} s", flush=True)
    return row, out


def registered_views(run_dir):
    """Views of a run whose pose came from a registration (not the first view, not a lost view
    fused at the odometry prediction, ``source == "odometry-only"``), from its ``poses.json``;
    None when the file is missing. "fused" alone hides a tracker that lost every view."""
    path = pathlib.Path(run_dir) / "poses.json"
    if not path.is_file():
        return None
    views = json.loads(path.read_text())["views"].values()
    return sum(1 for v in views if v.get("fused") and v.get("source") not in ("nominal", "odometry-only"))


def _f(x, nd=3):
    return "-" if x is None else f"{x:.{nd}f}"


def _save(name, rows, args):
    TABLES.mkdir(parents=True, exist_ok=True)
    try:
        commit = subprocess.run(["git", "-C", str(HERE), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    for r in rows:
        r.setdefault("commit", commit)
    path = TABLES / f"{name}.json"
    if args.objects and path.is_file():  # a run for some objects keeps the other objects' rows
        done = {r["object"] for r in rows}
        rows = [r for r in json.loads(path.read_text())["rows"] if r["object"] not in done] + rows
    settings = dict(commit=commit, views=args.views, size=args.size, resolution=args.resolution, samples=args.samples, seed=args.seed,
                    quick=args.quick, command="python evaluate/eval_tables.py " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    path.write_text(json.dumps(dict(settings=settings, rows=rows), indent=1))
    print(f"wrote {TABLES / (name + '.json')}")


def run_table1(args):
    rows = []
    for name in _objects(args):
        ours, out = _reconstruct(name, args, "ours", config_kw=dict(drift="none"))
        mvr, _ = _reconstruct(name, args, "ours+MVR", config_kw=dict(drift="global"), resume_from=out)
        iba, _ = _reconstruct(name, args, "ours+IBA", config_kw=dict(drift="incremental"))
        rows += [ours, iba, mvr]
        _save("table1", rows, args)  # after every object: a stopped run keeps what it finished


def _ablation(exp, args, settings, *, all_objects=False):
    """Reconstructs each object (the first one only unless ``--objects`` or ``all_objects``) once
    per ``(tag, sim_kw, config_kw)`` in ``settings``, with the ablations' drift correction."""
    names = _objects(args) if (all_objects or args.objects) else _objects(args)[:1]
    rows = []
    for name in names:
        for tag, sim_kw, config_kw in settings:
            row, _ = _reconstruct(name, args, tag, sim_kw=sim_kw, config_kw=dict(dict(drift=args.drift), **config_kw))
            rows.append(row)
            _save(exp, rows, args)


def run_table4(args):
    _ablation("table4", args, [(f"lights={x}", {}, dict(lights=x)) for x in ("lcnet", "ground_truth")], all_objects=True)


def run_table5(args):
    # the paper's setting (the LED images only), then the same captures with a dark frame per
    # stop (every LED off), which the pipeline subtracts (jmvps.io.led_images)
    _ablation("table5", args, [(f"external={k}", dict(external_lights=k), {}) for k in range(4)]
              + [(f"external={k}, dark frame", dict(external_lights=k, dark_frame=True), {}) for k in range(1, 4)])


def run_table6(args):
    from jmvps import sim

    _ablation("table6", args, [(f"leds={n}", dict(led_ids=sim.select_leds(n)), {}) for n in range(3, 9)])


def run_fig6a(args):
    _ablation("fig6a", args, [(f"fuse={m}", {}, dict(refine_mode=m)) for m in ("eq3", "prior_only")])


def run_fig6b(args):
    _ablation("fig6b", args, [(f"trajectory={t}", dict(trajectory=t), {}) for t in ("smooth", "square", "zigzag")])


def run_seeds(args):
    """README's demo object per seed (object, capture noise and dropout drawn from it, as the
    CLI's ``--seed``), reconstructed with the CLI's drift correction (``--drift``)."""
    rows = []
    for name in args.objects or ["sculpture"]:
        for seed in args.seeds:
            a = argparse.Namespace(**{**vars(args), "seed": seed})
            row, _ = _reconstruct(name, a, f"seed={seed}", config_kw=dict(drift=args.drift, seed=seed), object_seed=seed)
            rows.append(row)
            _save("seeds", rows, args)


# ---------------------------------------------------------------------------------- RESULTS.md
def _table(headers, rows):
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return lines


def _section(title, data, body):
    s = data["settings"]
    note = " **(quick settings: machinery check, not the paper's protocol)**" if s.get("quick") else ""
    commits = sorted({r.get("commit") or s.get("commit") or "?" for r in data["rows"]})
    return [f"## {title}", "", f"last run `{s['command']}` — {s['views']} views, {s['size']}² px, TSDF {s['resolution']}, "
            f"S = {s['samples']}{note}; code at commit {', '.join(commits)}", ""] + body + (
                ["", f"Note: {s['note']}"] if s.get("note") else []) + [""]


#: the paper's figures for the same experiments (on DiLiGenT-MV objects, not our captures), quoted
#: under our tables for comparison
PAPER = {
    "table4": "Chamfer-L1 (mm) with predicted / ground-truth lights: BEAR 0.418 / 0.394, BUDDHA 0.542 / 0.562, "
              "COW 0.427 / 0.433, READING 0.419 / 0.428, POT2 0.612 / 0.597.",
    "table5": "F-score with 0 / 1 / 2 / 3 external lights: BEAR 0.882 / 0.784 / 0.522 / 0.441, "
              "BUDDHA 0.911 / 0.882 / 0.721 / 0.539 (no dark frame).",
    "table6": "F-score with 3 / 4 / 5 / 6 / 7 / 8 LEDs: BEAR 0.491 / 0.506 / 0.767 / 0.803 / 0.868 / 0.882, "
              "BUDDHA 0.485 / 0.667 / 0.806 / 0.890 / 0.902 / 0.911.",
}


def write_results(args=None):
    lines = ["# jmvps — results of the paper's experiments on simulated captures", "",
             "Generated by `python evaluate/eval_tables.py results` from `evaluate/results/tables/*.json` "
             "(pipeline experiments, `python evaluate/eval_tables.py all`) and the component evaluations in "
             "`evaluate/results/*.json`. F-score at 0.5 mm and Chamfer-L1 (mm) against the ground-truth surface "
             "seen by at least one view, mesh in the frame of the ground-truth trajectory after a rigid "
             "trajectory alignment. Missing sections have not been run yet.", ""]
    load = lambda n: json.loads((TABLES / f"{n}.json").read_text()) if (TABLES / f"{n}.json").is_file() else None  # noqa: E731
    d = load("table1")
    if d:
        by = {}
        for r in d["rows"]:
            by.setdefault(r["object"], {})[r["tag"]] = r
        reg = lambda r: "-" if r.get("registered") is None else str(r["registered"])  # noqa: E731
        body = _table(["object", "material", "ours", "ours + IBA", "ours + MVR", "ours + MVR, ICP-refined alignment",
                       "Chamfer ours + MVR (mm)", "views fused (ours / IBA)", "views registered (ours / IBA)", "commit"],
                      [[o, t["ours"]["material"], _f(t.get("ours", {}).get("fscore")), _f(t.get("ours+IBA", {}).get("fscore")),
                        _f(t.get("ours+MVR", {}).get("fscore")), _f(t.get("ours+MVR", {}).get("fscore_icp")),
                        _f(t.get("ours+MVR", {}).get("chamfer_mm")),
                        f"{t['ours']['fused']} / {t.get('ours+IBA', {}).get('fused', '-')} of {t['ours']['views']}",
                        f"{reg(t['ours'])} / {reg(t.get('ours+IBA', {}))} of {t['ours']['views'] - 1}",
                        t["ours"].get("commit", "?")] for o, t in by.items()])
        body += ["", "Views registered: poses from a registration (the first view excluded); every other fused view was "
                 "lost by the tracker and fused at the robot's odometry prediction (`lost_views=\"odometry\"`). "
                 "ICP-refined alignment: the report's `mesh_metrics_icp` (the trajectory alignment refined by ICP onto "
                 "the ground-truth surface, as Tanks and Temples; it removes e.g. the sphere's unobservable rotation "
                 "about its centre)."]
        lines += _section("Table 1 — F-score per object", d, body)
        body = _table(["object", "first view (s)", "median per view (s)", "mesh (s)", "whole run (s)", "slowest stage (median s)"],
                      [[o, _f(t["ours"]["first_view_s"], 1), _f(t["ours"]["per_view_median_s"], 2), _f(t["ours"]["mesh_s"], 1),
                        _f(t["ours"]["wall_s"], 0),
                        "{} {:.2f}".format(*max(t["ours"]["stages_median_s"].items(), key=lambda kv: kv[1]))] for o, t in by.items()])
        lines += _section("Table 2 — timing (run \"ours\")", d, body)
        body = _table(["object", "variant", "max rotation (deg)", "mean rotation (deg)", "max translation (mm)", "mean translation (mm)"],
                      [[r["object"], r["tag"], _f(max(r["rotation_deg"]), 2), _f(float(np.mean(r["rotation_deg"])), 2),
                        _f(max(r["translation_mm"]), 2), _f(float(np.mean(r["translation_mm"])), 2)]
                       for r in d["rows"] if r.get("rotation_deg")])
        lines += _section("Fig. 4 / Appendix C — pose error over the frames (per-frame values in table1.json)", d, body)
    for name, title, key in (("table4", "Table 4 — predicted vs ground-truth lights", "tag"),
                             ("table5", "Table 5 — uncontrolled external lights", "tag"),
                             ("table6", "Table 6 — number of LEDs fired", "tag"),
                             ("fig6a", "Fig. 6a — fusing refined depths vs raw aligned priors", "tag"),
                             ("fig6b", "Fig. 6b — trajectories", "tag")):
        d = load(name)
        if d:
            body = _table(["object", "setting", "F-score", "Chamfer (mm)", "fused", "light error (deg)", "depth ARD"],
                          [[r["object"], r[key], _f(r["fscore"]), _f(r["chamfer_mm"]), f"{r['fused']}/{r['views']}",
                            _f(r["light_error_deg"], 2), _f(r["ard"], 4)] for r in d["rows"]])
            if name in PAPER:
                body += ["", f"The paper (DiLiGenT-MV objects): {PAPER[name]}"]
            lines += _section(title, d, body)
    d = load("seeds")
    if d:
        rows = d["rows"]
        body = _table(["object", "seed", "F-score", "F-score, ICP-refined alignment", "precision", "recall", "Chamfer (mm)",
                       "depth ARD", "normal MAE (deg)", "mean rotation (deg)", "registered", "median per view (s)", "whole run (s)"],
                      [[r["object"], r["seed"], _f(r["fscore"]), _f(r.get("fscore_icp")), _f(r["precision"]), _f(r["recall"]),
                        _f(r["chamfer_mm"]),
                        _f(r["ard"], 4), _f(r.get("normal_mae_deg"), 2), _f(r.get("mean_rotation_deg"), 2),
                        f"{r['registered']}/{r['views'] - 1}", _f(r["per_view_median_s"], 2), _f(r["wall_s"], 0)] for r in rows])
        fs = [r["fscore"] for r in rows if r["fscore"] is not None]
        if fs:
            body += ["", f"F-score over the {len(fs)} runs: min {min(fs):.3f}, median {float(np.median(fs)):.3f}, max {max(fs):.3f}."]
        fi = [r["fscore_icp"] for r in rows if r.get("fscore_icp") is not None]
        if fi:
            body += [f"After an ICP refinement of the trajectory alignment onto the ground truth (Tanks and Temples "
                     f"style; the reconstruction itself unchanged): min {min(fi):.3f}, median {float(np.median(fi)):.3f}, "
                     f"max {max(fi):.3f}."]
        lines += _section("Seeds — README's demo object (the headline figure's spread)", d, body)
    missing = [n for n in EXPERIMENTS if load(n) is None]
    if missing:
        lines += ["## Not run yet", "", "Pipeline experiments without results: " + ", ".join(f"`{n}`" for n in missing)
                  + " (`python evaluate/eval_tables.py all` runs them).", ""]
    comp = [("lights.json", "Light estimation (issue 3)", "python evaluate/eval_lights.py"),
            ("normals.json", "Normals per material family (issue 4)", "python evaluate/eval_normals.py"),
            ("normals_led_ablation.json", "Normals, LED-count ablation (Table 6, normals only)", "python evaluate/eval_normals.py"),
            ("refine_ard.json", "Fig. 5b — uncertainty ablation, depth ARD (issue 5)", "python evaluate/eval_refine.py"),
            ("eval_tsdf.json", "TSDF fusion of ground-truth depths vs Open3D (issue 6)", "python evaluate/eval_tsdf.py"),
            ("eval_pose.json", "Registration and pose graph on ground-truth depths (issue 7)", "python evaluate/eval_pose.py")]
    lines += ["## Component evaluations", "", "Figures in these files; the command that writes each:", ""]
    for f, title, cmd in comp:
        if (HERE / "results" / f).is_file():
            lines.append(f"- {title}: `evaluate/results/{f}` — `{cmd}`")
    RESULTS_MD.write_text("\n".join(lines) + "\n")
    print(f"wrote {RESULTS_MD}")


def _setting(text):
    """``KEY=VALUE`` -> ``(key, value)`` for ``--set``, the value a Python literal (a bare word is
    a string); the key must be a :class:`jmvps.pipeline.PipelineConfig` field."""
    from jmvps.pipeline import PipelineConfig

    key, sep, value = text.partition("=")
    fields = {f.name for f in dataclasses.fields(PipelineConfig)}
    if not sep or key not in fields:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(fields))}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", choices=EXPERIMENTS + ("all", "results"))
    ap.add_argument("--objects", nargs="*", default=None, help="object names (shared mesh stems or built-ins); default: sphere + all shared meshes")
    ap.add_argument("--meshes", default=MESH_DIR)
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--size", type=int, default=250, help="image side in pixels")
    ap.add_argument("--resolution", type=int, default=512, help="TSDF voxels along the longest side")
    ap.add_argument("--samples", type=int, default=10, help="MC-dropout samples")
    ap.add_argument("--drift", default="global", help="drift correction of the ablations (default: the CLI's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3], help="seeds of the seeds experiment")
    ap.add_argument("--set", action="append", type=_setting, metavar="KEY=VALUE",
                    help="override a PipelineConfig field in every reconstruction (a Python literal)")
    ap.add_argument("--quick", action="store_true", help="8 views, 128² px, TSDF 192, S = 4 (a machinery check)")
    ap.add_argument("--work", default="/tmp/jmvps_eval_tables", help="folder for the reconstructions")
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.views, args.size, args.resolution, args.samples = min(args.views, 8), min(args.size, 128), min(args.resolution, 192), min(args.samples, 4)
    todo = EXPERIMENTS if args.experiment == "all" else (() if args.experiment == "results" else (args.experiment,))
    for name in todo:
        print(f"== {name}", flush=True)
        globals()[f"run_{name}"](args)
    write_results(args)


if __name__ == "__main__":
    main()
