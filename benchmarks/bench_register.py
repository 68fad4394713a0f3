"""Registration (frame-to-model tracking) time per view on this CPU (issue 7 target: <= 50 ms).

Times the jitted :func:`jmvps.register.track` (default ``IcpConfig``: point-to-plane,
strides 4/2/1, 10/6/4 iterations, <= 4096 points per level; and the pipeline's
``IcpConfig(estimate_scale=True)``, sim(3)) on 250x250 simulated views of a procedural object
registered frame to previous frame with an odometry-noised initial guess, plus the robust
Procrustes (GNC-TLS with pruning) on 500 correspondences with 80% outliers, and the robust
Procrustes accuracy over outlier rates 0-95% (with and without the pruning).

Compilation is excluded (one warm-up call). For each tracking config it reports, over the views,
the median and the minimum of the per-view minima over ``--repeats`` calls, the median and the
minimum of one single pass over all views (wall clock), and the median and minimum process CPU
time per call (less sensitive to other processes on a shared machine than the wall clock), with
the load average before and after.

Usage:
    nice -n 10 python benchmarks/bench_register.py [--views 12] [--repeats 5] [--no-sweep]

Prints the figures and writes ``benchmarks/results/bench_register.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import jax
import numpy as np

from jmvps import sim
from jmvps.register import GncConfig, IcpConfig, make_reference, robust_procrustes, track

OUT = pathlib.Path(__file__).parent / "results" / "bench_register.json"


def sim_rotation(rng):
    """A uniformly random rotation (scipy) for the accuracy sweep."""
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=rng).as_matrix()


def _time(fn, repeats, cpu=None):
    """Wall-clock seconds of ``repeats`` calls; appends the process CPU seconds to ``cpu``."""
    times = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.process_time() - c0)
    return times


def _time_track(cases, K, icp_cfg, repeats):
    """Compile time, then per-view minima, a single pass and CPU times of ``track`` (ms)."""
    t0 = time.perf_counter()
    jax.block_until_ready(track(cases[0][0], K, cases[0][1], cases[0][2], config=icp_cfg))
    compile_s = time.perf_counter() - t0
    cpu = []
    per_view = [min(_time(lambda: track(d, K, ref, init, config=icp_cfg), repeats, cpu)) for d, ref, init in cases]
    single = [t for d, ref, init in cases for t in _time(lambda: track(d, K, ref, init, config=icp_cfg), 1)]
    ms = lambda x: 1e3 * float(x)
    return {
        "compile_s": compile_s,
        "ms_per_view_min_of_repeats": [ms(t) for t in per_view],
        "ms_median_of_view_minima": ms(np.median(per_view)),
        "ms_min_of_view_minima": ms(np.min(per_view)),
        "ms_median_single_pass": ms(np.median(single)),
        "ms_min_single_pass": ms(np.min(single)),
        "cpu_ms_median": ms(np.median(cpu)),
        "cpu_ms_min": ms(np.min(cpu)),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--trials", type=int, default=20, help="trials per outlier rate of the accuracy sweep")
    ap.add_argument("--no-sweep", action="store_true", help="skip the robust Procrustes accuracy sweep")
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    args = ap.parse_args()

    cfg = sim.SimConfig()
    mesh = sim.make_object("sculpture")
    gt = sim.trajectory("smooth", args.views + 1)
    nominal = sim.odometry(gt, 2.0, 0.005, np.random.default_rng(0))
    depths = [
        sim.render_view(mesh, cfg.K, cfg.image_size, T, light_directions=np.array([[0.0, 0.0, -1.0]]), shadows=False).depth
        for T in gt
    ]
    K = cfg.K.astype(np.float32)
    icp_cfg = IcpConfig()
    cases = []
    for t in range(1, len(gt)):
        ref = make_reference(depths[t - 1], K, gt[t - 1].astype(np.float32))
        init = (gt[t - 1] @ np.linalg.inv(nominal[t - 1]) @ nominal[t]).astype(np.float32)
        cases.append((depths[t].astype(np.float32), ref, init))
    load_before = os.getloadavg()
    timing = {
        "rigid": _time_track(cases, K, icp_cfg, args.repeats),
        "sim3": _time_track(cases, K, IcpConfig(estimate_scale=True), args.repeats),
    }
    load_after = os.getloadavg()

    rng = np.random.default_rng(1)
    x = rng.uniform(-0.04, 0.04, (500, 3)).astype(np.float32)
    y = x + np.float32(0.01)
    y[:400] = rng.uniform(-0.04, 0.04, (400, 3))
    solve = jax.jit(robust_procrustes, static_argnames="config")
    gnc = GncConfig(noise_bound=6e-4)
    jax.block_until_ready(solve(x, y, config=gnc))
    gnc_times = _time(lambda: solve(x, y, config=gnc), args.repeats * 4)

    # Accuracy sweep of the robust Procrustes (issue 7 target: <= 0.1 deg, <= 0.1 mm at <= 80%
    # outliers on 500 correspondences, object radius 4 cm, inlier noise 0.1 mm per axis).
    sweep = {}
    for prune in (() if args.no_sweep else (False, True)):
        cfg_s = GncConfig(noise_bound=6e-4, prune=prune)
        for frac in (0.0, 0.5, 0.7, 0.8, 0.9, 0.95):
            rots, trans, fails = [], [], 0
            for trial in range(args.trials):
                r = np.random.default_rng(1000 + trial)
                d = r.normal(size=(500, 3))
                xs = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.04 * r.uniform(0, 1, (500, 1)) ** (1 / 3)
                R_true = sim_rotation(r)
                t_true = r.uniform(-0.05, 0.05, 3)
                ys = xs @ R_true.T + t_true + r.normal(size=(500, 3)) * 1e-4
                k = int(frac * 500)
                ys[:k] = r.uniform(-0.04, 0.04, (k, 3)) + t_true
                res = solve(xs.astype(np.float32), ys.astype(np.float32), config=cfg_s)
                T = np.asarray(res.T_dst_src, np.float64)
                c = np.clip((np.trace(R_true.T @ T[:3, :3]) - 1) / 2, -1, 1)
                rots.append(np.degrees(np.arccos(c)))
                trans.append(1e3 * np.linalg.norm(T[:3, 3] - t_true))
                fails += int(res.code) != 0
            sweep[f"prune={prune},outliers={frac}"] = {
                "max_rotation_deg": float(np.max(rots)), "max_translation_mm": float(np.max(trans)),
                "median_rotation_deg": float(np.median(rots)), "median_translation_mm": float(np.median(trans)),
                "failure_codes": fails, "trials": args.trials,
            }
            print(f"robust Procrustes prune={prune!s:5s} outliers {frac:4.0%}: max rot {np.max(rots):8.4f} deg, "
                  f"max trans {np.max(trans):8.4f} mm, median {np.median(rots):.4f} deg / {np.median(trans):.4f} mm, "
                  f"{fails}/{args.trials} flagged")

    result = {
        "device": str(jax.devices()[0]),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "load_average_track_before_after": [load_before, load_after],
        "image_size": list(cfg.image_size),
        "icp_config": {k: v for k, v in icp_cfg.__dict__.items()},
        "track_compile_s": timing["rigid"]["compile_s"],
        "track_ms_per_view_min_of_repeats": timing["rigid"]["ms_per_view_min_of_repeats"],
        "track_ms_median_of_view_minima": timing["rigid"]["ms_median_of_view_minima"],
        "track_ms_median_single_pass": timing["rigid"]["ms_median_single_pass"],
        "track_timing": timing,
        "robust_procrustes_500pts_80pct_outliers_ms_median": 1e3 * float(np.median(gnc_times)),
        "robust_procrustes_ms_min": 1e3 * float(np.min(gnc_times)),
        "target_ms": 50.0,
        "robust_procrustes_accuracy_sweep": sweep,
    }
    for name, tm in timing.items():
        print(f"track {name} (250x250, point-to-plane, 3 levels): per-view minima median {tm['ms_median_of_view_minima']:.1f} / "
              f"min {tm['ms_min_of_view_minima']:.1f} ms, single pass median {tm['ms_median_single_pass']:.1f} / "
              f"min {tm['ms_min_single_pass']:.1f} ms, CPU per call median {tm['cpu_ms_median']:.1f} / min {tm['cpu_ms_min']:.1f} ms "
              f"(target 50 ms; compile {tm['compile_s']:.1f} s)")
    print(f"load average {load_before[0]:.1f} before / {load_after[0]:.1f} after the tracking timings, {os.cpu_count()} cores")
    print(f"robust Procrustes (500 corr., 80% outliers, GNC-TLS + pruning): median {result['robust_procrustes_500pts_80pct_outliers_ms_median']:.1f} ms, "
          f"min {result['robust_procrustes_ms_min']:.1f} ms")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
