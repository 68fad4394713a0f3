"""Trains the compact depth network (jmvps.depth.DepthNet) with MiDaS' scale-and-shift-invariant
loss on median images rendered by jmvps.sim (procedural shapes only: blobs / sculptures and, with
--objects, the extra kinds of jmvps.sim._shapes_extra -- never the shared evaluation meshes).

Usage:
    nice -n 10 python train/train_depth.py --num-objects 80 --views 6 --steps 2500 \
        --cache /tmp/jmvps_depth_data.npz --out jmvps/weights/depthnet.msgpack
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np
import optax

from jmvps import depth as D


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-objects", type=int, default=80)
    ap.add_argument("--views", type=int, default=6, help="stops per object")
    ap.add_argument("--val-objects", type=int, default=8, help="last objects held out for validation")
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default="/tmp/jmvps_depth_data.npz")
    ap.add_argument("--out", default="jmvps/weights/depthnet.msgpack")
    ap.add_argument("--max-minutes", type=float, default=30.0, help="stop training after this wall time")
    ap.add_argument("--render-only", action="store_true")
    ap.add_argument("--objects", nargs="+", default=["blob", "sculpture"],
                    help="shape kinds drawn uniformly (default blob sculpture; extra: union flat handle open lowpoly)")
    ap.add_argument("--init", default=None, help="start from these weights (a depthnet.msgpack) instead of random")
    args = ap.parse_args()

    t0 = time.time()
    cache = Path(args.cache)
    if cache.is_file():
        data = dict(np.load(cache))
    else:
        data = D.render_depth_dataset(args.num_objects, args.views, seed=args.seed, progress=True, objects=args.objects)
        np.savez_compressed(cache, **data)
    render_s = time.time() - t0
    print(f"dataset: {data['image'].shape[0]} views, {render_s:.0f} s", flush=True)
    if args.render_only:
        return
    n_val = args.val_objects * args.views
    train = {k: v[:-n_val] for k, v in data.items()}
    val = {k: v[-n_val:] for k, v in data.items()}

    model = D.DepthModel()
    key = jax.random.PRNGKey(args.seed)
    key, init_key = jax.random.split(key)
    if args.init:  # fine-tune: same architecture, the given weights
        model, params = D.load_depth_model(args.init)
    else:
        params = model.init(init_key)
    schedule = optax.warmup_cosine_decay_schedule(0.0, args.lr, 100, args.steps, args.lr * 0.02)
    optimizer = optax.adamw(schedule, weight_decay=1e-4)
    state = D.TrainState(params, optimizer.init(params), jax.numpy.zeros((), jax.numpy.int32))
    step = D.make_train_step(model, optimizer)
    size = model.config.input_size
    x_all, t_all, m_all = D.prepare_batch(train["image"], train["mask"], train["depth"], size)
    rng = np.random.default_rng(args.seed)
    log = []
    t1 = time.time()
    for i in range(args.steps):
        idx = rng.choice(x_all.shape[0], args.batch, replace=False)
        x, t, m = x_all[idx], t_all[idx], m_all[idx]
        if rng.random() < 0.5:  # horizontal flip (relative depth is flip-equivariant)
            x, t, m = x[:, :, ::-1], t[:, :, ::-1], m[:, :, ::-1]
        state, loss = step(state, x, t, m)
        if i % 50 == 0 or i == args.steps - 1:
            log.append({"step": i, "loss": float(loss), "wall_s": time.time() - t1})
            print(f"step {i} loss {float(loss):.4f} {time.time() - t1:.0f}s", flush=True)
        if time.time() - t1 > args.max_minutes * 60:
            print(f"stopping at step {i}: wall-time limit", flush=True)
            break
    train_s = time.time() - t1
    metrics = D.evaluate_depth_model(model, state.params, val["image"], val["mask"], val["depth"])
    print("held-out:", metrics, flush=True)
    extra = {"steps": int(state.step), "train_wall_s": train_s, "render_wall_s": render_s,
             "train_views": int(train["image"].shape[0]), "val_views": int(val["image"].shape[0]),
             "held_out": metrics, "args": vars(args), "log": log}
    D.save_depth_params(args.out, model, state.params, extra)
    out_json = Path("train/results/depthnet_train.json")
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(extra, indent=2))
    print(f"wrote {args.out} and {out_json}", flush=True)


if __name__ == "__main__":
    main()
