"""Speed of the Eq. 3 refinement (CG fast path, L-BFGS) and of the depth network, 250x250, this CPU.

One simulated view of a procedural blob (default rig), normals/confidence from
jmvps.refine.perturb_normals, a synthetic prior (jmvps.depth.degrade_depth_prior, aligned).
Reported: median (and min) wall time and median process CPU time after compilation over --repeats
calls, for two call styles (box: concrete arrays, solved on the mask's bounding box, as the pipeline
calls refine_depth; frame: inside jax.jit, full frame), for CG (multigrid preconditioner, the fast
path) and a sweep of L-BFGS gradient tolerances, with the relative energy gap (E - E*) / E* (E* from
Jacobi CG at tol 1e-7) and the relative difference of the log-depth correction to that reference,
||d - d_ref|| / ||d_ref|| (d = zeta - zeta_pd); the Jacobi-preconditioned solvers as before for
comparison. Targets (issue 5): fast path <= 30 ms, L-BFGS to a 1e-4 gap <= 150 ms. The machine is
shared: the load average is printed and stored, and the timings scale with it.

Usage:
    nice -n 10 python benchmarks/bench_refine.py [--repeats 10] [--out benchmarks/results/bench_refine.json]
"""

from __future__ import annotations

import argparse
import os
import json
import time
from pathlib import Path

import jax
import numpy as np

from jmvps import depth as D
from jmvps import refine as R
from jmvps import sim


TARGET_FAST_MS = 30.0  # issue 5: fast path per 250x250 view, after compilation
TARGET_LBFGS_MS = 150.0  # issue 5: L-BFGS to a 1e-4 relative energy gap


