"""How well a model's segmenter finds the object on each test set: IoU with the true masks, and
the shares of the object it misses and of the background it keeps, on the views of
generalisation.py's photo rows (the references: test photos behind, the ground-truth box) and on
the same views on black.

    python experiments/segmenter_iou.py --checkpoint src/effgrot_jax/pretrained/general --max-objects 15

Where mask_ceiling.py says what a perfect segmenter would give, this says how far the model's own
is from one, per test set: on the procedural objects it was trained like, and on the real meshes.

``--segmenter-adapt-steps N`` measures onboarding's segmenter adaptation instead (own section): on each
object's K FPS references (and with ``--extra-views`` on the test set's other renders,
as ``onboard --mesh`` does) the segmenter adapts N steps as ``Predictor.onboard`` adapts it, and it is
scored beside the shipped one on the held-out views (the queries, ground-truth box), on black and on
photos. Adaptation cuts the references out by their masks, so one adapted segmenter serves the photo
rows with references on photos and on black alike.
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
    held-out views on black and on photos. Adaptation cuts the references out by their masks, so it is
    the same whatever background they were shown on."""
    queries_on = {"black": [o.images for o in objects], "photos": [s.query_images for s in on_photos]}
    scores = {background: ({}, {}) for background in queries_on}  # (shipped, adapted) per object
    for number, obj in enumerate(objects):
        ref_idx, query_idx = protocol.split_references(obj.rotations, k)
        images, masks = obj.images[ref_idx], obj.masks[ref_idx]
        if extra_views is not None:
            extra = extra_views[obj.name]
            images, masks = np.concatenate([images, extra.images]), np.concatenate([masks, extra.masks])
        segmenter, _ = adapt.adapt_segmenter(predictor.segmenter, images, masks, predictor.segmenter_adapt_config)
        adapted, truth = predictor.with_segmenter(segmenter), obj.masks[query_idx]
        for background, queries in queries_on.items():
            shipped_errors, adapted_errors = scores[background]
            shipped_errors[obj.name] = mask_errors(predictor.foreground(queries[number][query_idx]), truth)
            adapted_errors[obj.name] = mask_errors(adapted.foreground(queries[number][query_idx]), truth)
            print(f"  {background}: {obj.name} IoU {shipped_errors[obj.name]['iou']:.3f} -> "
                  f"{adapted_errors[obj.name]['iou']:.3f}", file=sys.stderr, flush=True)  # fmt: skip
    return {
        background: {
            "shipped": {"mean": mean_errors(shipped), "per_object": shipped},
            "adapted": {"mean": mean_errors(adapted), "per_object": adapted},
        }
        for background, (shipped, adapted) in scores.items()
    }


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
    parser.add_argument("--refs", type=int, default=64, help="with --segmenter-adapt-steps: the K references")
    parser.add_argument(
        "--extra-views", action="store_true", help="with --segmenter-adapt-steps: also adapt on the other renders"
    )
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    test_sets = [name.strip() for name in args.test_sets.split(",")]
    unknown = sorted(set(test_sets) - set(TEST_SETS))
    if unknown:
        raise ValueError(f"`--test-sets`: unknown {unknown}; choose from {', '.join(TEST_SETS)}")
    if args.segmenter_adapt_steps < 0 or args.refs < 1:
        raise ValueError("`--segmenter-adapt-steps` must be >= 0 and `--refs` >= 1")
    if args.extra_views and not args.segmenter_adapt_steps:
        raise ValueError("`--extra-views` are views to adapt the segmenter on: give --segmenter-adapt-steps N")
    predictor = common.load_checkpoint(args.checkpoint)
    if predictor.segmenter is None:
        raise ValueError(f"`--checkpoint` {args.checkpoint} has no segmenter to measure")
    if args.segmenter_adapt_steps:
        return adapted_main(args, argv, predictor, test_sets)
    rows, results = [], {}
    for name, objects, on_photos in shown_test_sets(args, predictor, test_sets):
        for background, shown in (("black", objects), ("photos", on_photos)):
            per_object = {o.name: mask_errors(predictor.foreground(s.images), o.masks) for o, s in zip(objects, shown)}
            mean = mean_errors(per_object)
            worst = sorted(per_object, key=lambda n: per_object[n]["iou"])[:WORST]
            results[f"{name}, {background}"] = {"mean": mean, "per_object": per_object}
            rows.append(
                [name, background, len(objects), f"{mean['iou']:.3f}", f"{100 * mean['missed']:.1f}",
                 f"{100 * mean['kept']:.1f}", ", ".join(f"{n} ({per_object[n]['iou']:.3f})" for n in worst)]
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


def shown_test_sets(args, predictor, test_sets):
    """Each test set's name, objects on black and the same on test photos (rendered first if missing)."""
    root = Path(args.data_root).expanduser()
    for name in test_sets:
        folder = generalisation.ensure_test_set(root, name)
        objects = common.load_test_objects(str(folder), "test", predictor.crop_size, args.max_objects)
        print(f"== {name}", file=sys.stderr)
        yield name, objects, generalisation.condition_objects(objects, True, 0.0, args.seed)


def other_renders(args, predictor, name: str, objects) -> dict:
    """``{object name: ObjectViews}``: the test set's other renders of each object (generalisation.EXTRA_VIEWS)."""
    folder = generalisation.ensure_test_set(Path(args.data_root).expanduser(), generalisation.EXTRA_VIEWS[name])
    extras = {o.name: o for o in common.load_test_objects(str(folder), "test", predictor.crop_size, None)}
    missing = sorted({o.name for o in objects} - set(extras))
    if missing:
        raise ValueError(f"--extra-views: {folder} has no renders of {missing}")
    return {o.name: extras[o.name] for o in objects}


def adapted_main(args, argv, predictor, test_sets) -> dict:
    """main with --segmenter-adapt-steps: the shipped and adapted segmenters on the held-out views."""
    predictor = predictor.with_segmenter_adapt_steps(args.segmenter_adapt_steps)
    rows, results = [], {}
    for name, objects, on_photos in shown_test_sets(args, predictor, test_sets):
        extra_views = other_renders(args, predictor, name, objects) if args.extra_views else None
        for background, row in adaptation_rows(predictor, objects, on_photos, extra_views, args.refs).items():
            results[f"{name}, {background}"] = row
            shipped, adapted = row["shipped"], row["adapted"]
            worst = sorted(adapted["per_object"], key=lambda n: adapted["per_object"][n]["iou"])[:WORST]
            named = [
                f"{n} ({shipped['per_object'][n]['iou']:.3f} -> {adapted['per_object'][n]['iou']:.3f})" for n in worst
            ]
            rows.append(
                [name, background, len(objects), f"{shipped['mean']['iou']:.3f}", f"{adapted['mean']['iou']:.3f}",
                 f"{100 * adapted['mean']['missed']:.1f}", f"{100 * adapted['mean']['kept']:.1f}", ", ".join(named)]
            )  # fmt: skip
    on_what = f"its K = {args.refs} FPS references" + (
        " and the test set's other renders of it (on black, with their masks)" if args.extra_views else ""
    )
    body = (
        f"Checkpoint `{args.checkpoint}`; each object's segmenter adapted {args.segmenter_adapt_steps} steps on "
        f"{on_what} (cut out by their masks, so their background does not matter), as `Predictor.onboard` adapts it, "
        "and scored beside the shipped one on the object's held-out "
        f"views (the queries, ground-truth box; photos: test photos, seed {args.seed}). IoU at probability 0.5, "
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
