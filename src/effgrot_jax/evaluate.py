"""Evaluation: rotation accuracy of a trained model on unseen objects, beside two baselines.

    python -m effgrot_jax.evaluate --checkpoint runs/cpu --data data/renders --refs 16,32,64 \
        --out results.json [--split test] [--inplane-aug]
    python -m effgrot_jax.evaluate --checkpoint DIR --format bop --data /data/lm \
        [--bop-ref-split train] [--bop-query-split test] [--detections dets.json] [--objects 1,5]
    python -m effgrot_jax.evaluate --checkpoint DIR --format co3d --data /data/co3d --category apple,bench

Protocol. Per object and number of references K: the references are chosen by farthest-point
sampling over the views' rotations (deterministic, starting at view 0) and every view that is not
a reference is a query. Objects with a separate query set (BOP: references from the train split,
queries from the test split) take the K references from their reference pool by FPS and every
query view. ``--inplane-aug`` (paper 4.1) adds to every reference its in-plane rotations by
``INPLANE_ANGLES_DEG`` (image rotated about the crop centre, rotation rolled to match), so K
references become ``K * len(INPLANE_ANGLES_DEG)`` (the angle 0 is the reference itself).

Methods, all given the same references: ``model`` (the network), ``oracle`` (copies the rotation
of the reference nearest in rotation to the ground truth: the upper bound of template matching),
``latent_nn`` (copies the rotation of the reference whose standardised latent is nearest in L2).

Metrics (angular error = geodesic distance to the ground truth in degrees): ``acc5``, ``acc10``,
``acc15`` (percent of queries with error strictly below 5, 10, 15 degrees), ``mean_err``,
``median_err`` (degrees). Per object over its queries; the top-level numbers are the averages
of the per-object numbers (every object weighs the same).

results.json::

    {
      "checkpoint": str,            # the --checkpoint path
      "data": str,                  # the --data path
      "format": "renders" | "bop" | "co3d",
      "split": str,                 # renders: the split evaluated; bop: the query split
      "encoder": str,               # encoder name
      "inplane_aug": bool,
      "objects": int,               # number of objects evaluated
      "refs": {
        "16": {                     # one entry per K in --refs
          "model":     {"acc5", "acc10", "acc15", "mean_err", "median_err"},   # object averages
          "oracle":    {...same keys...},
          "latent_nn": {...same keys...},
          "per_object": {"<name>": {"queries": int, "model": {...}, "oracle": {...}, "latent_nn": {...}}}
        },
        ...
      }
    }

Python: :func:`evaluate_objects` gives the ``objects``/``encoder``/``refs`` part;
:func:`per_query_errors` the raw per-query errors (for accuracy-vs-threshold curves).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import NamedTuple, Sequence

import cv2
import jax
import numpy as np

from effgrot_jax import baselines, model, rotations

METHODS = ("model", "oracle", "latent_nn")
METRICS = ("acc5", "acc10", "acc15", "mean_err", "median_err")
INPLANE_ANGLES_DEG = (-40.0, -20.0, 0.0, 20.0, 40.0)
FORMATS = ("renders", "bop", "co3d")
QUERY_BATCH = 64


class EvalObject(NamedTuple):
    """An object whose queries are separate from its reference pool (e.g. BOP train/test)."""

    name: str
    references: object  # ObjectViews: the pool the K references are chosen from by FPS
    queries: object  # ObjectViews: every view is a query


# ----------------------------------------------------------------------------- metrics


def metrics(errors_deg) -> dict:
    """Acc@5/10/15 (percent) and mean/median error (degrees) of per-query errors (Q,)."""
    errors_deg = np.asarray(errors_deg, np.float64)
    if errors_deg.ndim != 1 or errors_deg.size == 0:
        raise ValueError(f"`errors_deg` must be a non-empty 1-D array, got shape {errors_deg.shape}")
    return {
        "acc5": rotations.accuracy_at(errors_deg, 5.0),
        "acc10": rotations.accuracy_at(errors_deg, 10.0),
        "acc15": rotations.accuracy_at(errors_deg, 15.0),
        "mean_err": float(np.mean(errors_deg)),
        "median_err": float(np.median(errors_deg)),
    }


def average_metrics(per_object: Sequence[dict]) -> dict:
    """Average of per-object metric dicts, key by key."""
    return {key: float(np.mean([m[key] for m in per_object])) for key in METRICS}


# ----------------------------------------------------------------------------- references


def split_references(rotations_: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """FPS reference indices (k,) over rotations (V, 3, 3), and the query indices (V - k,) in order."""
    ref_idx = rotations.farthest_point_sampling(np.asarray(rotations_), k, start=0)
    query_idx = np.setdiff1d(np.arange(len(rotations_)), ref_idx)
    return ref_idx, query_idx


def rotate_inplane(images: np.ndarray, rotations_: np.ndarray, angle_deg: float):
    """Rolls views in-plane: images (V, S, S, 3) rotated by ``angle_deg`` about the crop centre
    (OpenCV's sense: positive is counter-clockwise on screen), rotations (V, 3, 3) to match.

    With image axes x right, y down, OpenCV's counter-clockwise turn by ``a`` moves image point
    offsets by the 2D rotation of ``-a``, which a camera roll ``inplane_rotation(-a) @ R`` gives.
    """
    images = np.asarray(images)
    size = images.shape[1]
    centre = ((size - 1) / 2.0, (size - 1) / 2.0)
    affine = cv2.getRotationMatrix2D(centre, float(angle_deg), 1.0)
    rotated = np.stack(
        [cv2.warpAffine(im, affine, (size, size), flags=cv2.INTER_LINEAR, borderValue=0) for im in images]
    )
    roll = np.asarray(rotations.inplane_rotation(np.deg2rad(-angle_deg)), np.float32)
    return rotated, (roll @ np.asarray(rotations_, np.float32)).astype(np.float32)


def augment_inplane(images: np.ndarray, rotations_: np.ndarray, angles_deg=INPLANE_ANGLES_DEG):
    """All in-plane rolls of the views: (V, S, S, 3), (V, 3, 3) -> (A * V, ...), angle-major."""
    rolled = [rotate_inplane(images, rotations_, a) for a in angles_deg]
    return np.concatenate([r[0] for r in rolled]), np.concatenate([r[1] for r in rolled])


# ----------------------------------------------------------------------------- encoding, prediction


def encode_images(encoder, images: np.ndarray, crop_size: int, batch_size: int = 64) -> np.ndarray:
    """Latents (N, c/8, c/8, C) of uint8 views (N, S, S, 3), resized to ``crop_size`` = c and
    encoded in fixed-size batches exactly as training encodes its views (``latent_cache``)."""
    from effgrot_jax import latent_cache

    prepared = latent_cache.prepare_views(np.asarray(images), None, crop_size, None, 1, None)[:, 0]
    return latent_cache.make_batched_encode(encoder, batch_size)(prepared)


angular_errors_deg = jax.jit(rotations.geodesic_angle_deg)  # (..., 3, 3) x (..., 3, 3) -> (...) degrees


@jax.jit
def _oracle(ref_rotations, query_rotations):
    return baselines.nearest_reference_oracle(ref_rotations, query_rotations)[0]


@jax.jit
def _latent_nn(ref_latents, ref_rotations, query_latents, mean, std):
    return baselines.latent_nearest_neighbour(ref_latents, ref_rotations, query_latents, mean, std)[0]


_onboard = jax.jit(model.onboard, static_argnums=0)
_predict = jax.jit(model.predict, static_argnums=(0, 4))


def _model_predictions(net, variables, ref_latents, ref_rotations, query_latents) -> np.ndarray:
    """Model rotations (Q, 3, 3). Queries go in chunks of QUERY_BATCH; under query isolation a
    query's prediction ignores the others, so the last chunk is padded to keep one shape."""
    refs = _onboard(net, variables, ref_latents, ref_rotations)
    pad = net.attention == "query_isolation"
    out = []
    for start in range(0, len(query_latents), QUERY_BATCH):
        chunk = query_latents[start : start + QUERY_BATCH]
        n = len(chunk)
        if pad and n < QUERY_BATCH:
            chunk = np.concatenate([chunk, np.repeat(chunk[:1], QUERY_BATCH - n, axis=0)])
        out.append(np.asarray(_predict(net, variables, refs, chunk, False))[:n])
    return np.concatenate(out)


# ----------------------------------------------------------------------------- evaluation


def _pool_and_queries(obj):
    """(name, pool ObjectViews, queries ObjectViews | None) of an ObjectViews or EvalObject."""
    if isinstance(obj, EvalObject):
        return obj.name, obj.references, obj.queries
    return obj.name, obj, None


def check_inputs(trained, encoder, objects, refs_list) -> list[int]:
    """Raises ValueError on anything that would fail mid-run; returns the sorted K values."""
    refs_list = sorted({int(k) for k in refs_list})
    if not refs_list or refs_list[0] < 1:
        raise ValueError(f"`refs_list` must hold positive reference counts, got {refs_list}")
    if not objects:
        raise ValueError("`objects` is empty: nothing to evaluate")
    expected = getattr(trained, "encoder_fingerprint", None)
    if expected is not None and encoder.fingerprint != expected:
        raise ValueError(
            f"encoder mismatch: the checkpoint was trained with encoder {trained.encoder_name!r} "
            f"(fingerprint {expected}), but the given encoder {encoder.name!r} has fingerprint {encoder.fingerprint}"
        )
    in_features = trained.variables["params"]["latent_proj"]["kernel"].shape[0]
    channels = trained.variables["latent_stats"]["mean"].shape[0]
    size = crop_size_of(trained)
    latent_features = (size // 8) ** 2 * encoder.latent_channels
    if encoder.latent_channels != channels or latent_features != in_features:
        raise ValueError(
            f"{size}x{size} crops through encoder {encoder.name!r} give latents of {latent_features} features "
            f"({encoder.latent_channels} channels), but the model expects {in_features} ({channels} channels): "
            "use the encoder and crop size it was trained with"
        )
    for obj in objects:
        name, pool, queries = _pool_and_queries(obj)
        if pool.images.ndim != 4 or pool.images.shape[1] != pool.images.shape[2]:
            raise ValueError(f"object {name!r}: images must be square crops (V, S, S, 3), got {pool.images.shape}")
        if queries is not None and queries.images.shape[1:] != pool.images.shape[1:]:
            raise ValueError(f"object {name!r}: query crops {queries.images.shape[1:]} differ from references {pool.images.shape[1:]}")
        needed = refs_list[-1] + (1 if queries is None else 0)
        if len(pool.rotations) < needed:
            raise ValueError(
                f"object {name!r} has {len(pool.rotations)} views, fewer than the {needed} needed for "
                f"{refs_list[-1]} references" + (" plus one query" if queries is None else "")
            )
        if queries is not None and len(queries.rotations) == 0:
            raise ValueError(f"object {name!r} has no query views")
    return refs_list


def object_predictions(trained, encoder, obj, k: int, inplane_aug: bool = False, latents=None) -> dict:
    """Every method's predictions for one object with ``k`` references.

    ``obj``: ``ObjectViews`` or :class:`EvalObject`; ``latents``: its precomputed
    ``(pool latents, query latents or None)`` (encoded here when None). Returns
    ``{"ref_rotations" (K', 3, 3), "query_rotations" (Q, 3, 3), "model", "oracle", "latent_nn" (Q, 3, 3)}``
    with K' = k, or ``k * len(INPLANE_ANGLES_DEG)`` with ``inplane_aug``.
    """
    _, pool, queries = _pool_and_queries(obj)
    size = crop_size_of(trained)
    if latents is None:
        latents = (encode_images(encoder, pool.images, size),
                   None if queries is None else encode_images(encoder, queries.images, size))
    pool_latents, query_latents = latents
    if queries is None:
        ref_idx, query_idx = split_references(pool.rotations, k)
        query_latents, query_rotations = pool_latents[query_idx], pool.rotations[query_idx]
    else:
        ref_idx = rotations.farthest_point_sampling(pool.rotations, k, start=0)
        query_rotations = queries.rotations
    ref_latents, ref_rotations = pool_latents[ref_idx], np.asarray(pool.rotations[ref_idx], np.float32)
    if inplane_aug:
        ref_images, ref_rotations = augment_inplane(pool.images[ref_idx], ref_rotations)
        ref_latents = encode_images(encoder, ref_images, size)
    query_rotations = np.asarray(query_rotations, np.float32)
    stats = trained.variables["latent_stats"]
    return {
        "ref_rotations": ref_rotations,
        "query_rotations": query_rotations,
        "model": _model_predictions(trained.net, trained.variables, ref_latents, ref_rotations, query_latents),
        "oracle": np.asarray(_oracle(ref_rotations, query_rotations)),
        "latent_nn": np.asarray(_latent_nn(ref_latents, ref_rotations, query_latents, stats["mean"], stats["std"])),
    }


def per_query_errors(trained, encoder, objects, refs_list, inplane_aug: bool = False, progress: bool = False) -> dict:
    """Angular errors (degrees) of every query: ``{K: {object name: {method: (Q,) float64}}}``.

    ``trained`` needs ``net`` and ``variables`` (a ``checkpoint.Trained``); ``encoder`` an
    ``encoders.Encoder``; ``objects`` a sequence of ``ObjectViews`` (references by FPS, the other
    views are queries) or :class:`EvalObject` (separate reference pool and queries).
    """
    refs_list = check_inputs(trained, encoder, objects, refs_list)
    errors = {k: {} for k in refs_list}
    size = crop_size_of(trained)
    for number, obj in enumerate(objects):
        name, pool, queries = _pool_and_queries(obj)
        latents = (encode_images(encoder, pool.images, size),
                   None if queries is None else encode_images(encoder, queries.images, size))
        for k in refs_list:
            out = object_predictions(trained, encoder, obj, k, inplane_aug, latents)
            errors[k][name] = {m: np.asarray(angular_errors_deg(out[m], out["query_rotations"]), np.float64) for m in METHODS}
        if progress:
            print(f"  [{number + 1}/{len(objects)}] {name}", file=sys.stderr, flush=True)
    return errors


def summarize(errors: dict) -> dict:
    """The ``refs`` part of results.json from :func:`per_query_errors` output."""
    refs = {}
    for k, by_object in errors.items():
        per_object = {
            name: {"queries": int(len(errs["model"])), **{m: metrics(errs[m]) for m in METHODS}}
            for name, errs in by_object.items()
        }
        refs[str(k)] = {
            **{m: average_metrics([o[m] for o in per_object.values()]) for m in METHODS},
            "per_object": per_object,
        }
    return refs


def evaluate_objects(trained, encoder, objects, refs_list, inplane_aug: bool = False, progress: bool = False) -> dict:
    """``{"encoder", "inplane_aug", "objects", "refs"}`` as in results.json (see the module docstring)."""
    errors = per_query_errors(trained, encoder, objects, refs_list, inplane_aug, progress)
    return {"encoder": encoder.name, "inplane_aug": bool(inplane_aug), "objects": len(objects), "refs": summarize(errors)}


def format_table(results: dict) -> str:
    """The object-averaged metrics of every K and method as a plain-text table."""
    header = f"{'refs':>5} {'method':<10}" + "".join(f"{m:>11}" for m in METRICS)
    lines = [header, "-" * len(header)]
    for k, entry in results["refs"].items():
        for method in METHODS:
            lines.append(f"{k:>5} {method:<10}" + "".join(f"{entry[method][m]:>11.2f}" for m in METRICS))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line


def crop_size_of(trained) -> int:
    """The crop size the checkpoint's model was trained on (from its config)."""
    return int(trained.config.data.crop_size)


def encoder_for(trained):
    """The encoder a checkpoint was trained with: the same random init, or the named weights
    (from the config's path where it still exists, else found as ``encoders.resolve_weights`` does)."""
    from effgrot_jax import encoders

    return encoders.from_config(trained.config.encoder, stale_path_ok=True)


def load_eval_objects(fmt: str, data: str, split: str, crop_size: int, args=None) -> list:
    """Objects of a data_gen folder (``renders``), a BOP dataset or a CO3D dataset; ``args``: the
    parsed command line (``--objects`` and the bop/co3d options; required for those formats)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown dataset format {fmt!r}; known: {', '.join(FORMATS)}")
    if args is None and fmt != "renders":
        raise ValueError(f"format {fmt!r} needs the command-line options `args` (or call datasets.{fmt} directly)")
    if not Path(data).is_dir():
        raise ValueError(f"`--data` {data!r} is not a directory")
    wanted = None if args is None or not args.objects else args.objects.split(",")
    if fmt == "renders":
        from effgrot_jax.datasets import renders

        dataset = renders.open_renders(data)
        names = dataset.object_names(split)
        if wanted:
            missing = sorted(set(wanted) - set(names))
            if missing:
                raise ValueError(f"`--objects`: {missing} not in split {split!r} of {data}")
            names = [n for n in names if n in wanted]
        if not names:
            raise ValueError(f"`--data` {data}: no objects in split {split!r}")
        return [dataset.load(n) for n in names]  # resized to crop_size when encoded, as in training
    if fmt == "bop":
        from effgrot_jax.datasets import bop

        obj_ids = None if wanted is None else [int(i) for i in wanted]
        return bop.load_bop_eval_objects(
            data, obj_ids=obj_ids, ref_split=args.bop_ref_split, query_split=args.bop_query_split,
            detections=args.detections, crop_size=crop_size, margin=args.margin,
        )
    from effgrot_jax.datasets import co3d

    if not args.category:
        raise ValueError("`--format co3d` needs `--category` (comma-separated CO3D categories)")
    objects = []
    for category in args.category.split(","):
        names = co3d.list_sequences(data, category)
        if wanted:
            names = [n for n in names if n in wanted]
        objects += [
            co3d.load_co3d_sequence(data, category, n, crop_size=crop_size, margin=args.margin, max_frames=args.max_frames)
            for n in names[: args.max_sequences]
        ]
    return objects


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="training workdir (latest checkpoint) or checkpoint folder")
    parser.add_argument("--data", required=True, help="data_gen folder, BOP dataset root, or CO3D root")
    parser.add_argument("--format", default="renders", help=f"one of {', '.join(FORMATS)}")
    parser.add_argument("--refs", default="16,32,64", help="comma-separated reference counts")
    parser.add_argument("--out", default="results.json")
    parser.add_argument("--split", default="test", help="renders: the split to evaluate")
    parser.add_argument("--inplane-aug", action="store_true", help="add in-plane rolled copies of every reference")
    parser.add_argument("--objects", default="", help="comma-separated object names (renders, co3d sequences) or BOP obj ids")
    parser.add_argument("--margin", type=float, default=0.1, help="bop/co3d: crop margin around the box")
    parser.add_argument("--bop-ref-split", default="train")
    parser.add_argument("--bop-query-split", default="test")
    parser.add_argument("--detections", default=None, help="bop: detections JSON for the query crops (default: GT boxes)")
    parser.add_argument("--category", default="", help="co3d: comma-separated categories")
    parser.add_argument("--max-frames", type=int, default=200, help="co3d: frames per sequence (evenly spaced)")
    parser.add_argument("--max-sequences", type=int, default=None, help="co3d: sequences per category")
    return parser.parse_args(argv)


def parse_refs(text: str) -> list[int]:
    try:
        refs = [int(k) for k in text.split(",") if k.strip()]
    except ValueError:
        raise ValueError(f"`--refs` must be comma-separated integers, got {text!r}") from None
    if not refs or min(refs) < 1:
        raise ValueError(f"`--refs` must hold positive integers, got {text!r}")
    return refs


def run(args: argparse.Namespace) -> dict:
    """The command: checks everything, evaluates, writes ``args.out``; ValueError on bad input."""
    from effgrot_jax import checkpoint

    refs_list = parse_refs(args.refs)
    if args.format not in FORMATS:
        raise ValueError(f"unknown dataset format {args.format!r}; known: {', '.join(FORMATS)}")
    if not Path(args.checkpoint).exists():
        raise ValueError(f"`--checkpoint` {args.checkpoint} does not exist")
    trained = checkpoint.load_trained(args.checkpoint)
    encoder = encoder_for(trained)
    objects = load_eval_objects(args.format, args.data, args.split, crop_size_of(trained), args)
    check_inputs(trained, encoder, objects, refs_list)
    print(f"evaluating {len(objects)} objects, refs {refs_list}, encoder {encoder.name}", file=sys.stderr)
    results = {
        "checkpoint": str(args.checkpoint),
        "data": str(args.data),
        "format": args.format,
        "split": args.split if args.format == "renders" else args.bop_query_split,
        **evaluate_objects(trained, encoder, objects, refs_list, args.inplane_aug, progress=True),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(format_table(results))
    print(f"wrote {args.out}", file=sys.stderr)
    return results


def main(argv=None) -> dict:
    try:
        return run(parse_args(argv))
    except ValueError as error:
        sys.exit(f"error: {error}")


if __name__ == "__main__":
    main()
