"""The whole job on an offline default: unseen objects in, rotations out, beside the oracle.

    python -m effgrot_jax.demo [--checkpoint DIR] [--out demo_out] [--objects 4] [--views 100]

1. Renders a few procedural objects with data_gen (test split only, a seed no training set uses).
2. Loads the trained model: ``--checkpoint``, else the default shipped in
   ``effgrot_jax/pretrained/general/`` (``predictor.DEFAULT_MODEL``); with neither, renders a
   small training set and trains a small model (``demo_train_config``) for ``--train-steps``
   steps (a few minutes on a CPU).
3. Evaluates (``effgrot_jax.protocol``: FPS references, the other views are queries), prints the
   accuracy table with the oracle and the latent nearest neighbour beside the model, and writes
   ``OUT/results.json`` and ``OUT/viewing_sphere.png`` (references, ground truth and predictions
   of the first object).
4. The same objects as a real user sees them: on photos never used in training, the queries cut
   with a detector-like box (shifted and scaled by up to 10%); the second table, and
   ``OUT/background_case.png``: query crops with the predicted axes (ground truth dashed), what
   the encoder saw of them (a model with a segmenter removes the background first), and the
   references the model attended to most.

The encoder weights (TAEF2 for the shipped and the fallback model) are found as
``effgrot_jax.encoders.resolve_weights`` does: ``$EFFGROT_WEIGHTS_DIR``, the user cache, ...
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import ml_collections
import numpy as np

from data_gen import job
from effgrot_jax import augment, datasets, encoders, photos, predictor, protocol, train, viz
from effgrot_jax.configs import tiny
from effgrot_jax.validation import parse_counts

PRETRAINED = predictor.DEFAULT_MODEL
DEMO_SEED = 20260611  # test objects: geometry follows the seed, so these differ from any seed-0 training set
QUERY_JITTER = 0.1
TRAIN_SEED = 0


def demo_train_config(data_path, steps: int) -> ml_collections.ConfigDict:
    """The fallback when no model is shipped: the tiny config, widened a little, on TAEF2 latents."""
    config = tiny.get_config()
    config.model.update(embed_dim=128, depth=4, num_heads=4, mlp_ratio=2.0)
    config.train.update(num_steps=steps, batch_objects=8, num_queries=16, num_refs=(8, 16, 32))
    config.optimizer.update(lr=1e-3, warmup_steps=min(100, steps // 10), end_lr=1e-5, weight_decay=0.01)
    config.encoder.update(name="taef2", random_init=False)
    config.checkpoint.update(every_steps=steps, keep=1)
    config.eval.update(every_steps=steps, refs=(16, 32), max_objects=4)
    config.log.every_steps = max(1, steps // 20)
    config.data.path = str(data_path)
    return config


def render(out_dir: Path, num_objects: int, views: int, size: int, seed: int, split: str) -> Path:
    """Procedural objects of one split (data_gen format) in ``out_dir``; resumes a partial render."""
    fractions = {"train": (1.0, 0.0, 0.0), "test": (0.0, 0.0, 1.0)}[split]
    # Version 1 objects (textured primitives): the kind the README's test tables use; version 2 has
    # plain symmetric objects (cans, rounded boxes) whose rotation no single view decides.
    settings = job.Settings(
        size=size, views=views, procedural=num_objects, split_fractions=fractions, procedural_version=1
    )
    manifest = job.run(settings, seed, out_dir, progress=True)
    if not manifest["objects"]:
        raise RuntimeError(f"data_gen rendered no objects into {out_dir}: {manifest['failed'][:1]}")
    return out_dir


def find_checkpoint(explicit: str | None) -> Path | None:
    """``--checkpoint`` if given (must exist), else the shipped model if there is one."""
    if explicit:
        if not Path(explicit).exists():
            raise ValueError(f"`--checkpoint` {explicit} does not exist")
        return Path(explicit)
    return PRETRAINED if PRETRAINED.is_dir() and any(PRETRAINED.iterdir()) else None


def train_fallback(out: Path, steps: int) -> Path:
    """Renders a training set and trains the demo config in ``out/run``; returns the workdir."""
    config = demo_train_config(out / "train_renders", steps)
    encoders.resolve_weights(config.encoder.name)  # fail before rendering and training, not after
    render(out / "train_renders", num_objects=64, views=48, size=32, seed=TRAIN_SEED, split="train")
    workdir = out / "run"
    print(f"no trained model shipped: training a small one for {steps} steps in {workdir}", file=sys.stderr)
    train.train_and_evaluate(config, workdir)
    return workdir


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=None, help="training workdir or checkpoint folder (default: shipped)")
    parser.add_argument("--out", default="demo_out", help="output folder")
    parser.add_argument("--objects", type=int, default=4, help="unseen objects to render")
    parser.add_argument("--views", type=int, default=100, help="views per unseen object")
    parser.add_argument("--refs", default="16,32,64", help="comma-separated reference counts")
    parser.add_argument("--train-steps", type=int, default=1500, help="fallback training steps")
    return parser.parse_args(argv)


def run(args: argparse.Namespace) -> dict:
    refs_list = parse_counts(args.refs, "--refs")
    if args.views <= max(refs_list):
        raise ValueError(f"`--views` ({args.views}) must exceed the largest reference count ({max(refs_list)})")
    if args.objects < 1:
        raise ValueError(f"`--objects` must be >= 1, got {args.objects}")
    out = Path(args.out)
    found = find_checkpoint(args.checkpoint) or train_fallback(out, args.train_steps)
    trained = predictor.load(found)
    size = trained.crop_size
    test_dir = render(out / f"test_renders_{size}px_{args.views}v", args.objects, args.views, size, DEMO_SEED, "test")
    objects = datasets.load("renders", test_dir, split="test", crop_size=size)
    print(
        f"model: {found} (step {trained.step}, encoder {trained.encoder_name}); {len(objects)} unseen objects",
        file=sys.stderr,
    )
    k = refs_list[len(refs_list) // 2]
    shown = {}
    results = {
        "checkpoint": str(found),
        "data": str(test_dir),
        "format": "renders",
        "split": "test",
        **protocol.evaluate_objects(
            trained, objects, refs_list, progress=True, on_predictions=keep_first(objects, k, shown)
        ),
    }
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(protocol.format_table(results))

    errors = np.asarray(protocol.angular_errors_deg(shown["model"], shown["query_rotations"]))
    figure = viz.plot_viewing_sphere(
        shown["ref_rotations"],
        shown["query_rotations"],
        shown["model"],
        out / "viewing_sphere.png",
        title=f"{objects[0].name}: {k} references, model Acc@15 {100 * np.mean(errors < 15):.0f}%",
    )
    background = background_case(trained, objects, refs_list, k, out)
    results["photo_backgrounds"] = background
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {out / 'results.json'}, {figure} and {out / 'background_case.png'}", file=sys.stderr)
    return results


def keep_first(objects, k: int, kept: dict):
    """An ``on_predictions`` callback for :func:`protocol.evaluate_objects` that fills ``kept`` with the
    first object's predictions at ``k`` references."""
    first = protocol.pool_and_queries(objects[0])[0]

    def keep(name, refs, predictions):
        if name == first and refs == k:
            kept.update(predictions)

    return keep


