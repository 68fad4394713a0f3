"""Train LCNet on data rendered by jmvps.sim (wiring only; the pieces live in jmvps.lights).

Two steps, run in the background on a shared CPU:

    nice -n 10 python train/train_lcnet.py render --out /tmp/lcnet_data.npz
    nice -n 10 python train/train_lcnet.py fit --data /tmp/lcnet_data.npz --out jmvps/weights/lcnet.msgpack

``render`` draws procedural objects (``make_object("blob" | "sculpture", seed)``, and with
``--objects`` also the extra non-star-shaped, thin, holed, open and low-poly kinds of
``jmvps.sim._shapes_extra``), random materials and random light sets
(``jmvps.lights.render_light_sample``); the validation split uses other shape seeds and another
material stream (``--train-seed-offset`` moves the training shape seeds, e.g. to render a set
disjoint from an earlier one). The shared third-party meshes are never used. ``fit --init``
fine-tunes saved weights; ``fit --data A B`` trains on the union of the sets' train splits (A's
val split is the main one, B's is reported as well); ``--extra-val`` reports further held-out
sets. Validation reports mean errors and, for ring sets, the mean signed azimuth, elevation and
polar-angle errors (``*_bias_deg_ring``: the part of the error that pooling over stops keeps).
``fit`` trains with Adam 5e-4 halved every ``--halve-every`` epochs (paper: 5 of 20) and reports
held-out errors after each epoch (``--log`` JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from jmvps import lights
from jmvps.metrics import light_direction_error, light_intensity_error

VAL_SEED_OFFSET = 1_000_000


def _make_mesh(name, seed):
    """``make_object`` for its names (blob, sculpture), else the extra training shapes."""
    from jmvps.sim import OBJECTS, make_object
    from jmvps.sim._shapes_extra import make_extra_object

    return make_object(name, seed) if name in OBJECTS else make_extra_object(name, seed)


def render(args):
    from jmvps.sim import random_material

    net = lights.LCNetConfig(input_size=args.input_size)
    scene = lights.LightSetConfig(num_lights=args.num_lights)
    objects = tuple(args.objects) if args.objects else scene.objects
    out = {}
    t0 = time.time()
    for split, count, offset in (("train", args.num_train, args.train_seed_offset), ("val", args.num_val, VAL_SEED_OFFSET)):
        samples = []
        mesh_index = 0
        t_split = time.time()
        while len(samples) < count:
            if split == "train" and time.time() - t_split > 60 * args.max_minutes:
                print(f"train: stopped by --max-minutes at {len(samples)} samples", flush=True)
                break
            seed = offset + mesh_index
            name = objects[mesh_index % len(objects)]
            mesh = _make_mesh(name, seed)
            rng = np.random.default_rng([seed, 7 if split == "train" else 11])
            for _ in range(args.views_per_mesh):
                s = lights.render_light_sample(rng, mesh, random_material(rng), scene, net)
                if s is not None and len(samples) < count:
                    samples.append(s)
            mesh_index += 1
            if mesh_index % 100 == 0:
                print(f"{split}: {len(samples)}/{count} samples, {mesh_index} meshes, {time.time() - t0:.0f} s", flush=True)
        if not samples:
            continue
        out[f"{split}_images"] = np.stack([s.images for s in samples])
        out[f"{split}_mask"] = np.stack([s.mask for s in samples])
        out[f"{split}_dirs"] = np.stack([s.directions for s in samples])
        out[f"{split}_ints"] = np.stack([s.intensities for s in samples])
        out[f"{split}_ring"] = np.array([s.ring for s in samples])
        out[f"{split}_meshes"] = np.array(mesh_index)
    np.savez(args.out, **out)
    print(f"wrote {args.out} in {time.time() - t0:.0f} s", flush=True)


def evaluate(params, config, data, split, batch=16, variants=("expectation", "argmax")):
    imgs, mask = data[f"{split}_images"], data[f"{split}_mask"]
    gt_d, gt_i, ring = data[f"{split}_dirs"], data[f"{split}_ints"], data[f"{split}_ring"]
    res = {}
    for decode in variants:
        cfg = lights.LCNetConfig(**{**config.__dict__, "decode": decode.split("+")[0], "symmetrize": decode.endswith("+sym")})
        predict = jax.jit(lambda p, x, m: lights.predict_batch(p, x, m, cfg))
        d_all, i_all = [], []
        for b in range(0, len(imgs), batch):
            d, i = predict(params, imgs[b : b + batch], mask[b : b + batch])
            d_all.append(np.asarray(d))
            i_all.append(np.asarray(i))
        d, i = np.concatenate(d_all), np.concatenate(i_all)
        ang = light_direction_error(d, gt_d).mean(axis=1)
        ie = light_intensity_error(i, gt_i)
        bias = _signed_errors(d, gt_d)
        res[decode] = {
            "dir_err_deg_ring": float(ang[ring].mean()) if ring.any() else None,
            "dir_err_deg_dense": float(ang[~ring].mean()) if (~ring).any() else None,
            "int_err_ring": float(ie[ring].mean()) if ring.any() else None,
            "int_err_dense": float(ie[~ring].mean()) if (~ring).any() else None,
            **{f"{k}_bias_deg_ring": (float(v[ring].mean()) if ring.any() else None) for k, v in bias.items()},
        }
    return res


def _signed_errors(pred, gt):
    """Signed angle errors in degrees, ``(N, L)`` each: azimuth and elevation (``jmvps.lights``
    convention) and the polar angle from the camera axis (``> 0``: estimate farther off-axis)."""
    t, f = (np.degrees(np.asarray(a)) for a in lights.directions_to_angles(pred))
    tg, fg = (np.degrees(np.asarray(a)) for a in lights.directions_to_angles(gt))
    polar = lambda l: np.degrees(np.arccos(np.clip(-l[..., 2] / np.linalg.norm(l, axis=-1), -1.0, 1.0)))  # noqa: E731
    return {"azimuth": t - tg, "elevation": f - fg, "polar": polar(pred) - polar(gt)}


def _load_train_sets(paths):
    """The first set's arrays with the train splits of all ``paths`` concatenated (same light
    count and input size); the other sets' val splits are returned as extra validation paths."""
    data = dict(np.load(paths[0]))
    more_val = []
    for path in paths[1:]:
        with np.load(path) as more:
            for k in ("images", "mask", "dirs", "ints", "ring"):
                data[f"train_{k}"] = np.concatenate([data[f"train_{k}"], more[f"train_{k}"]])
            if "val_images" in more:
                more_val.append(path)
    return data, more_val


