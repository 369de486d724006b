"""How well a model's segmenter finds the object on each test set: IoU with the true masks, and
the shares of the object it misses and of the background it keeps, on the views of
generalisation.py's photo rows (the references: test photos behind, the ground-truth box) and on
the same views on black.

    python experiments/segmenter_iou.py --checkpoint src/effgrot_jax/pretrained/general --max-objects 15

Where mask_ceiling.py says what a perfect segmenter would give, this says how far the model's own
is from one, per test set: on the procedural objects it was trained like, and on the real meshes.

``--segmenter-adapt-steps N`` measures onboarding's segmenter adaptation instead (own section): on each
object's K FPS references (and with ``--extra-views`` on all the test set's other renders, as
``onboard --mesh`` gives them to a model that adapts) the segmenter adapts N steps as ``Predictor.onboard``
adapts it, and it is scored beside the shipped one on the held-out views (generalisation.py's queries): on
black, and on photos as the query copies of the photo rows with the ground-truth box (their own photos;
the rows jitter the box, which the masks would have to follow). Adaptation cuts the references out by
their masks, so one adapted segmenter serves the photo rows with references on photos and on black alike.

    python experiments/segmenter_iou.py --checkpoint src/effgrot_jax/pretrained/general --max-objects 15 \
        --test-sets dev_meshes_tabletop --segmenter-adapt-steps 100 --extra-views
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import common
import generalisation
import numpy as np

from effgrot_jax import adapt, protocol, segmenter_objective

NAME = "segmenter_iou"
TEST_SETS = ("procedural_test", "procedural_sphere_test", generalisation.DEV_MESHES)
WORST = 3  # objects named per row
KEYS = ("iou", "missed", "kept")


def mask_errors(probabilities: np.ndarray, masks: np.ndarray) -> dict:
    """Foreground probabilities and true masks (V, S, S) -> mean IoU (at 0.5, as training validates),
    the share of the true object area predicted background (missed) and of it in background
    predicted foreground (kept), pooled over the views."""
    predicted, truth = probabilities > 0.5, masks > 0.5
    area = max(int(truth.sum()), 1)
    return {
        "iou": segmenter_objective.iou(probabilities, masks),
        "missed": float((~predicted & truth).sum() / area),
        "kept": float((predicted & ~truth).sum() / area),
    }


def mean_errors(per_object: dict) -> dict:
    return {key: float(np.mean([e[key] for e in per_object.values()])) for key in KEYS}


def adaptation_rows(predictor, objects, on_photos, extra_views: dict | None, k: int) -> dict:
    """``{background: {"shipped", "adapted"}: {"mean", "per_object"}}``: the segmenter as shipped and
    adapted on each object's K FPS references (and its ``extra_views``), both scored on the object's
    held-out views on black and on photos."""
    queries_on = {"black": [o.images for o in objects], "photos": [s.query_images for s in on_photos]}
    scores = {background: {"shipped": {}, "adapted": {}} for background in queries_on}
    for number, obj in enumerate(objects):
        ref_idx, query_idx = protocol.split_references(obj.rotations, k)
        images, masks = obj.images[ref_idx], obj.masks[ref_idx]
        if extra_views is not None:
            extra = extra_views[obj.name]
            images, masks = np.concatenate([images, extra.images]), np.concatenate([masks, extra.masks])
        segmenter, _ = adapt.adapt_segmenter(predictor.segmenter, images, masks, predictor.segmenter_adapt_config)
        models = {"shipped": predictor, "adapted": predictor.with_segmenter(segmenter)}
        for background, queries in queries_on.items():
            for which, model in models.items():
                foreground = model.foreground(queries[number][query_idx])
                scores[background][which][obj.name] = mask_errors(foreground, obj.masks[query_idx])
            ious = [f"{scores[background][which][obj.name]['iou']:.3f}" for which in models]
            print(f"  {background}: {obj.name} IoU {' -> '.join(ious)}", file=sys.stderr, flush=True)
    return {
        background: {which: {"mean": mean_errors(found), "per_object": found} for which, found in row.items()}
        for background, row in scores.items()
    }


def worst_named(per_object: dict, before: dict | None = None) -> str:
    """The :data:`WORST` objects of lowest IoU, each with its IoU (``before``'s -> its own where given)."""
    worst = sorted(per_object, key=lambda n: per_object[n]["iou"])[:WORST]
    ious = {n: f"{per_object[n]['iou']:.3f}" for n in worst}
    if before is not None:
        ious = {n: f"{before[n]['iou']:.3f} -> {iou}" for n, iou in ious.items()}
    return ", ".join(f"{n} ({iou})" for n, iou in ious.items())


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a model folder with a segmenter")
    parser.add_argument("--data-root", default=str(generalisation.DEFAULT_ROOT), help="folder holding the test sets")
    parser.add_argument("--max-objects", type=int, default=None, help="first N objects of every test set")
    parser.add_argument("--seed", type=int, default=0, help="the photo crops follow it (generalisation.py's default)")
    parser.add_argument("--test-sets", default=",".join(TEST_SETS), help="comma-separated, of " + ", ".join(TEST_SETS))
    parser.add_argument(
        "--segmenter-adapt-steps", type=int, default=0, help="measure the segmenter adapted N steps per object instead"
    )
    parser.add_argument(
        "--refs", type=int, default=None, help="with --segmenter-adapt-steps: the K FPS references (default 64)"
    )
    parser.add_argument(
        "--extra-views",
        action="store_true",
        help="with --segmenter-adapt-steps: also adapt on all the test set's other renders (generalisation.EXTRA_VIEWS)",
    )
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    test_sets = [name.strip() for name in args.test_sets.split(",")]
    unknown = sorted(set(test_sets) - set(TEST_SETS))
    if unknown or len(set(test_sets)) < len(test_sets):
        raise ValueError(f"`--test-sets` {args.test_sets!r}: each once, of {', '.join(TEST_SETS)}")
    if args.segmenter_adapt_steps < 0:
        raise ValueError(f"`--segmenter-adapt-steps` must be >= 0, got {args.segmenter_adapt_steps}")
    if not args.segmenter_adapt_steps and (args.extra_views or args.refs is not None):
        raise ValueError(
            "`--refs` and `--extra-views` say what the segmenter adapts on: give --segmenter-adapt-steps N"
        )
    predictor = common.load_checkpoint(args.checkpoint)
    if predictor.segmenter is None:
        raise ValueError(f"`--checkpoint` {args.checkpoint} has no segmenter to measure")
    shown = shown_test_sets(args, predictor, test_sets)
    if args.segmenter_adapt_steps:
        return adapted_main(args, argv, predictor, shown)
    rows, results = [], {}
    for name, objects, on_photos in shown:
        print(f"== {name}", file=sys.stderr)
        for background, views in (("black", objects), ("photos", on_photos)):
            per_object = {o.name: mask_errors(predictor.foreground(v.images), o.masks) for o, v in zip(objects, views)}
            mean = mean_errors(per_object)
            results[f"{name}, {background}"] = {"mean": mean, "per_object": per_object}
            rows.append(
                [name, background, len(objects), f"{mean['iou']:.3f}", f"{100 * mean['missed']:.1f}",
                 f"{100 * mean['kept']:.1f}", worst_named(per_object)]
            )  # fmt: skip
    body = (
        f"Checkpoint `{args.checkpoint}`; every view of each object (the references of generalisation.py's rows: "
        f"the ground-truth box), on black and on test photos (seed {args.seed}). IoU of the foreground "
        "(probability > 0.5) with the true mask, mean over views and objects; missed: the share of the object's "
        "area predicted background; kept: background predicted foreground, as a share of the object's area.\n\n"
        + common.markdown_table(
            ["test set", "background", "objects", "IoU", "missed (%)", "kept (%)", f"worst {WORST} objects (IoU)"], rows
        )
    )
    title = "The segmenter against the true masks, per test set"
    common.write_section(args.results, NAME, title, body, common.command_line(NAME, argv))
    print(body)
    return results


def shown_test_sets(args, predictor, test_sets) -> list:
    """Each test set's ``(name, objects on black, the same on test photos)``, rendered first if missing."""
    root = Path(args.data_root).expanduser()
    out = []
    for name in test_sets:
        folder = generalisation.ensure_test_set(root, name)
        objects = common.load_test_objects(str(folder), "test", predictor.crop_size, args.max_objects)
        out.append((name, objects, generalisation.condition_objects(objects, True, 0.0, args.seed)))
    return out


def adapted_main(args, argv, predictor, shown) -> dict:
    """main with --segmenter-adapt-steps: the shipped and adapted segmenters on the held-out views."""
    predictor = predictor.with_segmenter_adapt_steps(args.segmenter_adapt_steps)
    k = 64 if args.refs is None else args.refs
    root = Path(args.data_root).expanduser()
    renders = {}
    for name, objects, _ in shown:  # every check before any adaptation
        fewest = min(len(o.rotations) for o in objects)
        if not 1 <= k < fewest:
            raise ValueError(f"`--refs` {k}: must be >= 1 and leave views to score ({name} has objects of {fewest})")
        if args.extra_views:
            folder = generalisation.ensure_test_set(root, generalisation.EXTRA_VIEWS[name])
            renders[name] = generalisation.other_renders(folder, objects, predictor.crop_size, None)
    rows, results = [], {}
    for name, objects, on_photos in shown:
        print(f"== {name}", file=sys.stderr)
        for background, row in adaptation_rows(predictor, objects, on_photos, renders.get(name), k).items():
            results[f"{name}, {background}"] = row
            shipped, adapted = row["shipped"], row["adapted"]
            rows.append(
                [name, background, len(objects), f"{shipped['mean']['iou']:.3f}", f"{adapted['mean']['iou']:.3f}",
                 f"{100 * adapted['mean']['missed']:.1f}", f"{100 * adapted['mean']['kept']:.1f}",
                 worst_named(adapted["per_object"], shipped["per_object"])]
            )  # fmt: skip
    on_what = f"its K = {k} FPS references" + (" and the test set's other renders of it" if args.extra_views else "")
    body = (
        f"Checkpoint `{args.checkpoint}`; each object's segmenter adapted {args.segmenter_adapt_steps} steps on "
        f"{on_what} (cut out by their masks, so their background does not matter), as `Predictor.onboard` adapts it, "
        "and scored beside the shipped one on the object's held-out views (generalisation.py's queries; photos: "
        f"their query copies on test photos with the ground-truth box, seed {args.seed}). IoU at probability 0.5, "
        "mean over views and objects; missed and kept as in the segmenter's own section, of the adapted one.\n\n"
        + common.markdown_table(
            [
                "test set",
                "background",
                "objects",
                "IoU shipped",
                "IoU adapted",
                "missed (%)",
                "kept (%)",
                f"worst {WORST} objects adapted (IoU shipped -> adapted)",
            ],
            rows,
        )
    )
    section = f"{NAME}_adapt_{args.segmenter_adapt_steps}" + ("_extra_views" if args.extra_views else "")
    title = f"The segmenter adapted {args.segmenter_adapt_steps} steps per object against the true masks"
    title += ", on its references and other renders" if args.extra_views else ", on its references"
    common.write_section(args.results, section, title, body, common.command_line(NAME, argv))
    print(body)
    return results


if __name__ == "__main__":
    common.run_main(main)
