"""Accuracy of the LED cue's absolute depth scale from the *true* depth and LED intensities.

    python evaluate/eval_light_scale.py                       # sculpture + the five shared meshes
    python evaluate/eval_light_scale.py --objects sculpture stanford-bunny --views 12

The pipeline puts every view's depth (and the depth its near-field light vectors use) at the
scale where a Lambertian fit with the pooled LED intensities fixed is best
(``jmvps.pipeline._light_scale.light_depth_scale``, ``PipelineConfig.light_depth_scale="depth"``).
Here each object is simulated with eval_tables' materials (sphere / sculpture / bunny matte, spot /
suzanne / beetle glossy, teapot metallic) and, on every second of ``--views`` stops, the true depth
multiplied by each of ``--factors`` is handed to the search with the true intensities: the right
answer is ``1 / factor``. Prints per object the mean and largest relative error of the recovered
depth scale, those within 5 % and the count beyond (a search that finds no interior minimum
returns 1, i.e. an error of ``factor - 1``), and writes them as JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import eval_tables as et  # noqa: E402  (the capture settings of the pipeline tables)

from jmvps.normals import NearLights  # noqa: E402
from jmvps.pipeline._light_scale import light_depth_scale  # noqa: E402

OBJECTS = ("sculpture", "stanford-bunny", "spot", "suzanne", "teapot", "beetle")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=list(OBJECTS))
    ap.add_argument("--meshes", default=str(et.MESH_DIR))
    ap.add_argument("--views", type=int, default=12, help="stops simulated; every second one is used")
    ap.add_argument("--factors", nargs="+", type=float, default=[0.93, 1.0, 1.05], help="true depth multiplied by these")
    ap.add_argument("--size", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="evaluate/results/light_scale.json")
    args = ap.parse_args(argv)
    if any(not f > 0 for f in args.factors):
        ap.error(f"--factors must be > 0, got {args.factors}")
    ns = argparse.Namespace(meshes=args.meshes, views=args.views, size=args.size, seed=args.seed)
    search = jax.jit(light_depth_scale)
    rows = []
    for name in args.objects:
        t0 = time.perf_counter()
        sim_cfg, cap, gt = et._capture(name, ns, {})
        ints = np.asarray(cap.meta["led_intensities"], np.float32)
        ints = ints / ints.mean()
        errs, cases = [], []
        for i in range(0, len(cap.views), 2):
            v, g = cap.views[i], gt.views[i]
            for fac in args.factors:
                lights = NearLights(jnp.asarray(cap.led_positions, jnp.float32), jnp.asarray(ints), jnp.float32(sim_cfg.ring.mu),
                                    jnp.asarray(g.depth * fac, jnp.float32), jnp.asarray(cap.K, jnp.float32), jnp.float32(0.1))
                s, ok = search(jnp.asarray(v.images, jnp.float32), lights, jnp.asarray(v.mask))
                e = float(s) * fac - 1.0
                errs.append(e)
                cases.append(dict(view=i, factor=fac, scale=float(s), ok=bool(ok), error=e))
        e = np.abs(np.asarray(errs))
        near = e < 0.05
        row = dict(object=name, material=et.MATERIALS.get(name, "matte"), cases=len(errs), mean_abs_error=float(e.mean()),
                   max_abs_error=float(e.max()), mean_abs_error_within_5pct=float(e[near].mean()) if near.any() else None,
                   beyond_5pct=int((~near).sum()), not_ok=int(sum(not c["ok"] for c in cases)), seconds=time.perf_counter() - t0,
                   detail=cases)
        rows.append(row)
        w = row["mean_abs_error_within_5pct"]
        print(f"{name:>15} ({row['material']}): mean |error| {100 * row['mean_abs_error']:.2f} %, max {100 * row['max_abs_error']:.2f} %, "
              f"within 5 %: {'-' if w is None else f'{100 * w:.2f} %'}, beyond 5 %: {row['beyond_5pct']} of {row['cases']} "
              f"(no interior minimum: {row['not_ok']})", flush=True)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(args=vars(args), rows=rows), indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
