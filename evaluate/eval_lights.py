"""Light calibration on held-out simulated captures of the shared meshes (issue 3).

For every mesh in ``--meshes`` (default ``/work/shared/data/meshes/*.obj``, never used for
training; ``kind:seed`` names a procedural validation object instead, e.g. ``blob:3000000``,
``union:3000002``: ``make_object`` / ``jmvps.sim._shapes_extra`` kinds, seeds outside the
training and validation ranges of ``train/train_lcnet.py``) and every material in ``--materials``, simulate the default rig capture (8 LEDs, 36
stops, ``jmvps.sim.simulate_capture``), run the shipped LCNet per view, pool over the stops and
estimate the LED positions from the pooled directions and the ground-truth depth. Prints the
figures and writes them to ``--out`` (JSON).

    python evaluate/eval_lights.py --out evaluate/results/lights.json

``*_ring`` figures: the same directions projected onto the LED-ring model
(:func:`jmvps.lights.fit_ring`: 8 LEDs equally spaced on a circle around the lens; per view, and
the pool's directions after pooling), and the LED positions estimated from the ring-fitted pool.

``polar_bias_deg_pooled`` is the signed error of the pooled directions' angle from the camera
axis (mean over LEDs; > 0: farther off-axis than the truth), the part of the error that pooling
over stops keeps.

Targets (issue 3): per-view mean direction error <= 5 deg, pooled over 36 stops <= 3 deg,
relative intensity error <= 0.07 (after a global scale).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import time

import numpy as np

from jmvps import lights, sim
from jmvps.metrics import light_direction_error, light_intensity_error


def evaluate_capture(params, config, capture, gt):
    per_view_dir, per_view_int, running_dir, running_int = [], [], [], []
    per_view_ring, running_ring, ring_rms = [], [], []
    state = lights.init_pool(capture.num_lights)
    dirs_views, centres = [], []
    t_net = 0.0
    for view, vgt in zip(capture.views, gt.views):
        t0 = time.time()
        est = lights.apply(params, view.images, view.mask, config)
        d, i = np.asarray(est.directions), np.asarray(est.intensities)
        t_net += time.time() - t0
        state = lights.update_pool(state, d, i)
        per_view_dir.append(light_direction_error(d, vgt.light_directions).mean())
        per_view_int.append(float(light_intensity_error(i, vgt.light_intensities)))
        running_dir.append(light_direction_error(np.asarray(state.directions), vgt.light_directions).mean())
        running_int.append(float(light_intensity_error(np.asarray(state.intensities), vgt.light_intensities)))
        ring = lights.fit_ring(d)
        per_view_ring.append(light_direction_error(np.asarray(ring.directions), vgt.light_directions).mean())
        ring_rms.append(float(ring.rms_deg))
        running_ring.append(light_direction_error(np.asarray(lights.fit_ring(np.asarray(state.directions)).directions),
                                                  vgt.light_directions).mean())
        dirs_views.append(d)
        centres.append(lights.object_centre(vgt.depth, capture.K, vgt.normals))
    pooled_d, pooled_i = np.asarray(state.directions), np.asarray(state.intensities)
    pooled_ring = np.asarray(lights.fit_ring(pooled_d).directions)
    final_ring = [light_direction_error(pooled_ring, v.light_directions).mean() for v in gt.views]
    gt_mean = np.mean([v.light_directions for v in gt.views], axis=0)
    polar = lambda l: np.degrees(np.arccos(np.clip(-l[..., 2] / np.linalg.norm(l, axis=-1), -1.0, 1.0)))  # noqa: E731
    final_dir = [light_direction_error(pooled_d, v.light_directions).mean() for v in gt.views]
    final_int = [float(light_intensity_error(pooled_i, v.light_intensities)) for v in gt.views]
    centres = np.stack(centres)
    true_centres = np.stack([np.linalg.solve(v.T_world_cam, [0.0, 0.0, 0.0, 1.0])[:3] for v in gt.views])
    rig_pooled = lights.estimate_led_positions(pooled_d, centres, plane_z=0.0)
    rig_free = lights.estimate_led_positions(np.stack(dirs_views), centres, plane_z=None)
    rig_ring = lights.estimate_led_positions(pooled_ring, centres, plane_z=0.0)
    led_err = lambda rig: float(np.linalg.norm(rig.positions - gt.led_positions, axis=1).mean() * 1000)  # noqa: E731
    return {
        "dir_err_deg_per_view": float(np.mean(per_view_dir)),
        "dir_err_deg_per_view_max": float(np.max(per_view_dir)),
        "dir_err_deg_pooled_final": float(np.mean(final_dir)),
        "dir_err_deg_pooled_running": float(np.mean(running_dir)),
        "dir_err_deg_per_view_ring": float(np.mean(per_view_ring)),
        "dir_err_deg_pooled_final_ring": float(np.mean(final_ring)),
        "dir_err_deg_pooled_running_ring": float(np.mean(running_ring)),
        "ring_fit_rms_deg_per_view": float(np.mean(ring_rms)),
        "int_err_per_view": float(np.mean(per_view_int)),
        "int_err_pooled_final": float(np.mean(final_int)),
        "polar_bias_deg_pooled": float(np.mean(polar(pooled_d) - polar(gt_mean))),
        "centre_err_mm": float(np.linalg.norm(centres - true_centres, axis=1).mean() * 1000),
        "led_pos_err_mm_plane_prior": led_err(rig_pooled),
        "led_pos_err_mm_plane_prior_ring": led_err(rig_ring),
        "led_pos_err_mm_free_3d": led_err(rig_free),
        "led_pos_condition_free_3d": float(np.median(rig_free.condition)),
        "lcnet_s_per_view": t_net / len(capture.views),
    }


def load_eval_mesh(spec):
    """A mesh file, or ``kind:seed`` for a procedural validation object (see the module docstring)."""
    if spec.endswith(".obj") or os.path.isfile(spec):
        return sim.load_mesh(spec)
    kind, _, seed = spec.partition(":")
    if not seed.isdigit():
        raise SystemExit(f"--meshes: {spec!r} is neither a mesh file nor kind:seed")
    from jmvps.sim._shapes_extra import EXTRA_OBJECTS, make_extra_object

    if kind in sim.OBJECTS:
        return sim.make_object(kind, int(seed))
    if kind in EXTRA_OBJECTS:
        return make_extra_object(kind, int(seed))
    raise SystemExit(f"--meshes: unknown kind {kind!r}; choose one of {sim.OBJECTS + EXTRA_OBJECTS}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--meshes", nargs="*", default=sorted(glob.glob("/work/shared/data/meshes/*.obj")))
    p.add_argument("--materials", nargs="*", default=["matte", "glossy"])
    p.add_argument("--trajectory", default="smooth")
    p.add_argument("--num-stops", type=int, default=36)
    p.add_argument(
        "--variants",
        nargs="*",
        default=["expectation", "argmax", "expectation+sym"],
        help="decode ('expectation' | 'argmax'), '+sym' = test-time symmetry averaging",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", default=None, help="LCNet weights (default: the shipped jmvps/weights/lcnet.msgpack)")
    p.add_argument("--out", default="evaluate/results/lights.json")
    args = p.parse_args()
    if not args.meshes:
        raise SystemExit("no meshes found; pass --meshes")
    if args.weights is None:
        params, config = lights.load_pretrained()
    else:
        params, config = lights.load_weights(args.weights)
    rows = []
    for path in args.meshes:
        mesh = load_eval_mesh(path)
        for material in args.materials:
            cfg = sim.SimConfig(material=material, trajectory=args.trajectory, num_stops=args.num_stops)
            capture, gt = sim.simulate_capture(mesh, cfg, seed=args.seed)
            for decode in args.variants:
                c = lights.LCNetConfig(**{**config.__dict__, "decode": decode.split("+")[0], "symmetrize": decode.endswith("+sym")})
                r = evaluate_capture(params, c, capture, gt)
                r.update(mesh=os.path.basename(path), material=material, decode=decode)
                rows.append(r)
                print(
                    f"{r['mesh']:>20s} {material:>8s} {decode:>15s}: dir {r['dir_err_deg_per_view']:.2f} deg/view, "
                    f"pooled {r['dir_err_deg_pooled_final']:.2f} deg, int {r['int_err_per_view']:.3f}/view "
                    f"{r['int_err_pooled_final']:.3f} pooled, ring fit {r['dir_err_deg_per_view_ring']:.2f} deg/view "
                    f"{r['dir_err_deg_pooled_final_ring']:.2f} pooled, polar bias {r['polar_bias_deg_pooled']:+.2f} deg, LED pos {r['led_pos_err_mm_plane_prior']:.1f} mm (plane) "
                    f"{r['led_pos_err_mm_free_3d']:.1f} mm (free)",
                    flush=True,
                )
    summary = {}
    for decode in args.variants:
        sel = [r for r in rows if r["decode"] == decode]
        keys = [k for k, v in sel[0].items() if isinstance(v, float)]
        summary[decode] = {k: float(np.mean([r[k] for r in sel])) for k in keys}
    targets = {"dir_err_deg_per_view": 5.0, "dir_err_deg_pooled_final": 3.0, "int_err_per_view": 0.07,
               "dir_err_deg_per_view_ring": 5.0, "dir_err_deg_pooled_final_ring": 3.0}
    for decode, s in summary.items():
        met = {k: s[k] <= v for k, v in targets.items()}
        s["targets_met"] = met
        print(f"mean over captures ({decode}): " + ", ".join(f"{k}={s[k]:.3f} (target <= {targets[k]}, {'met' if met[k] else 'MISSED'})" for k in targets))
    out = {
        "weights": str(args.weights or lights.WEIGHTS_PATH),
        "config": {k: (v if not hasattr(v, "__dict__") else v.__dict__) for k, v in config.__dict__.items()},
        "sim": {"trajectory": args.trajectory, "num_stops": args.num_stops, "materials": args.materials, "seed": args.seed},
        "targets": targets,
        "summary": summary,
        "captures": rows,
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
