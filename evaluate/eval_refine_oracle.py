"""Which input of Eq. 3 limits a run's per-view depth: oracle swaps of normals, prior and cuts.

    jmvps reconstruct --out /tmp/demo && python evaluate/eval_refine_oracle.py /tmp/demo
    python evaluate/eval_refine_oracle.py /tmp/evt/stanford-bunny-ours+MVR --object stanford-bunny --views 0 5 30

For each chosen view of a finished run (its checkpoint's normals, confidence and depth prior) the
capture is re-simulated as ``eval_run_views.py`` does and the pipeline's refinement
(``jmvps.refine.refine_depth`` with ``PipelineConfig``'s ``DEFAULT_REFINE``) is re-run with every
combination of

- normals: the run's (with its confidence) or the true ones (confidence 1),
- prior: the run's network prior or the true depth,
- cuts: none (the pipeline), the true occluding edges (neighbours whose true depths differ by
  more than ``--jump`` in log depth, left out of the normal term; ``refine_depth(cuts=)``) or the
  edges the LED ring's cast shadows show (``jmvps.refine.shadow_edges`` on the view's images),
  or the *limb* edges of the run's normals (``limb_cuts``: neighbours of which one sees its
  surface within ``--limb-cos`` of grazing, i.e. ``n . -r/|r| < limb_cos``, while the two
  normals differ by more than ``--limb-angle`` degrees: the foreground side of an occluding
  contour, whose normal is perpendicular to the ray, next to a surface behind it).

Measured (session 14, the Stanford bunny's Table-1 run ``stanford-bunny-ours+MVR``, views 0 / 5 /
30, defaults 0.3 and 30 deg): the limb rule finds 210 / 153 / 313 pairs, of which 157 / 96 / 127
are true edges (of 537 / 386 / 852): precise enough on view 0, but a quarter of the true edges
at most. With the run's normals and the true depth as prior, RMS no cuts / limb / true: 7.38 /
5.16 / 0.89 mm, 3.69 / 3.77 / 0.48, 5.11 / 4.88 / 0.17; with the network prior the limb cuts change
nothing (11.64 -> 11.47, 3.76 -> 3.86, 8.69 -> 8.66 mm), and even the true cuts leave 13.4 / 1.0 /
8.6 mm: the regions' offsets come from the prior.

Printed per combination: the depth error after the view's median scale, RMS and median absolute
(mm, over the view's mask), and the RMS left after a plane fitted to the error. Written as JSON
with ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import sys

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import eval_tables as et  # noqa: E402  (the capture settings of the pipeline tables)

from jmvps import geometry, refine  # noqa: E402
from jmvps.pipeline._config import DEFAULT_REFINE  # noqa: E402


def depth_errors(depth, truth, mask, rays):
    """``dict`` of the error of ``depth`` after its median scale against ``truth`` over ``mask``."""
    m = mask & (depth > 0) & (truth > 0)
    s = float(np.median(truth[m] / depth[m]))
    e = (depth * s - truth)[m] * 1e3
    e = e - np.median(e)
    X = truth[..., None] * rays
    A = np.c_[np.ones(m.sum()), X[m][:, 0] * 1e3, X[m][:, 1] * 1e3]
    c, *_ = np.linalg.lstsq(A, e, rcond=None)
    return dict(scale=s, rms_mm=float(np.sqrt(np.mean(e**2))), median_abs_mm=float(np.median(np.abs(e))),
                rms_after_plane_mm=float(np.sqrt(np.mean((e - A @ c) ** 2))))


def true_cuts(truth, mask, jump):
    d = np.log(np.where(mask, np.maximum(truth, 1e-9), 1.0))
    ch = mask[:, 1:] & mask[:, :-1] & (np.abs(d[:, 1:] - d[:, :-1]) > jump)
    cv = mask[1:] & mask[:-1] & (np.abs(d[1:] - d[:-1]) > jump)
    return np.asarray(refine.pair_cuts(ch, cv)), int(ch.sum() + cv.sum())


def limb_cuts(normals, mask, rays, limb_cos, limb_angle_deg):
    """``(cuts, pairs)``: neighbour pairs (inside ``mask``) with a grazing pixel (the normal within
    ``limb_cos`` of perpendicular to the ray) whose two normals differ by more than the angle."""
    r = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    grazing = mask & (np.sum(-normals * r, -1) < limb_cos)
    cos_max = np.cos(np.radians(limb_angle_deg))
    ch = (mask[:, 1:] & mask[:, :-1] & (grazing[:, 1:] | grazing[:, :-1])
          & (np.sum(normals[:, 1:] * normals[:, :-1], -1) < cos_max))
    cv = mask[1:] & mask[:-1] & (grazing[1:] | grazing[:-1]) & (np.sum(normals[1:] * normals[:-1], -1) < cos_max)
    return np.asarray(refine.pair_cuts(ch, cv)), int(ch.sum() + cv.sum())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--object", default="sculpture")
    ap.add_argument("--views", type=int, nargs="+", default=[0, 5, 30])
    ap.add_argument("--num-views", type=int, default=36, help="views of the simulated capture (as the run)")
    ap.add_argument("--size", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0,
                    help="the run's --seed (as the CLI's, it also draws a procedural object's shape)")
    ap.add_argument("--meshes", default=et.MESH_DIR)
    ap.add_argument("--jump", type=float, default=0.02, help="log-depth step between neighbours that counts as an edge")
    ap.add_argument("--limb-cos", type=float, default=0.3, help="limb_cuts: grazing below this cosine to the ray")
    ap.add_argument("--limb-angle", type=float, default=30.0, help="limb_cuts: and normals this many degrees apart")
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    ck = args.run / "checkpoint" / "views"
    if not ck.is_dir():
        raise SystemExit(f"{ck}: no checkpoint views (pass a folder written by jmvps reconstruct)")
    ns = argparse.Namespace(meshes=args.meshes, views=args.num_views, size=args.size, seed=args.seed)
    sim_cfg, cap, gt = et._capture(args.object, ns, {}, object_seed=args.seed)  # (as the CLI's --seed)
    K = np.asarray(cap.K, np.float32)
    H, W = sim_cfg.image_size
    rays = np.asarray(geometry.pixel_rays(K, H, W), np.float64)
    rows = []
    for j in args.views:
        path = ck / f"{j:03d}.npz"
        if not path.is_file():
            raise SystemExit(f"{path}: no such view in the run")
        z = np.load(path)
        g = gt.views[j]
        prior = z["prior_depth"].astype(np.float32)
        mask = np.asarray(cap.views[j].mask) & (prior > 0)
        cuts, n_cuts = true_cuts(g.depth, mask, args.jump)
        sh, sv = refine.shadow_edges(jnp.asarray(cap.views[j].images, jnp.float32), jnp.asarray(mask),
                                     jnp.asarray(cap.led_positions, jnp.float32), jnp.asarray(K))
        shadow = np.asarray(refine.pair_cuts(sh, sv))
        limb, n_limb = limb_cuts(z["normals"].astype(np.float64), mask, rays, args.limb_cos, args.limb_angle)
        all_cuts = {"none": None, "true": cuts, "shadow": shadow, "limb": limb}
        row = dict(view=j, true_cut_pairs=n_cuts, stored=depth_errors(z["depth"].astype(np.float64), g.depth, g.mask, rays))
        row["shadow_cut_pairs"] = int(shadow.sum())
        row["limb_cut_pairs"] = n_limb
        both = np.asarray(cuts) & limb
        row["limb_cut_pairs_also_true"] = int(both.sum())
        print(f"view {j}: the run's refined depth: rms {row['stored']['rms_mm']:.2f} mm, median |e| "
              f"{row['stored']['median_abs_mm']:.2f} mm ({n_cuts} true edge pairs, {int(shadow.sum())} shadow-edge pairs, "
              f"{n_limb} limb pairs of which {row['limb_cut_pairs_also_true']} true)",
              flush=True)
        normals = {"run": (z["normals"], z["confidence"]), "true": (g.normals, np.ones(mask.shape))}
        priors = {"network": prior, "true": np.where(mask, g.depth, 1.0)}
        for (nk, (N, C)), (pk, P), ck_name in itertools.product(normals.items(), priors.items(), all_cuts):
            out = refine.refine_depth(jnp.asarray(np.where(mask, P, 1.0), jnp.float32), jnp.asarray(N, jnp.float32),
                                      jnp.asarray(C, jnp.float32), jnp.asarray(mask), jnp.asarray(K), config=DEFAULT_REFINE,
                                      cuts=all_cuts[ck_name])
            D = np.where(mask, np.asarray(out.depth, np.float64), 0.0)
            e = depth_errors(D, g.depth, g.mask, rays)
            row[f"normals={nk},prior={pk},cuts={ck_name}"] = e
            print(f"   normals {nk:>4}, prior {pk:>7}, cuts {ck_name:>6}: rms {e['rms_mm']:6.2f} mm, median |e| "
                  f"{e['median_abs_mm']:.2f} mm, after a plane {e['rms_after_plane_mm']:.2f} mm", flush=True)
        rows.append(row)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(dict(args={k: str(v) for k, v in vars(args).items()}, rows=rows), indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
