"""Normal accuracy and confidence of every estimator on held-out simulated views of the shared
meshes (the materials are the simulator's presets, which training held out).

    python evaluate/eval_normals.py                          # 8 LEDs, all estimators
    python evaluate/eval_normals.py --led-counts 3 4 5 6 7 8 --methods least_squares sparse
                                                             # LED-count ablation (paper Table 6)

Prints per light source (ground-truth distant / ground-truth near-field LEDs with the true depth
/ the same LEDs with a fronto-parallel plane at the stand-off as depth, what the rig knows
before any depth estimate / LCNet-predicted distant lights when ``jmvps.lights`` ships weights),
per estimator and per
material family the mean angular error and Spearman(1 - Lambda, error), and writes them as JSON
(``--out``). CNN-PS is evaluated on a random subset of each view's pixels (``--cnnps-pixels``)
because it costs ~10^4 times the sparse net per pixel on this CPU. Every estimator runs as
``estimate_normals`` does by default, i.e. with its bilateral smoothing of the estimates
(``jmvps.normals.smooth_normals``; on CNN-PS's sparse pixel subset it has few neighbours);
``--no-smoothing`` gives the raw per-pixel estimates.
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import time

import jax
import numpy as np

from jmvps.metrics import confidence_error_spearman, normal_angular_error
from jmvps.normals import DistantLights, NearLights, estimate_normals, load_pretrained
from jmvps.sim import SimConfig, load_mesh, select_leds, simulate_views

MESH_DIR = pathlib.Path("/work/shared/data/meshes")
MESHES = ("stanford-bunny", "spot", "teapot", "suzanne", "beetle")
FAMILY = {"lambertian": "diffuse", "matte": "diffuse", "striped": "diffuse", "glossy": "glossy", "shiny": "glossy", "metallic": "metallic"}


def _predicted_lights():
    """LCNet (``jmvps.lights``) as a function ``images, mask -> DistantLights``, or None."""
    try:
        import jmvps.lights as jl

        params, config = jl.load_pretrained()
    except Exception as exc:  # not shipped yet: report, do not fail
        print(f"predicted lights unavailable: {type(exc).__name__}: {exc}")
        return None

    def predict(images, mask):
        est = jl.apply(params, images, mask, config)
        return DistantLights(np.asarray(est.directions), np.asarray(est.intensities))

    return predict


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", nargs="+", default=list(MESHES))
    ap.add_argument("--materials", nargs="+", default=["matte", "lambertian", "glossy", "shiny", "metallic"])
    ap.add_argument("--views", type=int, default=2, help="views per mesh and material (spread over 360 degrees)")
    ap.add_argument(
        "--methods", nargs="+", default=["least_squares", "sparse", "sparse_net", "cnnps"], help="sparse_net = the sparse net without the least-squares gate"
    )
    ap.add_argument("--lights", nargs="+", default=["gt_distant", "gt_near", "near_plane", "predicted"])
    ap.add_argument("--led-counts", nargs="+", type=int, default=[8])
    ap.add_argument("--num-samples", type=int, default=10)
    ap.add_argument("--rotations", type=int, default=None,
                    help="test-time rotations of the networks (default: each network's own, the sparse net's 2)")
    ap.add_argument("--cnnps-pixels", type=int, default=500)
    ap.add_argument("--cnnps-lights", nargs="+", default=["gt_near"], help="light kinds CNN-PS is run with")
    ap.add_argument("--sparse-weights", default=None, help="directory with sparsenet.{msgpack,json} (default: the shipped weights)")
    ap.add_argument("--no-smoothing", action="store_true",
                    help="raw per-pixel estimates (estimate_normals(smoothing=None)) instead of the default bilateral smoothing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="evaluate/results/normals.json")
    args = ap.parse_args(argv)

    sparse_net = load_pretrained("sparsenet", args.sparse_weights) if args.sparse_weights else None
    predict = _predicted_lights() if "predicted" in args.lights else None
    light_kinds = [k for k in args.lights if k != "predicted" or predict is not None]
    rng = np.random.default_rng(args.seed)
    key = jax.random.PRNGKey(args.seed)
    acc = collections.defaultdict(lambda: {"err": [], "conf": [], "seconds": 0.0, "views": 0})
    for count in args.led_counts:
        led_ids = select_leds(count)
        for mesh_name in args.meshes:
            mesh = load_mesh(MESH_DIR / f"{mesh_name}.obj")
            for material in args.materials:
                config = SimConfig(num_stops=args.views, step_deg=360.0 / args.views, material=material, led_ids=led_ids)
                K = config.K
                for view, gt in simulate_views(mesh, config, seed=args.seed):
                    mask = np.asarray(gt.mask & view.mask)
                    lights = {
                        "gt_distant": lambda: DistantLights(gt.light_directions, gt.light_intensities),
                        "gt_near": lambda: NearLights(
                            config.ring.positions(led_ids), config.ring.led_intensities(led_ids), config.ring.mu, gt.depth, K
                        ),
                        "near_plane": lambda: NearLights(
                            config.ring.positions(led_ids),
                            config.ring.led_intensities(led_ids),
                            config.ring.mu,
                            np.full(mask.shape, np.linalg.norm(gt.T_world_cam[:3, 3]), np.float32),
                            K,
                        ),
                        "predicted": lambda: predict(view.images, mask),
                    }
                    sub = np.zeros_like(mask)
                    idx = np.flatnonzero(mask)
                    sub.flat[rng.choice(idx, min(args.cnnps_pixels, idx.size), replace=False)] = True
                    for kind in light_kinds:
                        lt = lights[kind]()
                        for method in args.methods:
                            if method == "cnnps" and kind not in args.cnnps_lights:
                                continue
                            m = sub if method == "cnnps" else mask
                            key, k = jax.random.split(key)
                            t0 = time.perf_counter()
                            extra = {"method": "sparse", "ls_gate": None} if method == "sparse_net" else {"method": method}
                            if extra["method"] == "sparse" and sparse_net is not None:
                                extra["net"] = sparse_net
                            if args.no_smoothing:
                                extra["smoothing"] = None
                            if args.rotations is not None and extra["method"] != "least_squares":
                                extra["rotations"] = args.rotations
                            n, conf = estimate_normals(view.images, lt, m, key=k, K=K, num_samples=args.num_samples, **extra)
                            dt = time.perf_counter() - t0
                            err = normal_angular_error(np.asarray(n)[m], gt.normals[m])
                            for group in sorted({"all", FAMILY[material], material}):
                                a = acc[(count, kind, method, group)]
                                a["err"].append(err)
                                a["conf"].append(np.asarray(conf)[m])
                                a["seconds"] += dt
                                a["views"] += 1
                print(f"leds={count} {mesh_name} {material}: done", flush=True)

    results = []
    for (count, kind, method, group), a in sorted(acc.items()):
        err, conf = np.concatenate(a["err"]), np.concatenate(a["conf"])
        results.append(
            {
                "leds": count,
                "lights": kind,
                "method": method,
                "group": group,
                "pixels": int(err.size),
                "mean_angular_error_deg": round(float(np.nanmean(err)), 3),
                "median_angular_error_deg": round(float(np.nanmedian(err)), 3),
                "spearman_1_minus_conf_vs_error": round(confidence_error_spearman(conf, err), 3),
                "mean_confidence": round(float(conf.mean()), 3),
                "seconds_per_view": round(a["seconds"] / a["views"], 3),
            }
        )
    print(f"{'leds':>4} {'lights':<11} {'method':<14} {'group':<10} {'MAE':>7} {'median':>7} {'spearman':>8} {'s/view':>7} {'pixels':>8}")
    for r in results:
        print(
            f"{r['leds']:>4} {r['lights']:<11} {r['method']:<14} {r['group']:<10} {r['mean_angular_error_deg']:7.2f} "
            f"{r['median_angular_error_deg']:7.2f} {r['spearman_1_minus_conf_vs_error']:8.3f} {r['seconds_per_view']:7.3f} {r['pixels']:8d}"
        )
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "results": results}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
