"""Per-view time of the incremental pipeline, stage by stage (issue 8 target: <= 0.3 s median per
view after compilation; whole 36-view object <= 30 s including compilation).

Simulates the built-in default capture (``jmvps simulate`` defaults: sculpture, 250x250, 8 LEDs,
smooth path) or reads ``--capture``, and runs :class:`jmvps.pipeline.Session` with the default
:class:`jmvps.pipeline.PipelineConfig` over the first ``--views`` stops, then optionally the
end-of-capture correction and the mesh (``--finish``, with its sub-steps: see
:meth:`jmvps.pipeline.Session.finish`'s ``timings``). Prints per stage the first view (which
compiles), the second (first registration, compiles the tracking path) and the median / minimum
of the later views, the XLA compilations per view (:class:`jmvps.pipeline.CompileCounter`), and the
process CPU time per view; with the load average before and after (the CPU may be shared).

With ``--mode step`` (or ``both``, side by side on the same capture) it times the single
jitted per-view function :func:`jmvps.step` instead (one program: compiles on the first view
only; no feature fallback and no drift correction inside, see :mod:`jmvps.pipeline._step`).
``--profile`` then traces one more step on the last view (``jax.profiler``) and prints the time
of its XLA thunks summed by the JAX scope that made them (the step's named stages ``lights``,
``render``, ``normals``, ..., then ``jit(_calibrate)`` etc.; exclusive times, ``--profile-depth``
scope levels), the stage breakdown of
the one compiled program; it needs the program's HLO, compiled a second time (a hit of the
persistent compilation cache, which it turns on in a temporary folder unless
``--compilation-cache`` names one).

``--compilation-cache DIR`` sets ``jax_compilation_cache_dir`` (programs compiling in over a
second are stored there): run twice with the same DIR to time the first view with a warm cache.

Usage:
    python benchmarks/bench_pipeline.py --finish-from RUN_DIR   # e.g. the README demo's --out folder
    python benchmarks/bench_pipeline.py [--views 8] [--capture DIR] [--finish] [--mode session|step|both]
                                        [--engine auto|step|stages] [--profile [--profile-depth 2]]
                                        [--compilation-cache DIR]

Writes ``benchmarks/results/bench_pipeline.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import time

import numpy as np

OUT = pathlib.Path(__file__).parent / "results" / "bench_pipeline.json"
STAGES = ("lights", "depth_prior", "normals", "refine", "register", "fusion", "drift")
#: sub-steps of Session.finish (its ``timings``): pose graph (pairwise ICP + solve), the model
#: rounds' re-integrations and render + ICP of every view, the final volume, marching cubes
FINISH_STEPS = ("pose_graph", "model_fuse", "model_register", "reintegrate", "mesh")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=8, help="stops to process (default 8)")
    ap.add_argument("--capture", default=None, help="capture folder (default: simulate the built-in object)")
    ap.add_argument("--finish", action="store_true", help="also time the end-of-capture correction and the mesh")
    ap.add_argument("--finish-from", metavar="RUN_DIR", default=None,
                    help="time only Session.finish, replayed from a reconstruction's RUN_DIR/checkpoint (capture: "
                         "--capture or RUN_DIR/capture; compiled programs dropped after the resume, as in a run)")
    ap.add_argument("--mode", choices=("session", "step", "both"), default="session",
                    help="time the Session (stage breakdown), the jitted jmvps.step, or both")
    ap.add_argument("--engine", choices=("auto", "step", "stages"), default="auto",
                    help="PipelineConfig.engine of the Session (stages: the per-stage breakdown)")
    ap.add_argument("--profile", action="store_true", help="step mode: trace one later step, time per JAX scope")
    ap.add_argument("--profile-depth", type=int, default=2, help="scope levels of the --profile table (default 2)")
    ap.add_argument("--compilation-cache", default=None, help="jax_compilation_cache_dir (persistent compilation cache)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    if args.profile and args.mode == "session":
        ap.error("--profile times jmvps.step: use --mode step or both")

    import jax

    if args.compilation_cache or args.profile:
        import tempfile

        jax.config.update("jax_compilation_cache_dir", args.compilation_cache or tempfile.mkdtemp(prefix="jmvps_cc_"))

    from jmvps import io, pipeline, sim

    if args.finish_from:
        return _bench_finish_from(args)
    load0 = os.getloadavg()
    if args.capture is None:
        cfg = dataclasses.replace(sim.SimConfig(), num_stops=args.views)
        mesh = sim.make_object("sculpture", seed=0, radius=cfg.object_radius)
        cap, gt = sim.simulate_capture(mesh, cfg, seed=0, progress=False)
    else:
        cap, gt = io.read_capture(args.capture), io.read_ground_truth(args.capture)
    views = list(cap.views)[: args.views]
    gts = [None] * len(views) if gt is None else list(gt.views)[: args.views]
    config = pipeline.PipelineConfig(engine=args.engine)
    models = pipeline.load_models(config)
    step_out = (_bench_step(cap, views, config, models, profile_depth=args.profile_depth if args.profile else None)
                if args.mode in ("step", "both") else None)
    if args.mode == "step":
        _write(args.out, dict(step=step_out, load_before=load0, load_after=os.getloadavg(), cpus=os.cpu_count(),
                              image_size=list(cap.image_size), config=config.to_dict()))
        return 0
    t_start = time.perf_counter()
    session = pipeline.Session(cap.K, cap.image_size, config, models, led_positions=cap.led_positions)
    rows = []
    for v, g in zip(views, gts):
        t0, c0 = time.perf_counter(), time.process_time()
        r = session.process(v, g)
        rows.append(dict(view=v.name, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0, code=int(r.code),
                         compiles=int(r.timings["compiles"]), compile_s=float(r.timings["compile_s"]),
                         stages={k: float(v) for k, v in r.timings.items() if k not in ("compiles", "compile_s")}))
        print(f"view {v.name}: {rows[-1]['wall_s']:.2f} s (cpu {rows[-1]['cpu_s']:.2f} s), "
              f"{rows[-1]['compiles']} compilations ({rows[-1]['compile_s']:.1f} s), code {r.code}", flush=True)
    finish_s = finish_steps = None
    if args.finish:
        t0, c0 = time.perf_counter(), time.process_time()
        finish_steps = {}
        session.finish(timings=finish_steps)
        finish_s = time.perf_counter() - t0
        finish_steps["cpu_s"] = time.process_time() - c0
    total_s = time.perf_counter() - t_start
    load1 = os.getloadavg()

    later = rows[2:] if len(rows) > 2 else rows[-1:]
    summary = {}
    print(f"\n{'stage':<12} {'first':>8} {'second':>8} {'median later':>13} {'min later':>10}")
    # the stages the engine reports (PipelineConfig.engine: "stages" -> lights ... fusion; "step" -> step, features)
    present = [s for s in STAGES + ("step", "features", "photometric_scale") if any(s in r["stages"] for r in rows)]
    for s in present + ["total"]:
        get = (lambda r: r["wall_s"]) if s == "total" else (lambda r, s=s: r["stages"].get(s, 0.0))
        vals = [get(r) for r in later]
        summary[s] = dict(first=get(rows[0]), second=get(rows[1]) if len(rows) > 1 else None,
                          median_later=float(np.median(vals)), min_later=float(np.min(vals)))
        sec = summary[s]["second"]
        print(f"{s:<12} {summary[s]['first']:8.3f} {sec if sec is None else round(sec, 3):>8} "
              f"{summary[s]['median_later']:13.3f} {summary[s]['min_later']:10.3f}")
    cpu_later = float(np.median([r["cpu_s"] for r in later]))
    comp_later = [r["compiles"] for r in later]
    print(f"\nlater views: median CPU {cpu_later:.2f} s per view, compilations {comp_later}")
    if finish_s is not None:
        _print_finish(finish_s, finish_steps)
    print(f"whole run ({len(rows)} views{' + finish' if finish_s is not None else ''}, incl. compilation and model "
          f"loading): {total_s:.1f} s; load average {load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} CPUs")
    out = dict(views=rows, summary=summary, cpu_median_later_s=cpu_later, finish_s=finish_s, finish_steps=finish_steps, total_s=total_s,
               load_before=load0, load_after=load1, cpus=os.cpu_count(), machine=platform.processor() or platform.machine(),
               image_size=list(cap.image_size), config=config.to_dict(), step=step_out)
    _write(args.out, out)
    return 0


def _print_finish(finish_s, steps):
    print(f"end of capture (correction + mesh): {finish_s:.1f} s (CPU {steps['cpu_s']:.1f} s); "
          f"{int(steps.get('compiles', 0))} compilations ({steps.get('compile_s', 0.0):.1f} s)")
    for k in FINISH_STEPS:
        if k in steps:
            print(f"  {k:<15} {steps[k]:7.2f} s")


def _bench_finish_from(args) -> int:
    """``Session.finish`` alone on a stored run: resume its checkpoint (which re-integrates the
    views), drop every compiled program (``jax.clear_caches``: a run's end stage compiles its own,
    the per-view step being one program), then time ``finish`` (cold) and once more (warm)."""
    import jax

    from jmvps import io, pipeline

    run = pathlib.Path(args.finish_from)
    cap_dir = pathlib.Path(args.capture) if args.capture else run / "capture"
    man = io.read_manifest(cap_dir)
    config = pipeline.PipelineConfig()
    if json.loads((run / "checkpoint" / "session.json").read_text())["config"] != config.to_dict():
        print("warning: the run's PipelineConfig is not the default one; finish runs with the default")
    out = dict(run=str(run), load_before=os.getloadavg(), cpus=os.cpu_count())
    for rep in ("cold", "warm"):
        session = pipeline.Session.resume(run / "checkpoint", man.K, man.image_size, config, pipeline.Models(),
                                          led_positions=man.led_positions)
        session.checkpoint_dir = None  # (finish writes nothing; keep the run's checkpoint untouched)
        if rep == "cold":
            jax.clear_caches()
        steps = {}
        t0, c0 = time.perf_counter(), time.process_time()
        session.finish(timings=steps)
        finish_s = time.perf_counter() - t0
        steps["cpu_s"] = time.process_time() - c0
        print(f"[{rep}] ", end="")
        _print_finish(finish_s, steps)
        out[rep] = dict(finish_s=finish_s, steps=steps, load=os.getloadavg())
    print(f"load average {out['load_before'][0]:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    _write(args.out, dict(finish_from=out))
    return 0


def _write(path, out):
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")


def _bench_step(cap, views, config, models, *, profile_depth=None):
    """Per-view wall time of ``jmvps.step`` (the first view compiles the one program); with
    ``profile_depth``, :func:`_profile_step` on the last view."""
    import jax

    import jmvps
    from jmvps import pipeline

    t_start = time.perf_counter()
    params = pipeline.step_params(cap.K, cap.image_size, cap.led_positions, config=config, models=models)
    state = pipeline.init_state(params)
    rows = []
    for v in views:
        t0, c0 = time.perf_counter(), time.process_time()
        with pipeline.CompileCounter() as cc:
            state, out = jmvps.step(params, state, pipeline.StepView.from_view(v))
            jax.block_until_ready(out)
        rows.append(dict(view=v.name, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0, code=int(out.code),
                         compiles=cc.count, compile_s=cc.seconds))
        print(f"step view {v.name}: {rows[-1]['wall_s']:.3f} s (cpu {rows[-1]['cpu_s']:.2f} s), "
              f"{cc.count} compilations ({cc.seconds:.1f} s), code {int(out.code)}", flush=True)
    total = time.perf_counter() - t_start
    later = rows[1:] or rows
    res = dict(views=rows, median_later_s=float(np.median([r["wall_s"] for r in later])),
               min_later_s=float(np.min([r["wall_s"] for r in later])),
               cpu_median_later_s=float(np.median([r["cpu_s"] for r in later])), first_s=rows[0]["wall_s"], total_s=total,
               fused=int(sum(r["code"] == 0 for r in rows)))
    print(f"jmvps.step: first view {res['first_s']:.1f} s (compiles), later views median {res['median_later_s']:.3f} s "
          f"(min {res['min_later_s']:.3f}, CPU {res['cpu_median_later_s']:.2f}), {len(rows)} views in {total:.1f} s, "
          f"{res['fused']} fused\n", flush=True)
    if profile_depth is not None:
        res["profile"] = _profile_step(params, state, pipeline.StepView.from_view(views[-1]), profile_depth)
    return res


def _profile_step(params, state, view, depth: int, top: int = 25):
    """Exclusive time of the XLA thunks of one :func:`jmvps.step` call, summed by JAX scope.

    The trace (``jax.profiler``) names each thunk by its HLO instruction; the compiled program's
    HLO text gives the instruction's ``op_name`` (``jit(_step_jit)/while/body/jit(_calibrate)/...``),
    whose first ``depth`` scopes after the step's own (control flow left out) name the row. Time
    is exclusive (nested thunks, e.g. a loop's body, count for their own scope); with the CPU's
    thread pool the rows may add up to more than the wall time."""
    import collections
    import glob
    import gzip
    import re
    import tempfile

    import jax

    import jmvps
    from jmvps.pipeline import _step

    folder = tempfile.mkdtemp(prefix="jmvps_trace_")
    t0 = time.perf_counter()
    with jax.profiler.trace(folder):
        state, out = jmvps.step(params, state, view)  # (the state given is donated)
        jax.block_until_ready(out)
    wall = time.perf_counter() - t0
    hlo = _step._step_jit.lower(params, state, view).compile().as_text()
    control = {"while", "body", "cond", "closed_call", "checkpoint", "remat", "pjit"}
    scope = {}
    for line in hlo.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", line)
        if m:
            parts = [p for p in m.group(2).split("/")[1:] if p not in control and not p.startswith("branch_")]
            scope[m.group(1)] = "/".join(parts[:depth]) or "(step)"
    events = json.load(gzip.open(glob.glob(f"{folder}/**/*.trace.json.gz", recursive=True)[0]))["traceEvents"]
    by_thread = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and e["name"] in scope:
            by_thread[e["tid"]].append(e)
    excl = collections.Counter()
    for es in by_thread.values():
        es.sort(key=lambda e: (e["ts"], -e["dur"]))
        child = [0.0] * len(es)
        stack = []
        for i, e in enumerate(es):
            while stack and es[stack[-1]]["ts"] + es[stack[-1]]["dur"] <= e["ts"]:
                stack.pop()
            if stack:
                child[stack[-1]] += e["dur"]
            stack.append(i)
        for e, c in zip(es, child):
            excl[scope[e["name"]]] += (e["dur"] - c) / 1e3
    total = sum(excl.values())
    print(f"profile of one step (traced, {wall:.3f} s wall; thunks {total:.0f} ms), by scope:")
    for name, ms in excl.most_common(top):
        print(f"  {ms:8.1f} ms  {100 * ms / total:5.1f} %  {name}")
    return dict(wall_s=wall, depth=depth, scopes_ms=dict(excl.most_common()))


if __name__ == "__main__":
    raise SystemExit(main())
