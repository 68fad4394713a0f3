"""Speed of the normal estimators on one 250x250 view with the object filling the frame.

    python benchmarks/bench_normals.py                    # CNN-PS timed on --cnnps-pixels pixels
    python benchmarks/bench_normals.py --cnnps-full       # CNN-PS on the whole view (minutes)
    python benchmarks/bench_normals.py --stages           # the per-view calls of the demo, one by one

``--stages`` times, at the demo size (the first view of ``simulate_capture(make_object("sculpture",
seed=0), SimConfig(num_stops=2))``, 250 x 250, 8 LEDs, near-field lights at the true depth), each
call of the normals and depth-prior stages warm (median of ``--repeats``), eagerly and inside one
outer ``jax.jit`` with every array traced (the way ``jmvps.step`` calls them); it writes
``benchmarks/results/normals_stages.json``.

Renders a procedural sphere (``jmvps.sim``) close enough to fill the frame, then times
``estimate_normals`` (after one warm-up call, median of ``--repeats``) for robust least squares,
the sparse net with S MC samples (shared and per-pixel masks) and CNN-PS with S samples. CNN-PS
on a pixel subset is also reported scaled to the full view (per-pixel cost is constant: the
pixels run in fixed-size chunks). Prints and writes ``benchmarks/results/normals.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from jmvps.normals import NearLights, estimate_normals
from jmvps.sim import SimConfig, make_object, simulate_views


def _time(fn, repeats):
    fn()  # warm-up (compilation)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def stages(repeats: int, out_path: str):
    """Per-call warm timings of the normals and depth-prior stages at the demo size."""
    from jmvps import depth as dm
    from jmvps import normals as nm
    from jmvps.sim import simulate_capture

    config = SimConfig(num_stops=2)
    cap, gt = simulate_capture(make_object("sculpture", seed=0), config)
    view, g = cap.views[0], gt.views[0]
    images, mask, K = jnp.asarray(view.images, jnp.float32), jnp.asarray(view.mask, bool), np.asarray(config.K, np.float32)
    mask_np = np.asarray(view.mask, bool)
    ids = config.fired_led_ids
    lights = nm.NearLights(jnp.asarray(config.ring.positions(ids), jnp.float32),
                           jnp.asarray(config.ring.led_intensities(ids), jnp.float32), float(config.ring.mu),
                           jnp.asarray(g.depth, jnp.float32), jnp.asarray(K), 0.1)
    net = nm.load_pretrained("sparsenet")
    model, params = dm.load_depth_model()
    key = jax.random.PRNGKey(0)
    ref = jnp.asarray(g.depth, jnp.float32) * 1.01
    n, c = estimate_normals(images, lights, mask, key=key, K=K, num_samples=10, net=net)
    inv = model.predict(params, dm.median_image(images), mask)
    P = int(mask_np.sum())
    cap_px = 32768  # capacity of the traced normals (the demo's masks: ~27k pixels)
    cap_pairs = 65536  # and of the traced align_with_normals (~54k pairs)
    calls = {
        "estimate_normals sparse S=10": (
            lambda: estimate_normals(images, lights, mask, key=key, K=K, num_samples=10, net=net),
            lambda im, lt, m, k, prm: estimate_normals(im, lt, m, key=k, K=lt.K, num_samples=10, net=net._replace(params=prm),
                                                       max_pixels=cap_px),
            (images, lights, mask, key, net.params)),
        "calibrate_intensities stride 2": (
            lambda: nm.calibrate_intensities(images, lights, mask, stride=2).intensities,
            lambda im, lt, m: nm.calibrate_intensities(im, lt, m, stride=2).intensities, (images, lights, mask)),
        "median_image": (lambda: dm.median_image(images), dm.median_image, (images,)),
        "DepthNet predict": (lambda: model.predict(params, dm.median_image(images), mask),
                             lambda prm, im, m: model.predict(prm, dm.median_image(im), m), (params, images, mask)),
        "align_depth_prior robust": (lambda: dm.align_depth_prior(inv, ref, mask, robust=True).depth,
                                     lambda p, r, m: dm.align_depth_prior(p, r, m, robust=True).depth, (inv, ref, mask)),
        "align_to_standoff": (lambda: dm.align_to_standoff(inv, mask, 0.08).depth,
                              lambda p, m, d: dm.align_to_standoff(p, m, d).depth, (inv, mask, jnp.float32(0.08))),
        "align_with_normals standoff": (
            lambda: dm.align_with_normals(inv, n, c, mask_np, K, 0.1)[0],
            lambda p, n, c, m, K, d: dm.align_with_normals(p, n, c, m, K, d, max_pairs=cap_pairs)[0],
            (inv, jnp.asarray(n), jnp.asarray(c), mask, jnp.asarray(K), jnp.float32(0.1))),
    }
    rows = []
    for name, (eager, traced, args) in calls.items():
        jitted = jax.jit(traced)
        t_e = _time(lambda: jax.block_until_ready(eager()), repeats)
        t_j = _time(lambda: jax.block_until_ready(jitted(*args)), repeats)
        rows.append(dict(call=name, eager_ms=round(1e3 * t_e, 2), outer_jit_ms=round(1e3 * t_j, 2)))
        print(f"{name:<34} eager {1e3 * t_e:8.1f} ms   inside jit {1e3 * t_j:8.1f} ms", flush=True)
    load = os.getloadavg()
    print(f"{P} object pixels; load {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    out = pathlib.Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(image_size=list(mask_np.shape), object_pixels=P, load=list(load), results=rows), indent=2))
    print(f"wrote {out}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-samples", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cnnps-pixels", type=int, default=2048)
    ap.add_argument("--cnnps-full", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/normals.json")
    ap.add_argument("--compare-weights", default=None,
                    help="also time the sparse net with sparsenet.{msgpack,json} from this directory (e.g. older weights), side by side")
    ap.add_argument("--stages", action="store_true", help="time the per-view normals / depth-prior calls (see above)")
    args = ap.parse_args(argv)
    if args.stages:
        return stages(args.repeats, str(pathlib.Path(args.out).with_name("normals_stages.json")))

    config = SimConfig(num_stops=1, distance=0.06, material="glossy")
    view, gt = next(simulate_views(make_object("sphere"), config, seed=0))
    mask = np.asarray(gt.mask)
    ids = config.fired_led_ids
    lights = NearLights(config.ring.positions(ids), config.ring.led_intensities(ids), config.ring.mu, gt.depth, config.K)
    P = int(mask.sum())
    print(f"view {mask.shape}, {P} object pixels ({100 * P / mask.size:.0f}% of the frame), backend {jax.default_backend()}")
    key = jax.random.PRNGKey(0)
    S = args.num_samples

    def run(method, m=mask, **kw):
        def f():
            n, c = estimate_normals(view.images, lights, m, key=key, method=method, K=config.K, num_samples=S, **kw)
            np.asarray(c)

        return f

    rows = []
    rows.append(("least_squares", P, _time(run("least_squares"), args.repeats)))
    rows.append((f"sparse S={S} shared masks", P, _time(run("sparse"), args.repeats)))
    rows.append((f"sparse S={S} per-pixel masks", P, _time(run("sparse", shared_masks=False), args.repeats)))
    if args.compare_weights:
        from jmvps.normals import load_pretrained

        other = load_pretrained("sparsenet", args.compare_weights)
        rows.append((f"sparse S={S} shared masks ({args.compare_weights})", P, _time(run("sparse", net=other), args.repeats)))
        rows.append((f"sparse S={S} shared masks (again, shipped)", P, _time(run("sparse"), args.repeats)))
    sub = np.zeros_like(mask)
    sub.flat[np.flatnonzero(mask)[: args.cnnps_pixels]] = True
    t_sub = _time(run("cnnps", sub, chunk_size=2048), max(1, args.repeats // 2))
    rows.append((f"cnnps S={S} ({int(sub.sum())} px)", int(sub.sum()), t_sub))
    rows.append((f"cnnps S={S} full view (scaled from subset)", P, t_sub * P / sub.sum()))
    if args.cnnps_full:
        rows.append((f"cnnps S={S} full view (measured)", P, _time(run("cnnps", chunk_size=2048), 1)))
    for name, p, t in rows:
        print(f"{name:<45} {p:7d} px  {t:9.3f} s/view  {1e6 * t / p:9.2f} us/px")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "machine": {"processor": platform.processor(), "machine": platform.machine(), "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()]},
                "image_size": list(mask.shape),
                "object_pixels": P,
                "num_samples": S,
                "load": list(os.getloadavg()),
                "results": [{"estimator": n, "pixels": p, "seconds_per_view": round(t, 4)} for n, p, t in rows],
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