def fit(args):
    data, more_val = _load_train_sets(args.data)
    args.extra_val = [*more_val, *[p for p in args.extra_val if p not in more_val]]
    n = len(data["train_images"])
    config = lights.LCNetConfig(width=args.width, input_size=data["train_images"].shape[-1])
    steps_per_epoch = n // args.batch
    optimizer = lights.make_optimizer(steps_per_epoch, learning_rate=args.lr, halve_every_epochs=args.halve_every)
    key = jax.random.PRNGKey(args.seed)
    key, init_key = jax.random.split(key)
    params = lights.init_lcnet(init_key, config)
    if args.init:  # fine-tune: start from saved weights (same width and input size)
        params, init_config = lights.load_weights(args.init)
        if (init_config.width, init_config.input_size) != (config.width, config.input_size):
            raise SystemExit(f"--init weights have width {init_config.width}, input {init_config.input_size}; expected {config.width}, {config.input_size}")
    opt_state = optimizer.init(params)
    step = lights.make_train_step(config, optimizer)
    rng = np.random.default_rng(args.seed)
    counts = [int(c) for c in args.light_counts.split(",")]
    probs = np.array([float(p) for p in args.light_probs.split(",")])
    probs = probs / probs.sum()
    L_avail = data["train_images"].shape[1]
    log = {"args": vars(args), "num_params": lights.num_params(params), "epochs": []}
    print(f"{n} train samples, {steps_per_epoch} steps/epoch, {lights.num_params(params)} parameters", flush=True)
    t0 = time.time()
    done = False
    for epoch in range(args.epochs):
        order = rng.permutation(n)
        losses = []
        for s in range(steps_per_epoch):
            idx = order[s * args.batch : (s + 1) * args.batch]
            L = int(rng.choice(counts, p=probs))
            sub = lights.subset_lights(rng, L_avail, L, len(idx))
            rows = idx[:, None]
            key, sk = jax.random.split(key)
            params, opt_state, loss, _ = step(
                params,
                opt_state,
                sk,
                data["train_images"][rows, sub],
                data["train_mask"][idx],
                data["train_dirs"][rows, sub],
                data["train_ints"][rows, sub],
            )
            losses.append(float(loss))
            if s % 20 == 0:
                print(f"epoch {epoch} step {s}/{steps_per_epoch} L={L} loss {np.mean(losses[-20:]):.3f} {time.time() - t0:.0f} s", flush=True)
            if time.time() - t0 > 60 * args.max_minutes:
                done = True
                break
        val = evaluate(params, config, data, "val")
        for path in args.extra_val:
            val[os.path.basename(path)] = evaluate(params, config, _load(path), "val")
        entry = {"epoch": epoch, "steps": (epoch * steps_per_epoch + s + 1), "train_loss": float(np.mean(losses)), "wall_s": time.time() - t0, "val": val}
        log["epochs"].append(entry)
        print(json.dumps(entry), flush=True)
        size = lights.save_weights(args.out, params, config)
        print(f"saved {args.out} ({size / 1e6:.2f} MB)", flush=True)
        if args.log:
            with open(args.log, "w") as f:
                json.dump(log, f, indent=1)
        if done:
            break


