"""Does training's validation steer? Several trained models on the validation ``config.eval.detector_views``
builds (held-out objects of the training datasets on the config's ``eval.photos``, query boxes jittered), to
set beside their test rows in generalisation.py: a validation worth watching orders them the same way.

    python experiments/validation_check.py --config general_long \
        --data ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \
        --models src/effgrot_jax/pretrained/general_v1,src/effgrot_jax/pretrained/general_v2

The validation set is built (``train.detector_val_set``, the config's seed and ``eval`` settings)
once per image encoder: models with a segmenter see its crops through it.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

import common

from effgrot_jax import configs, train
from effgrot_jax.datasets import renders

NAME = "validation_check"


def val_objects(paths, max_objects: int, min_views: int) -> list:
    """The first ``max_objects`` 'val' objects with more than ``min_views`` views, over the datasets in order."""
    out = []
    for path in paths:
        dataset = renders.open_renders(path)
        views = {o["name"]: int(o["num_views"]) for o in dataset.manifest["objects"]}
        out += [dataset.load(n) for n in dataset.object_names("val") if views[n] > min_views]
    if not out:
        raise ValueError(f"no 'val' objects with more than {min_views} views in {', '.join(map(str, paths))}")
    return out[:max_objects]


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="a config of effgrot_jax.configs (its seed and eval settings)")
    parser.add_argument("--data", required=True, help="comma-separated training datasets (their 'val' splits)")
    parser.add_argument("--models", required=True, help="comma-separated shipped model folders or workdirs")
    parser.add_argument("--max-objects", type=int, default=20)
    parser.add_argument(
        "--estimates",
        default="",
        help="comma-separated estimates (estimates.py) to try on every model; default: its own",
    )
    parser.add_argument(
        "--inplane-augs",
        default="",
        help="comma-separated in-plane policies (inplane.py: never, always, auto) to try on every model; default: its own",
    )
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    if not (Path(configs.__file__).parent / f"{args.config}.py").is_file():
        raise ValueError(f"`--config` {args.config!r} is not a config of effgrot_jax.configs")
    config = importlib.import_module(f"effgrot_jax.configs.{args.config}").get_config()
    config.data.path = args.data
    paths = [m for m in args.models.split(",") if m]
    variants = [
        (estimate, policy)
        for estimate in [e for e in args.estimates.split(",") if e] or [None]
        for policy in [p for p in args.inplane_augs.split(",") if p] or [None]
    ]

    def variant(bundle, estimate, policy):
        bundle = bundle if estimate is None else bundle.with_estimate(estimate)
        return bundle if policy is None else bundle.with_inplane_aug(policy)

    loaded = [variant(b, *v) for b in map(common.load_checkpoint, paths) for v in variants]
    models = [m + "".join(f" ({x})" for x in v if x is not None) for m in paths for v in variants]
    refs = tuple(config.eval.refs)
    objects = val_objects(train.data_paths(config), args.max_objects, max(refs))
    val_sets, rows, results = {}, [], {}  # one validation set per image encoder (a segmenter changes the latents)
    for name, model in zip(models, loaded):
        key = (model.image_encoder.fingerprint, model.query_encoder.fingerprint, model.crop_size)
        if key not in val_sets:
            val_sets[key] = train.detector_val_set(
                objects, model.image_encoder, model.crop_size, config.eval, config.seed, model.query_encoder
            )
        results[name] = train.validate(model, val_sets[key], refs)

    def cell(name, prefix=""):
        if f"val/{prefix}acc15@{refs[0]}" not in results[name]:
            return "-"
        return " / ".join(f"{results[name][f'val/{prefix}acc15@{k}']:.1f}" for k in refs)

    retrieval = any(cell(name, "retrieval_") != "-" for name in models)
    for name in models:  # the oracle per row: rolled references change it
        rows.append(
            [f"`{name}`", cell(name), *([cell(name, "retrieval_")] if retrieval else []), cell(name, "oracle_")]
        )
    body = (
        f"{len(objects)} held-out objects of `{args.data}`, on the photos `{config.eval.photos or 'train'}`, "
        f"query boxes jittered by up to "
        f"{config.eval.query_jitter:.0%} (seed {config.seed}).\n\n"
        + common.markdown_table(
            [
                "model",
                f"val Acc@15 (K={'/'.join(map(str, refs))})",
                *(["retrieval head"] if retrieval else []),
                "oracle",
            ],
            rows,
        )
    )
    title = "Validation on detector views: does it order models as the test rows do?"
    common.write_section(args.results, NAME, title, body, common.command_line(NAME, argv))
    print(body)
    return results


if __name__ == "__main__":
    common.run_main(main)
