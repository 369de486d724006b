"""Evaluation command: rotation accuracy of a trained model on unseen objects, beside two baselines.

    python -m effgrot_jax.evaluate --checkpoint runs/cpu --data data/renders --refs 16,32,64 \
        --out results.json [--split test] [--inplane-aug [never|always|auto]]
    python -m effgrot_jax.evaluate --checkpoint DIR --format bop --data /data/lm \
        [--bop-ref-split train] [--bop-query-split test] [--detections dets.json] [--objects 1,5] \
        [--correction warp|rotate|none] [--min-visib-fract 0.1]
    python -m effgrot_jax.evaluate --checkpoint DIR --format co3d --data /data/co3d --category apple,bench

``--checkpoint``: a shipped predictor folder, a training workdir or a checkpoint folder
(``predictor.load``). The protocol, methods and metrics are ``effgrot_jax.protocol``'s; the
dataset formats ``effgrot_jax.datasets.load``'s. BOP and CO3D crops are cut in crop cameras
(``--correction``, ``effgrot_jax.crop_camera``); objects with symmetries (BOP's ``models_info.json``)
also get the symmetry-aware error (``symmetry_aware``, below).

results.json::

    {
      "checkpoint": str,            # the --checkpoint path
      "data": str,                  # the --data path
      "format": "renders" | "bop" | "co3d",
      "split": str,                 # renders: the split evaluated; bop: the query split
      "encoder": str,               # encoder name
      "inplane_aug": str,           # the in-plane policy used (inplane.POLICIES)
      "objects": int,               # number of objects evaluated
      "refs": {
        "16": {                     # one entry per K in --refs
          "model":     {"acc5", "acc10", "acc15", "mean_err", "median_err"},   # object averages
          "oracle":    {...same keys...},
          "latent_nn": {...same keys...},
          "symmetry_aware": {"model": {...}, "oracle": {...}},   # min error over each object's symmetries
          "per_object": {"<name>": {"queries": int, "symmetric": bool, "model": {...}, "oracle": {...},
                                    "latent_nn": {...}, "symmetry_aware": {"model": {...}, "oracle": {...}}}}
        },
        ...
      }
    }
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from effgrot_jax import crop_camera, datasets, inplane, predictor, protocol, validation
from effgrot_jax.validation import parse_counts


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="predictor folder, training workdir or checkpoint folder")
    parser.add_argument("--data", required=True, help="data_gen folder, BOP dataset root, or CO3D root")
    parser.add_argument("--format", default="renders", help=f"one of {', '.join(datasets.FORMATS)}")
    parser.add_argument("--refs", default="16,32,64", help="comma-separated reference counts")
    parser.add_argument("--out", default="results.json")
    parser.add_argument("--split", default="test", help="renders: the split to evaluate")
    inplane.add_policy_argument(parser)
    parser.add_argument(
        "--objects", default="", help="comma-separated object names (renders, co3d sequences) or BOP obj ids"
    )
    parser.add_argument("--margin", type=float, default=0.1, help="bop/co3d: crop margin around the box")
    parser.add_argument("--bop-ref-split", default="train")
    parser.add_argument("--bop-query-split", default="test")
    parser.add_argument(
        "--detections", default=None, help="bop: detections JSON for the query crops (default: GT boxes)"
    )
    parser.add_argument(
        "--correction",
        default="warp",
        choices=crop_camera.CORRECTIONS,
        help="bop/co3d: crop-camera correction of off-centre crops (default warp; none: uncorrected)",
    )
    parser.add_argument(
        "--min-visib-fract",
        type=float,
        default=0.1,
        help="bop: skip instances less visible than this (default %(default)s, BOP's rule)",
    )
    parser.add_argument("--category", default="", help="co3d: comma-separated categories")
    parser.add_argument("--max-frames", type=int, default=200, help="co3d: frames per sequence (evenly spaced)")
    parser.add_argument("--max-sequences", type=int, default=None, help="co3d: sequences per category")
    return parser.parse_args(argv)


def run(args: argparse.Namespace) -> dict:
    """The command: checks everything, evaluates, writes ``args.out``; ValueError on bad input."""
    refs_list = parse_counts(args.refs, "--refs")
    if args.format not in datasets.FORMATS:
        raise ValueError(f"unknown dataset format {args.format!r}; known: {', '.join(datasets.FORMATS)}")
    if not Path(args.checkpoint).exists():
        raise ValueError(f"`--checkpoint` {args.checkpoint} does not exist")
    model = predictor.load(args.checkpoint)
    objects = datasets.load(
        args.format,
        args.data,
        split=args.split,
        crop_size=model.crop_size,
        objects=[o for o in args.objects.split(",") if o],
        margin=args.margin,
        bop_ref_split=args.bop_ref_split,
        bop_query_split=args.bop_query_split,
        detections=args.detections,
        categories=[c for c in args.category.split(",") if c],
        max_frames=args.max_frames,
        max_sequences=args.max_sequences,
        correction=args.correction,
        min_visib_fract=args.min_visib_fract,
    )
    protocol.check_inputs(objects, refs_list)
    print(f"evaluating {len(objects)} objects, refs {refs_list}, encoder {model.encoder_name}", file=sys.stderr)
    results = {
        "checkpoint": str(args.checkpoint),
        "data": str(args.data),
        "format": args.format,
        "split": args.split if args.format == "renders" else args.bop_query_split,
        **protocol.evaluate_objects(model, objects, refs_list, args.inplane_aug, progress=True),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(protocol.format_table(results))
    print(f"wrote {args.out}", file=sys.stderr)
    return results


def main(argv=None) -> dict:
    return validation.run_command(run, parse_args, argv)


if __name__ == "__main__":
    main()
