"""What a perfect segmenter would give: the photo rows of generalisation.py with the backgrounds
removed by the true masks (the objects on black, the query boxes still jittered), with and without
moving every crop so the mask's centroid is centred (``segmenter.centre_foreground``, what a
model's segmenter does with its own masks).

    python experiments/mask_ceiling.py --checkpoint PATH_OF_A_MODEL_WITHOUT_SEGMENTER --max-objects 15

The checkpoint must have no segmenter: the crops it gets are already on black.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import common
import generalisation
import numpy as np

from effgrot_jax import augment, protocol, segmenter

NAME = "mask_ceiling"
TEST_SETS = ("procedural_test", "dev_meshes_tabletop")


def _centred(images: np.ndarray, masks: np.ndarray) -> np.ndarray:
    return np.asarray(segmenter.centre_foreground(images.astype(np.float32), masks)).round().astype(np.uint8)


def true_mask_views(objects, query_jitter: float, seed: int, recentre: bool) -> list:
    """Every view on black; queries cropped with a jittered box (generalisation.py's range, own draws); with
    ``recentre`` every crop moved so its true mask's centroid is centred."""
    jitter = augment.Corruption(shift=query_jitter, scale=query_jitter, photometric=False)
    out = []
    for number, obj in enumerate(objects):
        rng = np.random.default_rng([seed, number])
        queries, query_masks = augment.corrupt_views_and_masks(obj.images, obj.masks, rng, jitter, None)
        references = obj.images
        if recentre:
            references, queries = _centred(references, obj.masks), _centred(queries, query_masks)
        out.append(obj._replace(images=references, query_images=queries))
    return out


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    generalisation.add_test_set_args(parser)
    parser.add_argument("--query-jitter", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    refs = common.parse_counts(args.refs, "--refs")
    predictor = generalisation.load_predictor(args)
    if predictor.segmenter is not None:
        raise ValueError(
            f"`--checkpoint` {args.checkpoint} has a segmenter; give one without (attach-segmenter ... none)"
        )
    root = Path(args.data_root).expanduser()
    rows, results = [], {}
    for name in TEST_SETS:
        folder = generalisation.ensure_test_set(root, name)
        objects = common.load_test_objects(str(folder), "test", predictor.crop_size, args.max_objects)
        for recentre in (False, True):
            label = f"{name}, true masks, jittered queries" + (", centred" if recentre else "")
            print(f"== {label}", file=sys.stderr)
            shown = true_mask_views(objects, args.query_jitter, args.seed, recentre)
            results[label] = protocol.evaluate_objects(predictor, shown, refs)
            by_k = results[label]["refs"]
            rows.append([label, len(objects), " / ".join(f"{by_k[str(k)]['model']['acc15']:.1f}" for k in refs)])
    body = (
        f"Checkpoint `{args.checkpoint}`; Acc@15 at K = {', '.join(map(str, refs))}; every view on black by its "
        f"true mask, queries cropped with a box shifted and scaled by up to {args.query_jitter:.0%} (as in "
        f"generalisation.py's photo rows, drawn by seed {args.seed} and the object's number).\n\n"
        + common.markdown_table(["test set", "objects", f"model Acc@15 (K={'/'.join(map(str, refs))})"], rows)
    )
    title = "A perfect segmenter: the photo rows with the true masks"
    common.write_section(args.results, NAME, title, body, common.command_line(NAME, argv))
    print(body)
    return results


if __name__ == "__main__":
    common.run_main(main)