def _load(path):
    return dict(np.load(path))


def validate(args):
    params, config = lights.load_weights(args.weights)
    res = {}
    for path in [args.data, *args.extra_val]:
        res[os.path.basename(path)] = evaluate(params, config, _load(path), "val", variants=tuple(args.variants))
    print(json.dumps(res, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"weights": args.weights, "val": res}, f, indent=1)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render the training / validation set to an .npz")
    r.add_argument("--out", default="/tmp/lcnet_data.npz")
    r.add_argument("--num-train", type=int, default=3000)
    r.add_argument("--num-val", type=int, default=300)
    r.add_argument("--num-lights", type=int, default=8)
    r.add_argument("--views-per-mesh", type=int, default=3)
    r.add_argument("--input-size", type=int, default=128)
    r.add_argument("--max-minutes", type=float, default=float("inf"), help="stop rendering the train split after this wall time")
    r.add_argument("--train-seed-offset", type=int, default=0, help="first training shape seed (another offset gives a set disjoint from the default one)")
    r.add_argument("--objects", nargs="*", default=None, help="shape kinds cycled over meshes (default blob sculpture; extra: union flat handle open lowpoly)")
    f = sub.add_parser("fit", help="train LCNet on a rendered set")
    f.add_argument("--data", nargs="+", default=["/tmp/lcnet_data.npz"], help="rendered sets; their train splits are concatenated, the first one's val split is the main val")
    f.add_argument("--out", default="jmvps/weights/lcnet.msgpack")
    f.add_argument("--log", default="/tmp/lcnet_train_log.json")
    f.add_argument("--width", type=float, default=0.5)
    f.add_argument("--batch", type=int, default=16)
    f.add_argument("--epochs", type=int, default=8)
    f.add_argument("--halve-every", type=float, default=2.0)
    f.add_argument("--lr", type=float, default=5e-4)
    f.add_argument("--light-counts", default="4,8")
    f.add_argument("--light-probs", default="0.25,0.75")
    f.add_argument("--max-minutes", type=float, default=35.0)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--init", default=None, help="fine-tune from these weights instead of a random init")
    f.add_argument("--extra-val", nargs="*", default=[], help="further .npz sets whose val split is reported per epoch")
    v = sub.add_parser("val", help="held-out errors of saved weights for several decodes")
    v.add_argument("--data", default="/tmp/lcnet_data.npz")
    v.add_argument("--weights", default="jmvps/weights/lcnet.msgpack")
    v.add_argument("--extra-val", nargs="*", default=[], help="further .npz sets whose val split is evaluated")
    v.add_argument("--out", default=None, help="write the figures as JSON")
    v.add_argument("--variants", nargs="*", default=["expectation", "argmax", "expectation+sym", "argmax+sym"])
    args = p.parse_args()
    {"render": render, "fit": fit, "val": validate}[args.cmd](args)


if __name__ == "__main__":
    main()
