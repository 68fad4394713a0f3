"""ARD of the depth-refinement methods (paper Fig. 6a ablation) on held-out simulated views of the
shared meshes, default rig.

Inputs per view (simulated by jmvps.sim, SimConfig defaults: 250x250, f = 240 px, 10 cm):
  * normals + confidence (``--normals``):
      - ``network`` (default): the pipeline's default estimator (``PipelineConfig().normals_method``,
        the shipped sparse network with MC dropout, ``PipelineConfig().num_samples`` samples, and
        its least-squares gate) through :func:`jmvps.normals.estimate_normals`, lit by the rig's
        calibrated near-field LEDs (true positions / intensities / fall-off, ``SimConfig.ring``);
        the per-pixel light vectors need a depth, ``--light-depth``: ``prior`` (default: the
        aligned depth prior, what the pipeline's first pass uses), ``refined`` (a second pass with
        the depth of that first pass refined by the pipeline's Eq. 3, ``DEFAULT_REFINE``: the
        pipeline's normals <-> refinement alternation, ``light_iterations = 2``) or ``gt`` (the
        true depth: oracle lights);
      - ``perturbed``: ground-truth normals perturbed by jmvps.refine.perturb_normals (smooth
        1-15 degree noise, 3% outliers, 1 degree bias) with a confidence that tracks the noise
        (the stand-in of session 1);
  * depth prior: the shipped depth network on the median image (jmvps.depth.load_depth_model) if
    its weights exist and --prior net (default auto), else jmvps.depth.degrade_depth_prior
    (blurred, warped, affine-distorted ground truth);
  * metric alignment: jmvps.depth.align_depth_prior against a reference depth; here the ground
    truth stands in for the TSDF render at the predicted pose (the alignment of later views).

Methods: aligned prior; Eq. 2 (log-depth, unit weights); Eq. 3 (refine_depth, confidence) with the
paper's prior weight (``prior_scale`` 1) and with the pipeline's (``DEFAULT_REFINE.prior_scale``,
0.03); Eq. 3 with a constant confidence (the view's mean confidence) at both prior scales; Nehab et
al. 2005; plain integration. Per object: the mean ARD over its views, the mean angular error of the
normals and the Spearman correlation of ``1 - Lambda`` with that error (how informative the
confidence is).

Usage:
    python evaluate/eval_refine.py [--views 4] [--normals network|perturbed] [--light-depth prior|refined|gt]
        [--prior auto|net|synthetic] [--out evaluate/results/refine_ard.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from jmvps import depth as D
from jmvps import normals as N
from jmvps import refine as R
from jmvps import sim
from jmvps.metrics import average_relative_depth_error, confidence_error_spearman, normal_angular_error
from jmvps.pipeline import PipelineConfig

MESHES = ["stanford-bunny", "spot", "teapot", "suzanne", "beetle"]


def _methods(pipeline_scale):
    tag = f"{pipeline_scale:g}"
    return ["aligned_prior", "eq2", "eq3", f"eq3_ps{tag}", "eq3_constant", f"eq3_constant_ps{tag}", "nehab2005",
            "integration"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh-dir", default="/work/shared/data/meshes")
    ap.add_argument("--meshes", nargs="+", default=MESHES)
    ap.add_argument("--views", type=int, default=4, help="views per mesh (stops 360/views degrees apart)")
    ap.add_argument("--normals", choices=["network", "perturbed"], default="network")
    ap.add_argument("--light-depth", choices=["prior", "refined", "gt"], default="prior",
                    help="network normals: the depth the near-field light vectors are computed from")
    ap.add_argument("--prior", choices=["auto", "net", "synthetic"], default="auto")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--solver", choices=["cg", "lbfgs"], default="cg")
    ap.add_argument("--out", default="evaluate/results/refine_ard.json")
    args = ap.parse_args(argv)

    prior_kind = args.prior
    model = params = None
    if prior_kind in ("auto", "net"):
        try:
            model, params = D.load_depth_model()
            prior_kind = "net"
        except FileNotFoundError:
            if args.prior == "net":
                raise
            prior_kind = "synthetic"
    pcfg = PipelineConfig()
    pipe_refine = pcfg.refine
    scale = pipe_refine.prior_scale
    methods = _methods(scale)
    solver = R.SolverConfig(method=args.solver)
    config = R.RefineConfig(solver=solver)  # the paper's Eq. 3 (prior_scale 1)
    config_pipe = R.RefineConfig(prior_scale=scale, solver=solver, confidence_floor=pipe_refine.confidence_floor,
                                 pair_confidence=pipe_refine.pair_confidence, min_cos=pipe_refine.min_cos,
                                 grazing_cos=pipe_refine.grazing_cos)
    nehab = R.NehabConfig(solver=solver)
    sim_cfg = sim.SimConfig(num_stops=args.views, step_deg=360.0 / args.views)
    K = sim_cfg.K
    net = None
    if args.normals == "network":
        if pcfg.normals_method not in ("sparse", "cnnps"):
            raise ValueError(f"--normals network needs a network estimator, the pipeline uses {pcfg.normals_method!r}")
        net = N.load_pretrained("sparsenet" if pcfg.normals_method == "sparse" else "cnnps")
        normals_desc = (f"network: jmvps.normals.estimate_normals(method={pcfg.normals_method!r}, "
                        f"num_samples={pcfg.num_samples}) (the pipeline's default estimator), near-field LEDs of the "
                        f"rig (true positions/intensities/mu), light vectors from the {args.light_depth} depth")
    else:
        normals_desc = "ground truth + jmvps.refine.perturb_normals (synthetic noise, correlated confidence)"

    def network_normals(view, mask, depth, k):
        lights = N.NearLights(sim_cfg.ring.positions(sim_cfg.led_ids), sim_cfg.ring.led_intensities(sim_cfg.led_ids),
                              sim_cfg.ring.mu, np.asarray(depth, np.float32), K)
        n, c = N.estimate_normals(view.images, lights, mask, key=k, method=pcfg.normals_method, K=K,
                                  num_samples=pcfg.num_samples, net=net)
        return np.asarray(n), np.asarray(c)

    key = jax.random.PRNGKey(args.seed)
    results, t0 = {}, time.time()
    for mesh_name in args.meshes:
        mesh = sim.load_mesh(Path(args.mesh_dir) / f"{mesh_name}.obj", radius=sim_cfg.object_radius)
        per_view = {m: [] for m in methods}
        nerr, spear, mconf = [], [], []
        for view, gt in sim.simulate_views(mesh, sim_cfg, seed=args.seed):
            mask, z = np.asarray(gt.mask & view.mask), gt.depth
            key, k_n, k_p = jax.random.split(key, 3)
            if prior_kind == "net":
                inv = model.predict(params, D.median_image(view.images), mask)
            else:
                inv = D.degrade_depth_prior(k_p, z, mask)
            prior = np.asarray(D.align_depth_prior(inv, z, mask).depth)
            if args.normals == "perturbed":
                normals, conf = R.perturb_normals(k_n, gt.normals, mask, depth=z)
                normals, conf = np.asarray(normals), np.asarray(conf)
            else:
                light_depth = {"prior": prior, "gt": z}.get(args.light_depth)
                if args.light_depth == "refined":
                    n1, c1 = network_normals(view, mask, prior, k_n)
                    light_depth = np.where(mask, np.asarray(R.refine_depth(prior, n1, c1, mask, K, config_pipe).depth),
                                           prior)
                normals, conf = network_normals(view, mask, light_depth, k_n)
            err = normal_angular_error(normals[mask], gt.normals[mask])
            nerr.append(float(np.nanmean(err)))
            spear.append(float(confidence_error_spearman(conf[mask], err)))
            mconf.append(float(conf[mask].mean()))
            out = {
                "aligned_prior": prior,
                "eq2": R.refine_depth_eq2(prior, normals, conf, mask, K, config).depth,
                "eq3": R.refine_depth(prior, normals, conf, mask, K, config).depth,
                methods[3]: R.refine_depth(prior, normals, conf, mask, K, config_pipe).depth,
                "eq3_constant": R.refine_depth_constant_confidence(prior, normals, conf, mask, K, config).depth,
                methods[5]: R.refine_depth_constant_confidence(prior, normals, conf, mask, K, config_pipe).depth,
                "nehab2005": R.refine_depth_nehab(prior, normals, mask, K, nehab).depth,
                "integration": R.integrate_normals(prior, normals, mask, K, config=config).depth,
            }
            for m in methods:
                per_view[m].append(float(average_relative_depth_error(out[m], z, mask)))
        results[mesh_name] = {m: float(np.mean(v)) for m, v in per_view.items()}
        results[mesh_name].update(normal_mean_angular_error_deg=float(np.mean(nerr)),
                                  spearman_1_minus_conf_vs_error=float(np.mean(spear)),
                                  mean_confidence=float(np.mean(mconf)), per_view=per_view)
        print(f"{mesh_name:15s} " + " ".join(f"{m}={results[mesh_name][m]:.5f}" for m in methods)
              + f" | normals {np.mean(nerr):.2f} deg, spearman {np.mean(spear):.2f}, conf {np.mean(mconf):.2f}",
              flush=True)
    mean = {m: float(np.mean([results[o][m] for o in args.meshes])) for m in methods}

    def wins(m):
        return {o: bool(results[o][m] < results[o]["aligned_prior"] and results[o][m] < results[o]["eq2"])
                for o in args.meshes}

    eq3_wins, pipe_wins = wins("eq3"), wins(methods[3])
    print(f"{'mean':15s} " + " ".join(f"{m}={mean[m]:.5f}" for m in methods))
    print("Eq. 3 (prior_scale 1) beats the aligned prior and Eq. 2 on every object:", all(eq3_wins.values()), eq3_wins)
    print(f"Eq. 3 (prior_scale {scale:g}) beats the aligned prior and Eq. 2 on every object:", all(pipe_wins.values()),
          pipe_wins)
    report = {
        "metric": "ARD (mean |z - z_gt| / z_gt over the mask), per object = mean over its views",
        "prior": prior_kind, "normals": normals_desc, "normals_kind": args.normals,
        "light_depth": args.light_depth if args.normals == "network" else None,
        "alignment_reference": "ground-truth depth (stand-in for the TSDF render at the predicted pose)",
        "methods": {"eq3": "refine_depth, RefineConfig() (prior_scale 1: the paper's Eq. 3)",
                    methods[3]: f"refine_depth, prior_scale {scale:g} (the pipeline's DEFAULT_REFINE)",
                    "eq3_constant": "refine_depth_constant_confidence (view's mean confidence), prior_scale 1",
                    methods[5]: f"refine_depth_constant_confidence, prior_scale {scale:g}"},
        "solver": args.solver, "views_per_mesh": args.views, "seed": args.seed,
        "sim_config": sim_cfg.to_dict(), "results": results, "mean": mean,
        "eq3_beats_prior_and_eq2": eq3_wins, f"eq3_ps{scale:g}_beats_prior_and_eq2": pipe_wins,
        "wall_s": time.time() - t0,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
