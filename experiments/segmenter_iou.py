"""How well a model's segmenter finds the object on each test set: IoU with the true masks, and
the shares of the object it misses and of the background it keeps, on the views of
generalisation.py's photo rows (the references: test photos behind, the ground-truth box) and on
the same views on black.

    python experiments/segmenter_iou.py --checkpoint src/effgrot_jax/pretrained/general --max-objects 15

Where mask_ceiling.py says what a perfect segmenter would give, this says how far the model's own
is from one, per test set: on the procedural objects it was trained like, and on the real meshes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import common
import generalisation
import numpy as np

from effgrot_jax import segmenter_objective

NAME = "segmenter_iou"
TEST_SETS = ("procedural_test", "procedural_sphere_test", generalisation.DEV_MESHES)
WORST = 3  # objects named per row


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


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a model folder with a segmenter")
    parser.add_argument("--data-root", default=str(generalisation.DEFAULT_ROOT), help="folder holding the test sets")
    parser.add_argument("--max-objects", type=int, default=None, help="first N objects of every test set")
    parser.add_argument("--seed", type=int, default=0, help="the photo crops follow it (generalisation.py's default)")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    predictor = common.load_checkpoint(args.checkpoint)
    if predictor.segmenter is None:
        raise ValueError(f"`--checkpoint` {args.checkpoint} has no segmenter to measure")
    root = Path(args.data_root).expanduser()
    rows, results = [], {}
    for name in TEST_SETS:
        folder = generalisation.ensure_test_set(root, name)
        objects = common.load_test_objects(str(folder), "test", predictor.crop_size, args.max_objects)
        on_photos = generalisation.condition_objects(objects, True, 0.0, args.seed)
        print(f"== {name}", file=sys.stderr)
        for background, shown in (("black", objects), ("photos", on_photos)):
            per_object = {o.name: mask_errors(predictor.foreground(s.images), o.masks) for o, s in zip(objects, shown)}
            mean = {key: float(np.mean([e[key] for e in per_object.values()])) for key in ("iou", "missed", "kept")}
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


if __name__ == "__main__":
    common.run_main(main)
