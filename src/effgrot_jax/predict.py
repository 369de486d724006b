"""Rotations of an onboarded object in photos, from the command line: JSON lines out.

    python -m effgrot_jax.predict --object mug --image photo.png [--box x0 y0 x1 y1] [--K fx fy cx cy]
        [--masks DIR] [--out poses.jsonl] [--show check.png] [--convention opencv]
    python -m effgrot_jax.predict --object mug --image 'shots/*.jpg' shots2/     # files, folders, globs
    python -m effgrot_jax.predict --object mug --photos test_scene/ --show check.png    # with ground truth

``--object``: a folder from ``python -m effgrot_jax.onboard``. Each image is cropped as onboarding
crops its photos (``datasets.posed``: around ``--box``, the mask in ``--masks``, or the whole
image) and predicted in batches of ``--batch``. ``--photos`` reads images with boxes, intrinsics
and ground-truth rotations in any posed-photo format; the output then has the error too.

One JSON object a line (to ``--out``, else stdout)::

    {"image": path, "R": 3x3 rows, "quaternion": [w, x, y, z], "convention": "opencv",
     "confidence": {"score": name, "value": v, "threshold": t, "trusted": v <= t},
     "scores": {every score of effgrot_jax.confidence}, "time_ms": its batch's time / batch size (crop, encode, predict;
     the first batch's includes compiling the model, seconds on a CPU),
     "error_deg": with --photos}

``R`` is written in ``--convention`` (default ``opencv``: the object-to-camera rotation in OpenCV
camera axes, BOP's ``cam_R_m2c``; see ``effgrot_jax.conventions``). ``--show`` draws, for the
first images, the crop with the predicted object axes (x red, y green, z blue; ground truth
dashed) beside the references that got the most attention.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np

from effgrot_jax import confidence, conventions, rotations, validation
from effgrot_jax.datasets import posed
from effgrot_jax.onboard import OnboardedObject, add_photo_arguments, load_object, photo_read_options

SHOW_QUERIES, SHOW_REFERENCES = 4, 3


def find_images(patterns) -> list[Path]:
    """Image files named by ``patterns``: files, folders (their images, sorted) or glob patterns."""
    found = []
    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            matches = sorted(p for p in path.iterdir() if p.suffix.lower() in posed.IMAGE_SUFFIXES)
        elif path.is_file():
            matches = [path]
        else:
            matches = sorted(Path(p) for p in glob.glob(pattern) if Path(p).suffix.lower() in posed.IMAGE_SUFFIXES)
        if not matches:
            raise ValueError(f"`--image` {pattern!r}: no such image file, folder of images or glob match")
        found.extend(matches)
    return found


def query_photos(args) -> list[posed.PosedPhoto]:
    """The photos to predict, checked (files exist, boxes inside their images), ground truth where known."""
    if args.photos is not None:
        return posed.read_posed_photos(args.photos, **photo_read_options(args))
    K = None if args.K is None else posed.intrinsics_from(args.K, "--K")
    box = None if args.box is None else tuple(args.box)
    masks = None if args.masks is None else Path(args.masks)
    photos = []
    for path in find_images(args.image):
        photo = posed.PosedPhoto(path, None, box, K, None, str(path))
        photo = photo if masks is None else photo._replace(mask=posed.mask_for(photo, masks))
        posed.check_photo(photo)
        photos.append(photo)
    return photos


def predict_batch(obj: OnboardedObject, photos, margin: float) -> dict:
    """Crops (B, S, S, 3), rotations (B, 3, 3), attention (B, K) and scores of a batch of photos."""
    cut = [posed.cut_crop(photo, obj.predictor.crop_size, margin) for photo in photos]
    crops, R_ray = np.stack([crop for crop, _ in cut]), np.stack([r for _, r in cut])
    R_crop, attention = obj.predictor.predict(obj.onboarded, crops, return_attention=True)
    R = (R_ray @ R_crop).astype(np.float32)  # back to each photo's own camera
    scores = confidence.scores(R_crop, attention, obj.onboarded.rotations)
    flag = obj.predictor.flag_threshold
    return {
        "crops": crops,
        "R": R,
        "R_crop": R_crop,
        "R_ray": R_ray,
        "attention": attention,
        "scores": scores,
        "flag": flag,
    }


def records(photos, out: dict, convention: str, time_ms: float) -> list[dict]:
    """The JSON lines of one batch."""
    R_out = conventions.from_opencv(out["R"], convention)
    quaternions = conventions.matrix_to_quaternion(R_out)
    lines = []
    for i, photo in enumerate(photos):
        value, threshold = float(out["scores"][confidence.FLAG_SCORE][i]), out["flag"]
        line = {
            "image": str(photo.image),
            "R": np.round(R_out[i], 6).tolist(),
            "quaternion": np.round(quaternions[i], 6).tolist(),
            "convention": convention,
            "confidence": {
                "score": confidence.FLAG_SCORE,
                "value": round(value, 4),
                "threshold": threshold,
                "trusted": value <= threshold,
            },
            "scores": {name: round(float(v[i]), 4) for name, v in out["scores"].items()},
            "time_ms": round(time_ms, 2),
        }
        if photo.rotation is not None:
            error = rotations.pairwise_angles_np(photo.rotation[None], out["R"][i][None])[0, 0]
            line["error_deg"] = round(float(np.degrees(error)), 3)
        lines.append(line)
    return lines


def run(args: argparse.Namespace) -> list[dict]:
    conventions.check_convention(args.convention)
    if args.batch < 1:
        raise ValueError(f"`--batch` must be >= 1, got {args.batch}")
    photos = query_photos(args)
    obj = load_object(args.object)
    lines, shown = [], []
    sink = open(args.out, "w") if args.out else sys.stdout
    try:
        for start in range(0, len(photos), args.batch):
            batch = photos[start : start + args.batch]
            began = time.perf_counter()
            out = predict_batch(obj, batch, args.margin)
            new = records(batch, out, args.convention, 1000.0 * (time.perf_counter() - began) / len(batch))
            for line in new:
                sink.write(json.dumps(line) + "\n")
            sink.flush()
            lines.extend(new)
            shown.extend(
                {
                    "crop": out["crops"][i],
                    "R": out["R_crop"][i],  # drawn on the crop: its own camera's rotations
                    "attention": out["attention"][i],
                    "gt": None if photo.rotation is None else out["R_ray"][i].T @ photo.rotation,
                    "name": photo.image.name,
                    "trusted": new[i]["confidence"]["trusted"],
                }
                for i, photo in enumerate(batch[: SHOW_QUERIES - len(shown)])
            )
    finally:
        if args.out:
            sink.close()
    if args.show:
        from effgrot_jax.viz import plot_prediction_check

        plot_prediction_check(shown, obj.crops, args.show, SHOW_REFERENCES)
        print(f"wrote {args.show}", file=sys.stderr)
    return lines


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.predict", description=__doc__.split("\n")[0])
    parser.add_argument("--object", required=True, help="onboarded object folder (python -m effgrot_jax.onboard)")
    queries = parser.add_mutually_exclusive_group(required=True)
    queries.add_argument("--image", nargs="+", help="image files, folders of images or glob patterns")
    queries.add_argument("--photos", help="posed photos (BOP scene, COLMAP model, .json/.csv table) with ground truth")
    parser.add_argument("--box", nargs=4, type=float, metavar=("X0", "Y0", "X1", "Y1"), help="object box (all --image)")
    parser.add_argument("--K", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"), help="intrinsics (all --image)")
    parser.add_argument(
        "--convention", default=conventions.DEFAULT, help=f"output: {', '.join(conventions.CONVENTIONS)}"
    )
    parser.add_argument("--out", default=None, help="JSON lines file (default: stdout)")
    parser.add_argument("--show", default=None, help="PNG to draw the first predictions into")
    parser.add_argument("--batch", type=int, default=64, help="images per batch")
    add_photo_arguments(parser.add_argument_group("crops, and --photos"))
    return parser.parse_args(argv)


def main(argv=None) -> list[dict]:
    return validation.run_command(run, parse_args, argv)


if __name__ == "__main__":
    main()
