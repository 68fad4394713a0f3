"""Trains a normal network on synthetic single-pixel observations and writes its weights + meta.

    python train/train_normals.py --model sparsenet --steps 14000 --width 48 --hidden 64 --head-hidden 32 --pool-size 2000000 --max-seconds 1560
    python train/train_normals.py --model cnnps --steps 20000 --batch-size 64 --pool-size 0 --max-seconds 1500

Writes ``jmvps/weights/<model>.msgpack`` and ``<model>.json`` (or ``--out``); the model card
``<model>.md`` is written by hand from the printed log.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from jmvps.normals import WEIGHTS_DIR, TrainConfig, default_data_config, load_pretrained, save_pretrained, train_network


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=("sparsenet", "cnnps"), required=True)
    ap.add_argument("--steps", type=int, default=TrainConfig.steps)
    ap.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    ap.add_argument("--learning-rate", type=float, default=TrainConfig.learning_rate)
    ap.add_argument("--dropout-rate", type=float, default=TrainConfig.dropout_rate)
    ap.add_argument("--pool-size", type=int, default=TrainConfig.pool_size)
    ap.add_argument("--max-seconds", type=float, default=TrainConfig.max_seconds)
    ap.add_argument("--dense-fraction", type=float, default=None, help="CNN-PS: fraction of dense-light samples")
    ap.add_argument("--val-num", type=int, default=None)
    ap.add_argument("--family-probs", nargs=3, type=float, default=None, metavar=("DIFFUSE", "GLOSSY", "METALLIC"),
                    help="mix of the training materials' families (default: that of default_data_config)")
    ap.add_argument("--full-ring-prob", type=float, default=None,
                    help="probability a ring sample fires all 8 LEDs (the rig's default; default 0: 3-8 uniform)")
    ap.add_argument("--samples-per-material", type=int, default=None,
                    help="samples sharing one material (and the context net's brightness reference)")
    ap.add_argument("--width", type=int, default=None, help="sparsenet: set-encoder width")
    ap.add_argument("--hidden", type=int, default=None, help="sparsenet: trunk output width")
    ap.add_argument("--head-hidden", type=int, default=None, help="sparsenet: MC-dropout head width")
    ap.add_argument("--context", action="store_true",
                    help="sparsenet: the trunk also reads the pixel's brightness relative to the view's --level-percentile pixel maximum (SparsePSNet.context)")
    ap.add_argument("--level-percentile", type=int, default=None,
                    help="sparsenet --context: percentile of the view's pixel maxima the brightness level divides by "
                         "(default 95; chosen on procedural views by evaluate/choose_level_percentile.py)")
    ap.add_argument("--init", default=None, help="directory of <model>.msgpack/.json to fine-tune from (same arch)")
    ap.add_argument("--rotations", type=int, default=1, help="sparsenet: test-time rotations stored in its meta (validated with them)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(WEIGHTS_DIR))
    args = ap.parse_args(argv)
    config = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        learning_rate=args.learning_rate,
        dropout_rate=args.dropout_rate,
        pool_size=args.pool_size,
        max_seconds=args.max_seconds,
        seed=args.seed,
    )
    data = default_data_config(args.model)
    if args.dense_fraction is not None:
        data = dataclasses.replace(data, kind_probs=(1.0 - args.dense_fraction, args.dense_fraction))
    if args.family_probs is not None:
        data = dataclasses.replace(data, family_probs=tuple(args.family_probs))
    if args.samples_per_material is not None:
        data = dataclasses.replace(data, samples_per_material=args.samples_per_material)
    if args.full_ring_prob is not None:
        data = dataclasses.replace(data, full_ring_prob=args.full_ring_prob)
    if args.level_percentile is not None:
        if not args.context:
            ap.error("--level-percentile applies with --context only")
        data = dataclasses.replace(data, level_percentile=args.level_percentile)
    log = lambda s: print(s, flush=True)  # noqa: E731
    log(f"command: {' '.join(sys.argv)}")
    arch = {k: v for k, v in (("width", args.width), ("hidden", args.hidden), ("head_hidden", args.head_hidden)) if v is not None}
    if args.context:
        arch["context"] = True
        if args.level_percentile is not None:
            arch["level_percentile"] = args.level_percentile
    if arch and args.model != "sparsenet":
        ap.error("--width/--hidden/--head-hidden/--context apply to sparsenet only")
    init = load_pretrained(args.model, args.init) if args.init else None
    net, _ = train_network(args.model, config, data, arch=arch or None, log=log, val_num=args.val_num, init=init, rotations=args.rotations)
    net.meta["command"] = "python train/train_normals.py " + " ".join(sys.argv[1:])
    if args.model == "cnnps":
        net.meta["storage_dtype"] = "float16"  # 2.6 M weights in its Dense 128: ship 5 MB, not 10
    path = save_pretrained(args.model, net.params, net.meta, args.out)
    log(f"wrote {path}")
    log(json.dumps(net.meta["validation"], indent=2))


if __name__ == "__main__":
    main()
