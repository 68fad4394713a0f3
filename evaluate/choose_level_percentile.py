"""Chooses the context sparse net's brightness reference (``level_percentile``) on a validation
set of rendered *procedural* views -- never on the shared meshes, which stay the held-out test.

    python evaluate/choose_level_percentile.py --baselines stage2_no_context=/tmp/stage2 \
        --candidates 50=/tmp/p50 75=/tmp/p75 95=/tmp/p95 99=/tmp/p99
    python evaluate/choose_level_percentile.py --statistic-only        # the level statistic alone

(``/tmp/stage2``: the shipped, context-free weights; ``/tmp/pP``: ``train/train_normals.py ...
--context --level-percentile P --out /tmp/pP`` fine-tuned from them, see ``jmvps/weights/sparsenet.md``.)

Validation set (``validation_views``): ``--objects`` procedural shapes cycling over
``jmvps.sim.make_object`` kinds ``blob`` / ``sculpture`` and ``jmvps.sim.make_extra_object``
kinds ``union`` / ``flat`` / ``handle`` / ``open`` / ``lowpoly``, shape seeds >= 1 000 000
(training draws no meshes at all, and the tests and demo use seeds < 1000), each randomly
rotated and rendered once per material family with a random material of that family drawn
like the training materials (``_data._draw_material``, ``train`` split: rejected within 0.1 of
every ``MATERIAL_PRESETS`` entry, so neither the test meshes nor the test materials are used);
the default rig (``SimConfig()``: 8-LED ring, 250 x 250, auto exposure, shadows, noise), full
views. Rendered views are cached (``--cache``).

Each candidate (``P=DIR``: a context sparse net trained with ``--level-percentile P``, weights in
``DIR``) runs the default estimator (``estimate_normals``, gated, S = 10, two rotations) with the
true near-field lights, ``shared_masks=False`` (per-pixel dropout masks: the expectation over
PRNG keys, so candidates are not ranked by key noise). Choice rule, fixed before any candidate was
run: the smallest mean of the three family means of the per-view mean angular error (diffuse,
glossy, metallic weigh equally). Also printed: least squares and any ``--baselines`` (e.g. the
net without context), and for every percentile in ``--statistic-percentiles`` the level
statistic of near-frontal pixels (normal within 10 degrees of the view direction): median
``level`` in the views vs in training-data groups (``sample_observations``, ``train`` split) --
the level means the same in both when the two agree.

Also written, as diagnostics outside the rule: the per-view errors with each view's material, and
for the metallic views the per-view differences to the first baseline, overall and split at
roughness 0.3 (polished metals, beyond 8-LED photometric stereo).

Writes ``evaluate/results/normals_level_percentile.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from jmvps.metrics import normal_angular_error
from jmvps.normals import NearLights, estimate_normals, load_pretrained
from jmvps.normals._data import TrainDataConfig, _draw_material, sample_observations
from jmvps.normals._estimate import prepare_pixels
from jmvps.normals._sparse import lower_quantile_np
from jmvps.sim import SimConfig, make_object, simulate_views
from jmvps.sim._shapes_extra import EXTRA_OBJECTS, _rotation, make_extra_object

KINDS = ("blob", "sculpture") + tuple(EXTRA_OBJECTS)
FAMILIES = ("diffuse", "glossy", "metallic")
SEED0 = 1_000_000


def validation_views(num_objects: int, seed: int = SEED0):
    """Renders the validation views; a list of dicts (images, mask, depth, normals, family,
    kind, shape seed, material); ``num_objects * 3`` views (one per family)."""
    config = SimConfig(num_stops=1)
    out = []
    for i in range(num_objects):
        kind, shape_seed = KINDS[i % len(KINDS)], seed + i
        mesh = make_object(kind, seed=shape_seed) if kind in ("blob", "sculpture") else make_extra_object(kind, seed=shape_seed)
        rng = np.random.default_rng([shape_seed, 7])
        T = np.eye(4)
        T[:3, :3] = _rotation(rng)  # the extra shapes' own random rotation
        mesh = mesh.copy()
        mesh.apply_transform(T)
        for f, fam in enumerate(FAMILIES):
            probs = tuple(float(j == f) for j in range(3))
            material = _draw_material(rng, "train", TrainDataConfig(family_probs=probs))
            cfg = dataclasses.replace(config, material=material)
            view, gt = next(simulate_views(mesh, cfg, seed=shape_seed))
            mask = np.asarray(gt.mask & view.mask)
            out.append(
                dict(images=np.asarray(view.images, np.float32), mask=mask, depth=np.asarray(gt.depth, np.float32),
                     normals=np.asarray(gt.normals, np.float32), family=fam, kind=kind, shape_seed=shape_seed,
                     material=dataclasses.asdict(material))
            )
    return out


def _load_or_render(cache, num_objects):
    path = pathlib.Path(cache)
    if path.exists():
        z = np.load(path, allow_pickle=True)
        views = list(z["views"])
        if len(views) == num_objects * 3:
            return views
    t0 = time.time()
    views = validation_views(num_objects)
    print(f"rendered {len(views)} validation views in {time.time() - t0:.0f} s", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, views=np.array(views, dtype=object))
    return views


def _lights(view, config=SimConfig()):
    ids = config.fired_led_ids
    return NearLights(config.ring.positions(ids), config.ring.led_intensities(ids), config.ring.mu, view["depth"], config.K)


def evaluate_candidate(views, net, method="sparse", seed=0, num_samples=10):
    """Per-family mean (over views) of the per-view mean angular error, degrees, and the
    per-view errors (``per_view``, in the order of ``views``)."""
    key = jax.random.PRNGKey(seed)
    per = {f: [] for f in FAMILIES}
    per_view = []
    for v in views:
        key, k = jax.random.split(key)
        extra = {} if method == "least_squares" else {"net": net, "shared_masks": False}
        n, _ = estimate_normals(v["images"], _lights(v), v["mask"], key=k, K=SimConfig().K, num_samples=num_samples, method=method, **extra)
        m = v["mask"]
        per_view.append(float(np.nanmean(normal_angular_error(np.asarray(n)[m], v["normals"][m]))))
        per[v["family"]].append(per_view[-1])
    res = {f"mae_{f}": round(float(np.mean(e)), 3) for f, e in per.items()}
    res["score"] = round(float(np.mean([res[f"mae_{f}"] for f in FAMILIES])), 3)
    res["per_view"] = [round(e, 3) for e in per_view]
    return res


def level_statistic(views, percentiles, train_groups=200, seed=0):
    """Median level of near-frontal pixels (tilt < 10 degrees): views vs training groups."""
    K = SimConfig().K
    view_stats = {p: {f: [] for f in FAMILIES} for p in percentiles}
    for v in views:
        idx, obs, _, valid, R = prepare_pixels(v["images"], _lights(v), v["mask"], K)
        omax = np.max(np.where(np.asarray(valid), np.asarray(obs), 0.0), axis=1)
        n_view = np.einsum("pij,pj->pi", np.asarray(R), v["normals"].reshape(-1, 3)[idx])
        front = n_view[:, 2] > np.cos(np.radians(10.0))
        for p in percentiles:
            ref = lower_quantile_np(omax, p)
            if ref is not None and front.any():
                view_stats[p][v["family"]].extend((omax[front] / ref).tolist())
    data = TrainDataConfig(samples_per_material=256, full_ring_prob=1.0, family_probs=(1, 1, 1))
    rng = np.random.default_rng(seed)
    b = sample_observations(rng, 256 * train_groups, data, "train")
    omax = np.max(np.where(b.valid, b.obs, 0.0), axis=1)
    out = {}
    for p in percentiles:
        lev = np.ones_like(omax)
        for s in range(0, omax.size, 256):
            ref = lower_quantile_np(omax[s : s + 256], p)
            if ref is not None:
                lev[s : s + 256] = np.where(omax[s : s + 256] > 0, omax[s : s + 256] / ref, 1.0)
        front = b.normals[:, 2] > np.cos(np.radians(10.0))
        row = {}
        for f, fam in enumerate(FAMILIES):
            tr = lev[front & (b.family == f)]
            row[fam] = {
                "views": round(float(np.median(view_stats[p][fam])), 3) if view_stats[p][fam] else None,
                "train": round(float(np.median(tr)), 3) if tr.size else None,
            }
        out[str(p)] = row
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--candidates", nargs="*", default=[], metavar="P=DIR", help="context nets trained with --level-percentile P")
    ap.add_argument("--baselines", nargs="*", default=[], metavar="NAME=DIR", help="other sparse nets to report (not chosen among)")
    ap.add_argument("--objects", type=int, default=63, help="procedural shapes (3 views each, one per family)")
    ap.add_argument("--statistic-percentiles", nargs="*", type=int, default=[50, 75, 90, 95, 99])
    ap.add_argument("--statistic-only", action="store_true")
    ap.add_argument("--cache", default="/tmp/jmvps_level_percentile_views.npz")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="evaluate/results/normals_level_percentile.json")
    args = ap.parse_args(argv)

    views = _load_or_render(args.cache, args.objects)
    result = {"args": vars(args), "views": len(views), "kinds": sorted({v["kind"] for v in views})}
    result["level_statistic"] = level_statistic(views, args.statistic_percentiles, seed=args.seed)
    print("median level of near-frontal pixels, views / training groups:")
    for p, row in result["level_statistic"].items():
        print(f"  p{p:>3}: " + "  ".join(f"{f} {r['views']} / {r['train']}" for f, r in row.items()))
    if not args.statistic_only:
        rows = {}
        rows["least_squares"] = evaluate_candidate(views, None, method="least_squares", seed=args.seed)
        for spec in args.baselines:
            name, d = spec.split("=", 1)
            rows[name] = evaluate_candidate(views, load_pretrained("sparsenet", d), seed=args.seed)
        cands = {}
        for spec in args.candidates:
            p, d = spec.split("=", 1)
            net = load_pretrained("sparsenet", d)
            got = int(getattr(net.module, "level_percentile"))
            if not getattr(net.module, "context", False) or got != int(p):
                raise SystemExit(f"{d}: not a context net with level_percentile {p} (got {got})")
            cands[int(p)] = rows[f"p{p}"] = evaluate_candidate(views, net, seed=args.seed)
        print(f"{'estimator':<16} {'diffuse':>8} {'glossy':>8} {'metallic':>8} {'score':>8}")
        for name, r in rows.items():
            print(f"{name:<16} {r['mae_diffuse']:8.2f} {r['mae_glossy']:8.2f} {r['mae_metallic']:8.2f} {r['score']:8.2f}")
        result["estimators"] = rows
        result["view_info"] = [
            {"kind": v["kind"], "shape_seed": int(v["shape_seed"]), "family": v["family"],
             **{k: round(float(v["material"][k]), 3) for k in ("roughness", "metalness", "specular", "albedo")}}
            for v in views
        ]
        # diagnostics only (not the choice rule): metallic views, per-view paired differences to
        # the first baseline, overall and split at roughness 0.3 (polished metals)
        if args.baselines:
            base = np.array(rows[args.baselines[0].split("=", 1)[0]]["per_view"])
            met = np.array([v["family"] == "metallic" for v in views])
            rough = np.array([v["material"]["roughness"] for v in views])
            diag = {}
            for name, r in rows.items():
                d = np.array(r["per_view"]) - base
                row = {}
                for label, sel in (("metallic", met), ("metallic_rough_ge_0.3", met & (rough >= 0.3)), ("metallic_rough_lt_0.3", met & (rough < 0.3))):
                    if sel.any():
                        row[label] = {"views": int(sel.sum()), "mean": round(float(np.array(r["per_view"])[sel].mean()), 3),
                                      "mean_diff": round(float(d[sel].mean()), 3), "median_diff": round(float(np.median(d[sel])), 3),
                                      "se_diff": round(float(d[sel].std(ddof=1) / np.sqrt(sel.sum())), 3) if sel.sum() > 1 else None}
                diag[name] = row
            result["diagnostics_vs_first_baseline"] = diag
            print(f"diagnostics (not the rule), metallic views, per-view error minus {args.baselines[0].split('=', 1)[0]}:")
            for name, row in diag.items():
                print(f"  {name:<16} " + "  ".join(f"{k}: mean {x['mean']:.2f} diff {x['mean_diff']:+.2f} (se {x['se_diff']}) median {x['median_diff']:+.2f}" for k, x in row.items()))
        if cands:
            best = min(cands, key=lambda p: cands[p]["score"])
            result["chosen_level_percentile"] = best
            print(f"chosen level_percentile: {best}")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