def _time(fn, repeats):
    """Median and min wall time, and median process CPU time, after one warm-up call."""
    jax.block_until_ready(fn())
    ts, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return float(np.median(ts)), float(np.min(ts)), float(np.median(cs))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/results/bench_refine.json")
    args = ap.parse_args()

    cfg = sim.SimConfig(num_stops=1)
    view, gt = next(sim.simulate_views(sim.make_object("blob", seed=3), cfg, seed=0))
    mask, z, K = gt.mask, gt.depth, cfg.K
    normals, conf = R.perturb_normals(jax.random.PRNGKey(0), gt.normals, mask, depth=z)
    prior = D.align_depth_prior(D.degrade_depth_prior(jax.random.PRNGKey(1), z, mask), z, mask).depth
    zeta_pd = np.log(np.where(mask, np.asarray(prior), 1.0))
    box = R._refine._mask_box(mask, mask.shape)
    report = {"image_size": list(cfg.image_size), "mask_pixels": int(mask.sum()), "mask_box": box,
              "device": str(jax.devices()[0]), "repeats": args.repeats, "cpu_count": os.cpu_count(),
              "load_average_at_start": os.getloadavg(),
              "targets_ms": {"fast_path": TARGET_FAST_MS, "lbfgs_1e-4_gap": TARGET_LBFGS_MS},
              "calls": {"box": "refine_depth on concrete arrays, as the pipeline calls it: solved on the mask's "
                               "bounding box (sides rounded up to 32)",
                        "frame": "refine_depth inside jax.jit (traced mask): solved on the full frame"}}

    def run(config, call):
        if call == "box":
            return lambda: R.refine_depth(prior, normals, conf, mask, K, config)
        # Arrays are arguments (not closed-over constants, which XLA would constant-fold).
        g = jax.jit(lambda p, n, c, m, k: R.refine_depth(p, n, c, m, k, config))
        return lambda: g(prior, normals, conf, mask, K)

    ref = run(R.RefineConfig(solver=R.SolverConfig(method="cg", tol=1e-7, max_steps=20000, preconditioner="jacobi")),
              "frame")()
    e_star = float(ref.info.energy)
    d_ref = (np.asarray(ref.log_depth) - zeta_pd) * mask

    def compare(res):
        d = (np.asarray(res.log_depth) - zeta_pd) * mask
        return {"energy_gap": (float(res.info.energy) - e_star) / e_star,
                "rel_diff_to_cg_tight": float(np.linalg.norm(d - d_ref) / np.linalg.norm(d_ref)),
                "steps": int(res.info.num_steps), "relative_residual": float(res.info.relative_residual),
                "successful": bool(res.info.successful)}

    rows = []
    cases = [("cg", "multigrid", tol, call) for tol in (1e-4, 1e-5) for call in ("box", "frame")]
    cases += [("lbfgs", "multigrid", tol, call) for tol in (3e-3, 1e-3, 3e-4, 1e-4, 1e-5) for call in ("box", "frame")]
    cases += [("cg", "jacobi", 1e-5, "frame"), ("lbfgs", "jacobi", 1e-3, "frame")]  # the previous solvers
    for method, pre, tol, call in cases:
        f = run(R.RefineConfig(solver=R.SolverConfig(method=method, tol=tol, preconditioner=pre)), call)
        med, best, cpu = _time(f, args.repeats)
        row = {"method": method, "preconditioner": pre, "tol": tol, "call": call, "median_ms": 1e3 * med,
               "min_ms": 1e3 * best, "cpu_ms": 1e3 * cpu, **compare(f())}
        rows.append(row)
        print(f"{method:5s} {pre:9s} tol={tol:<6g} {call:5s}: {row['median_ms']:6.1f} ms (min {row['min_ms']:.1f}, "
              f"cpu {row['cpu_ms']:.1f}), steps {row['steps']:3d}, gap {row['energy_gap']:.1e}, "
              f"rel diff {row['rel_diff_to_cg_tight']:.1e}", flush=True)
    report["refine"] = rows
    default_tol = R.SolverConfig().tol
    report["load_average_after_refine"] = os.getloadavg()
    summary = {}
    for call in ("box", "frame"):
        fast = [r for r in rows if r["method"] == "cg" and r["preconditioner"] == "multigrid"
                and r["tol"] == default_tol and r["call"] == call][0]
        lb = [r for r in rows if r["method"] == "lbfgs" and r["preconditioner"] == "multigrid" and r["call"] == call
              and r["energy_gap"] <= 1e-4]
        best = min(lb, key=lambda r: r["median_ms"]) if lb else None
        summary[call] = {"fast_path_ms": fast["median_ms"], "fast_path_min_ms": fast["min_ms"],
                         "lbfgs_to_1e-4_gap_ms": best["median_ms"] if best else None,
                         "lbfgs_to_1e-4_gap_min_ms": best["min_ms"] if best else None,
                         "lbfgs_tol": best["tol"] if best else None}
        print(f"[{call}] fast path (CG + multigrid, tol {default_tol:g}): {fast['median_ms']:.1f} ms "
              f"(min {fast['min_ms']:.1f}; target <= {TARGET_FAST_MS:g}); L-BFGS to 1e-4 relative energy gap: "
              + (f"{best['median_ms']:.1f} ms (min {best['min_ms']:.1f}, tol {best['tol']:g}; "
                 f"target <= {TARGET_LBFGS_MS:g})" if best else "not reached"))
    report["summary"] = summary
    report["fast_path_ms"] = summary["box"]["fast_path_ms"]
    report["lbfgs_to_1e-4_gap_ms"] = summary["box"]["lbfgs_to_1e-4_gap_ms"]
    print(f"load average {os.getloadavg()} on {os.cpu_count()} CPUs (timings scale with it)")

    try:
        model, params = D.load_depth_model()
        image = D.median_image(view.images)
        med, best, _ = _time(lambda: model.predict(params, image, mask), args.repeats)  # jitted inside
        report["depth_net_ms"] = {"median_ms": 1e3 * med, "min_ms": 1e3 * best}
        print(f"depth net inference: {1e3 * med:.1f} ms (min {1e3 * best:.1f})")
    except FileNotFoundError as e:
        report["depth_net_ms"] = None
        print(f"depth net: skipped ({e})")

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
