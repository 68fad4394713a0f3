"""Chooses the default of ``jmvps.normals.smooth_normals`` on *procedural* validation views --
never on the shared meshes, which stay the held-out test (``evaluate/eval_normals.py``).

    python evaluate/choose_normal_smoothing.py [--cache /tmp/normal_smoothing_val.npz] [--out JSON]

Validation set: 12 shapes, ``jmvps.sim.make_object`` blob / sculpture (seeds 1 000 000 - 1 000 007)
and ``jmvps.sim._shapes_extra.make_extra_object`` union / handle / open / lowpoly (seeds
1 000 100+), one view each on the default rig (``SimConfig(num_stops=1)``, 8 LEDs, 250 x 250) in
the simulator's matte / glossy / metallic presets (held out of the sparse net's training). The
shipped default estimator runs once per view with the true near-field lights and without
smoothing (``smoothing=None``, S = 10); every candidate filter is then applied to the same raw
normals. Rule: the smallest mean of the three family means of the mean angular error. Also
printed per candidate: the error in the 3-pixel rim of the mask, where a one-sided window biases
the fast-turning normals. Session 13: raw 0.870 / 1.655 / 7.998 deg, chosen ``NormalSmoothing()``
(sigma 1, tau 0.1, keep_edges) 0.616 / 1.457 / 7.243.
"""

from __future__ import annotations

import argparse
import collections
import json
import os

import jax
import numpy as np

from jmvps.normals import NearLights, NormalSmoothing, estimate_normals, smooth_normals
from jmvps.sim import SimConfig, make_object, select_leds, simulate_views
from jmvps.sim._shapes_extra import make_extra_object

FAMILIES = ("matte", "glossy", "metallic")

CANDIDATES = {"raw": None}
for _s in (0.5, 0.6, 0.7, 0.8, 1.0, 1.5):
    CANDIDATES[f"gauss s={_s}"] = NormalSmoothing(_s, float("inf"), keep_edges=False)
for _s, _t in ((0.7, 0.03), (0.7, 0.1), (0.8, 0.05), (1.0, 0.1), (1.0, 0.3), (1.5, 0.03)):
    CANDIDATES[f"bilateral s={_s} tau={_t}"] = NormalSmoothing(_s, _t, keep_edges=False)
    CANDIDATES[f"bilateral s={_s} tau={_t} keep_edges"] = NormalSmoothing(_s, _t, keep_edges=True)


def validation_views():
    """``{"shape|family": (raw normals, true normals, mask)}`` of the validation set."""
    shapes = [(f"{k}{i}", make_object(k, 1_000_000 + i)) for i, k in enumerate(["blob", "sculpture"] * 4)]
    shapes += [(f"{k}{i}", make_extra_object(k, 1_000_100 + i)) for i, k in enumerate(["union", "handle", "open", "lowpoly"])]
    led_ids = select_leds(8)
    key = jax.random.PRNGKey(0)
    out = {}
    for name, mesh in shapes:
        for family in FAMILIES:
            config = SimConfig(num_stops=1, material=family, led_ids=led_ids)
            for view, gt in simulate_views(mesh, config, seed=0):
                mask = np.asarray(gt.mask & view.mask)
                lights = NearLights(config.ring.positions(led_ids), config.ring.led_intensities(led_ids), config.ring.mu,
                                    gt.depth, config.K)
                key, k = jax.random.split(key)
                n, _ = estimate_normals(view.images, lights, mask, key=k, K=config.K, num_samples=10, smoothing=None)
                out[f"{name}|{family}"] = (np.asarray(n), gt.normals.astype(np.float32), mask)
            print(f"rendered {name} {family}", flush=True)
    return out


def _rim(mask, width=3):
    inner = mask.copy()
    for _ in range(width):
        inner[1:-1, 1:-1] &= inner[:-2, 1:-1] & inner[2:, 1:-1] & inner[1:-1, :-2] & inner[1:-1, 2:]
        inner[[0, -1]] = False
        inner[:, [0, -1]] = False
    return mask & ~inner


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default=None, help="npz of the rendered views' raw normals (written if missing)")
    ap.add_argument("--out", default=None, help="JSON of the figures")
    args = ap.parse_args()
    if args.cache and os.path.isfile(args.cache):
        z = np.load(args.cache)
        views = {k: (z[f"{k}|n"], z[f"{k}|gt"], z[f"{k}|mask"]) for k in sorted({f.rsplit("|", 1)[0] for f in z.files})}
    else:
        views = validation_views()
        if args.cache:
            np.savez_compressed(args.cache, **{f"{k}|{f}": a for k, v in views.items() for f, a in zip(("n", "gt", "mask"), v)})
    err = collections.defaultdict(list)
    for key, (n, gt, mask) in views.items():
        family = key.split("|")[1]
        rim = _rim(mask)
        for name, sm in CANDIDATES.items():
            out = n if sm is None else np.asarray(smooth_normals(n, mask, sm))
            e = np.degrees(np.arccos(np.clip(np.sum(out * gt, -1), -1.0, 1.0)))
            err[(name, family)].append(e[mask])
            err[(name, family, "rim")].append(e[rim])
    rows = []
    for name in CANDIDATES:
        fam = [float(np.mean(np.concatenate(err[(name, f)]))) for f in FAMILIES]
        rim = [float(np.mean(np.concatenate(err[(name, f, "rim")]))) for f in FAMILIES]
        rows.append({"candidate": name, "score": float(np.mean(fam)), **dict(zip(FAMILIES, fam)),
                     **{f"rim_{f}": r for f, r in zip(FAMILIES, rim)}})
        print(f"{name:>36s}  score {np.mean(fam):.3f}  " + "  ".join(f"{f} {v:.3f}" for f, v in zip(FAMILIES, fam))
              + "  | rim " + " / ".join(f"{v:.2f}" for v in rim))
    best = min(rows, key=lambda r: r["score"])
    print(f"chosen (smallest score): {best['candidate']}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"views": len(views), "rows": rows, "chosen": best["candidate"]}, f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