def background_case(trained, objects, refs_list, k: int, out: Path) -> dict:
    """Step 4 of the module docstring: the table on photo backgrounds and the picture to check."""
    on_photos = augment.detector_views(objects, photos.photo_dir("test"), QUERY_JITTER, seed=0)
    kept = {}
    results = protocol.evaluate_objects(trained, on_photos, refs_list, on_predictions=keep_first(on_photos, k, kept))
    print(f"\non photos never seen in training, query crops jittered by up to {QUERY_JITTER:.0%}:")
    print(protocol.format_table(results))
    obj = on_photos[0]
    ref_idx, query_idx = protocol.split_references(obj.rotations, k)
    ref_crops, _ = trained.reference_views(obj.images[ref_idx], obj.rotations[ref_idx])
    shown_idx = query_idx[:: max(1, len(query_idx) // 4)][:4]
    predicted, attention = trained.predict(kept["onboarded"], obj.query_images[shown_idx], return_attention=True)
    seen = trained.encoder_input(obj.query_images[shown_idx], queries=True) if trained.segmenter is not None else None
    shown = [
        dict(
            crop=obj.query_images[i],
            R=np.asarray(r),
            attention=np.asarray(a),
            gt=obj.rotations[i],
            name=f"{obj.name} view {i}",
            trusted=True,
            **({} if seen is None else {"seen": seen[j]}),
        )
        for j, (i, r, a) in enumerate(zip(shown_idx, predicted, attention))
    ]
    viz.plot_prediction_check(shown, ref_crops, out / "background_case.png")
    return results


def main(argv=None) -> dict:
    try:
        return run(parse_args(argv))
    except (ValueError, encoders.WeightsNotFoundError) as error:
        sys.exit(f"error: {error}")


if __name__ == "__main__":
    main()
