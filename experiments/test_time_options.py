"""Three test-time options that need no training, on issue 8's conditions: do they help a trained model?

- ``multi-crop``: the query also cut with the box zoomed by 1.1 and 0.9 and shifted by 3 pixels
  each way (``CROPS``, border reflected), the seven predictions averaged (the chordal mean: the
  rotation nearest their sum), against the detector's box error;
- ``multi-roll``: the query also rolled in-plane by each of ``ROLLS_DEG`` (``inplane.rotate_inplane``),
  each prediction rolled back and the five averaged (chordal mean), against camera roll;
- ``snap``: the prediction replaced by the reference nearest in latent space among those within
  ``SNAP_DEG`` of it (kept where none is), against the model's imprecision where references are dense.

    python experiments/test_time_options.py --checkpoint src/effgrot_jax/pretrained/general --max-objects 15

Beside them the model alone and the latent nearest neighbour. References are onboarded as the model
onboards them (its estimate and in-plane policy), so the model rows are generalisation.py's. Conditions and
test sets as ``generalisation.py`` (``--only`` picks them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import common
import cv2
import generalisation
import numpy as np

from effgrot_jax import baselines, confidence, encoders, inplane, protocol, rotations

NAME = "test_time_options"
CROPS = ((1.0, 0, 0), (1.1, 0, 0), (0.9, 0, 0), (1.0, 3, 0), (1.0, -3, 0), (1.0, 0, 3), (1.0, 0, -3))  # zoom, dx, dy
ROLLS_DEG = (-20.0, -10.0, 10.0, 20.0)
SNAP_DEG = 45.0
METHODS = ("model", "multi-crop", "multi-roll", "snap", "latent NN")
DEFAULT_ONLY = "procedural, tabletop, photos; dev meshes, tabletop, black"


def recrop(images: np.ndarray, zoom: float, dx: float, dy: float) -> np.ndarray:
    """Crops (N, S, S, 3) zoomed by ``zoom`` about the centre and shifted by (dx, dy) pixels, border reflected."""
    size = images.shape[1]
    centre = (size - 1) / 2
    warp = np.float32([[zoom, 0, (1 - zoom) * centre + dx], [0, zoom, (1 - zoom) * centre + dy]])
    return np.stack([cv2.warpAffine(im, warp, (size, size), borderMode=cv2.BORDER_REFLECT) for im in images])


def chordal_mean(stack: np.ndarray) -> np.ndarray:
    """(n, Q, 3, 3) rotations -> (Q, 3, 3): per query the rotation nearest (Frobenius) their sum."""
    u, _, vt = np.linalg.svd(stack.sum(axis=0))
    flip = np.ones(u.shape[:-1])
    flip[:, -1] = np.sign(np.linalg.det(u @ vt))
    return (u * flip[:, None, :]) @ vt


def snap(predicted, ref_latents, ref_rotations, query_latents, stats) -> np.ndarray:
    """Each prediction (Q, 3, 3) replaced by the latent-nearest reference within SNAP_DEG of it, where one is."""
    refs = baselines.standardise_latents(ref_latents, stats["mean"], stats["std"]).reshape(len(ref_latents), -1)
    queries = baselines.standardise_latents(query_latents, stats["mean"], stats["std"]).reshape(len(query_latents), -1)
    distances = (np.asarray(queries)[:, None] - np.asarray(refs)[None]) ** 2
    near = np.rad2deg(rotations.pairwise_angles_np(predicted, ref_rotations)) < SNAP_DEG
    choice = np.where(near, distances.sum(-1), np.inf)
    return np.where(near.any(1)[:, None, None], ref_rotations[choice.argmin(1)], predicted)


def object_estimates(trained, obj, refs) -> dict:
    """{K: (every method's rotations {method: (Q, 3, 3)}, the true rotations (Q, 3, 3))} of one
    ObjectViews, every other view a query (the protocol's split)."""
    queries = obj.images if obj.query_images is None else obj.query_images
    pool_latents = trained.encode(obj.images)
    queries = encoders.resize_square(queries, trained.crop_size)
    crop_latents = [trained.encode_queries(recrop(queries, *crop)) for crop in CROPS]
    roll_latents = [trained.encode_queries(inplane.rotate_inplane(queries, obj.rotations, a)[0]) for a in ROLLS_DEG]
    out = {}
    for k in refs:
        ref_idx, query_idx = protocol.split_references(obj.rotations, k)
        ref_latents, ref_rotations = protocol.reference_latents(trained, obj, pool_latents, ref_idx)
        onboarded = trained.onboard_latents(ref_latents, ref_rotations)
        per_crop = np.stack([trained.predict_latents(onboarded, latents[query_idx]) for latents in crop_latents])
        per_roll = confidence.unroll(
            [trained.predict_latents(onboarded, latents[query_idx]) for latents in roll_latents], ROLLS_DEG
        )
        query_latents = crop_latents[0][query_idx]
        stats = trained.latent_stats
        estimates = {
            "model": per_crop[0],
            "multi-crop": chordal_mean(per_crop),
            "multi-roll": chordal_mean(np.stack([per_crop[0], *per_roll])),
            "snap": snap(per_crop[0], ref_latents, ref_rotations, query_latents, stats),
            "latent NN": baselines.latent_nearest_neighbour(
                ref_latents, ref_rotations, query_latents, stats["mean"], stats["std"]
            )[0],
        }
        out[k] = (estimates, obj.rotations[query_idx])
    return out


def object_accuracies(trained, obj, refs) -> dict:
    """{K: {method: Acc@15}} of one ObjectViews (:func:`object_estimates`)."""
    return {
        k: {m: float(np.mean(common.angle_deg(r, truth) < 15) * 100) for m, r in estimates.items()}
        for k, (estimates, truth) in object_estimates(trained, obj, refs).items()
    }


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    generalisation.add_test_set_args(parser)
    parser.add_argument("--only", default=DEFAULT_ONLY, help="semicolon-separated substrings of condition labels")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    refs = common.parse_counts(args.refs, "--refs")
    root = Path(args.data_root).expanduser()
    trained = generalisation.load_predictor(args)
    conditions = generalisation.select_conditions(args.only)
    if not conditions:
        raise ValueError(f"`--only` {args.only!r} matches no condition of generalisation.py")

    rows = []
    for condition in conditions:
        folder = generalisation.ensure_test_set(root, condition.data)
        objects = common.load_test_objects(str(folder), "test", trained.crop_size, args.max_objects)
        objects = generalisation.condition_objects(objects, condition.photos, 0.1, 0, "test")
        per_object = []
        for number, obj in enumerate(objects):
            per_object.append(object_accuracies(trained, obj, refs))
            print(f"  {condition.label} [{number + 1}/{len(objects)}]", file=sys.stderr, flush=True)
        for method in METHODS:
            cells = [f"{np.mean([o[k][method] for o in per_object]):.1f}" for k in refs]
            rows.append([condition.label, len(objects), method, " / ".join(cells)])
    header = ["condition", "objects", "estimate", f"Acc@15 (K={'/'.join(map(str, refs))})"]
    body = (
        f"Checkpoint `{args.checkpoint}`; photo rows as in generalisation.py (test photos, queries "
        f"jittered by up to 10%). multi-crop: the chordal mean over {len(CROPS)} recrops of each query; "
        f"multi-roll: the chordal mean over the query and its in-plane rolls by "
        f"{', '.join(f'{a:g}' for a in ROLLS_DEG)} deg, rolled back; snap: the latent-nearest reference within "
        f"{SNAP_DEG:.0f} deg of the prediction.\n\n" + common.markdown_table(header, rows)
    )
    title = "Test-time options: query multi-crop and multi-roll averaging, snapping to a reference"
    common.write_section(args.results, NAME, title, body, common.command_line(NAME, argv))
    print(body)
    return {"rows": rows}


if __name__ == "__main__":
    common.run_main(main)
