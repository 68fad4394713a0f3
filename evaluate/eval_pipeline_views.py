"""Per-view diagnosis of the incremental pipeline on the default sculpture (issue 8).

For each stop prints the refined depth's error against the ground truth — median |error|, the
same after the best global scale (the shape error), that scale — and the pose error, plus the
stage timings; at the end the fused mesh's F-score. ``--poses ground_truth`` is the oracle
ablation (true poses for the model render and the fusion) that separates per-view depth quality
from tracking.

Usage (today's figures in the session-2 note of issue 8):
    python evaluate/eval_pipeline_views.py --views 12 --poses estimate --lights ground_truth
    python evaluate/eval_pipeline_views.py --views 12 --poses ground_truth --prior-scale 1.0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from jmvps import sim
from jmvps.pipeline import PipelineConfig, Session, load_models
from jmvps.pipeline._report import evaluate_mesh


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--poses", choices=["estimate", "ground_truth"], default="estimate")
    ap.add_argument("--lights", choices=["lcnet", "lcnet_single", "ground_truth"], default="ground_truth")
    ap.add_argument("--prior-scale", type=float, default=None, help="RefineConfig.prior_scale (default: the pipeline's)")
    ap.add_argument("--object", default="sculpture")
    ap.add_argument("--material", default="matte")
    args = ap.parse_args()

    cfg_sim = sim.SimConfig(num_stops=args.views, material=args.material)
    mesh = sim.make_object(args.object, seed=0, radius=cfg_sim.object_radius)
    cap, gt = sim.simulate_capture(mesh, cfg_sim, seed=0)
    cfg = PipelineConfig(poses=args.poses, lights=args.lights, drift="none" if args.poses == "ground_truth" else "incremental")
    if args.prior_scale is not None:
        cfg = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, prior_scale=args.prior_scale))
    session = Session(cap.K, cap.image_size, cfg, load_models(cfg), led_positions=cap.led_positions)
    for view, g in zip(cap.views, gt.views):
        t0 = time.perf_counter()
        r = session.process(view, g)
        m = g.mask & (r.depth > 0)
        err = np.abs(r.depth - g.depth)[m]
        scale = float(np.median(g.depth[m] / r.depth[m]))
        err_s = np.abs(scale * r.depth - g.depth)[m]
        dT = np.linalg.inv(g.T_world_cam) @ r.T_world_cam
        ang = np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1)))
        print(f"{r.index:2d} code {r.code} ARD {np.mean(err / g.depth[m]):.4f} med|e| {np.median(err) * 1e3:.2f} mm "
              f"scale {scale:.4f} med|e|@scale {np.median(err_s) * 1e3:.2f} mm pose {ang:.2f} deg "
              f"{np.linalg.norm(dT[:3, 3]) * 1e3:.2f} mm  {time.perf_counter() - t0:.1f} s "
              + " ".join(f"{k}={v:.2f}" for k, v in r.timings.items()), flush=True)
    res = evaluate_mesh(session.finish(), gt.mesh, gt_views=gt.views, K=cap.K)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
