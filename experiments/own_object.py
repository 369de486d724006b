"""The README's "Your own object" example, end to end through the two command lines: a mug mesh is
onboarded with ``--model`` (default: onboard's, the shipped default), held-back photos of it (full
renders with masks, ground truth in a JSON table) are predicted, and ``predict --show`` draws the
check picture. Then the same photos as a user's camera and detector give them: each over a crop of a
test-split photo (``effgrot_jax.photos``, never used in training), cut at the mask's box with no mask.

    python experiments/own_object.py [--out /tmp/own_object] [--refs 64] [--photos 8] [--model DIR] \
        [--segmenter-adapt-steps N]

Writes ``docs/own_object_check.png`` (``--figure``) and the section ``own_object`` of RESULTS.md
(``own_object_segmenter_adapt_N`` with ``--segmenter-adapt-steps N``: give it its own ``--figure``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common
import cv2
import numpy as np

from effgrot_jax import backgrounds, confidence, onboard, photos, predict, predictor
from effgrot_jax.datasets import crops

RENDER_SIZE = 128
REPOSITORY = Path(__file__).resolve().parent.parent
FIGURE = REPOSITORY / "docs" / "own_object_check.png"


def write_mug(path) -> Path:
    """A mug (a cylinder with a box handle), every face a random flat colour, written as a mesh file."""
    import trimesh

    body = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=24)
    handle = trimesh.creation.box(extents=(0.35, 0.12, 0.6))
    handle.apply_translation((0.62, 0.0, 0.0))
    mesh = trimesh.util.concatenate([body, handle])
    colours = np.random.default_rng(0).integers(40, 255, (len(mesh.faces), 3))
    mesh.visual.face_colors = np.concatenate([colours, np.full((len(mesh.faces), 1), 255)], axis=1).astype(np.uint8)
    mesh.export(path)
    return Path(path)


def write_photos(mesh, folder, num_views: int, seed: int, elevation=(0.0, 60.0)):
    """Full renders of ``mesh`` (its centre on the optical axis) in ``folder/images``, masks in
    ``folder/masks`` and a JSON table ``folder/poses.json`` with the ground truth; returns (R, t, K)."""
    from data_gen import cameras, meshes, render

    folder = Path(folder)
    geometry, _, _ = meshes.load_mesh(mesh)
    rng = np.random.default_rng(seed)
    R, t = cameras.sample_views(rng, num_views, elevation, 0.0, 3.0, 0.0, "z")
    K = cameras.intrinsics(RENDER_SIZE, 2.7)
    render.choose_gl_platform()
    lights = render.sample_lights(rng, num_views)
    rgb, mask = render.render_views(render.to_pyrender_mesh(geometry), R, t, K, lights, RENDER_SIZE)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "masks").mkdir(exist_ok=True)
    table = []
    for v in range(num_views):
        cv2.imwrite(str(folder / "images" / f"{v:03d}.png"), rgb[v][..., ::-1])
        cv2.imwrite(str(folder / "masks" / f"{v:03d}.png"), mask[v].astype(np.uint8) * 255)
        table.append(
            {
                "image": f"images/{v:03d}.png",
                "R": R[v].tolist(),
                "mask": f"masks/{v:03d}.png",
                "K": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
            }
        )
    (folder / "poses.json").write_text(json.dumps(table, indent=1))
    return R, t, K


def write_photos_on_backgrounds(folder, seed: int, photo_split: str = "test") -> Path:
    """``write_photos``' photos in ``folder`` over random crops of the ``photo_split`` photos, in
    ``folder/on_photos``, and their table ``folder/poses_on_photos.json``: the mask's box
    (``x0 y0 x1 y1`` pixel edges) in place of the mask, as a detector gives it; returns the table's path."""
    folder = Path(folder)
    table = json.loads((folder / "poses.json").read_text())
    pool = backgrounds.load_backgrounds(photos.folder(photo_split))
    behind = backgrounds.random_crops(np.random.default_rng(seed), pool, len(table), RENDER_SIZE)
    (folder / "on_photos").mkdir(exist_ok=True)
    boxed = []
    for row, background in zip(table, behind, strict=True):
        rgb = cv2.imread(str(folder / row["image"]))[..., ::-1]
        mask = cv2.imread(str(folder / row["mask"]), cv2.IMREAD_GRAYSCALE) > 127
        image = f"on_photos/{Path(row['image']).name}"
        cv2.imwrite(str(folder / image), backgrounds.composite(rgb[None], mask[None], background[None])[0][..., ::-1])
        x, y, w, h = (int(v) for v in crops.mask_box(mask))
        boxed.append({"image": image, "R": row["R"], "box": [x, y, x + w, y + h], "K": row["K"]})
    path = folder / "poses_on_photos.json"
    path.write_text(json.dumps(boxed, indent=1))
    return path


def _shown(path) -> str:
    """``path`` relative to the repository where it lies inside it."""
    resolved = Path(path).resolve()
    return str(resolved.relative_to(REPOSITORY)) if resolved.is_relative_to(REPOSITORY) else str(path)


def _prediction_table(lines) -> tuple[np.ndarray, np.ndarray, str]:
    """(errors, trusted, markdown table) of ``predict --photos``' lines."""
    errors = np.array([line["error_deg"] for line in lines])
    trusted = np.array([line["confidence"]["trusted"] for line in lines])
    rows = [
        [
            line["image"].rsplit("/", 1)[1],
            line["error_deg"],
            line["confidence"]["value"],
            "yes" if line["confidence"]["trusted"] else "no",
            line["time_ms"],
        ]
        for line in lines
    ]
    header = ["photo", "error (deg)", f"confidence score ({confidence.FLAG_SCORE})", "trusted", "ms"]
    return errors, trusted, common.markdown_table(header, rows)


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="/tmp/own_object", help="working folder (mesh, object, photos)")
    parser.add_argument("--refs", type=int, default=64)
    parser.add_argument("--photos", type=int, default=8, help="held-back photos to predict")
    parser.add_argument("--model", default=str(onboard.DEFAULT_MODEL), help="trained model (default: onboard's)")
    parser.add_argument("--segmenter-adapt-steps", type=int, default=None, help="onboard's option (default: onboard's)")
    parser.add_argument("--adapt-renders", type=int, default=None, help="onboard's option (default: onboard's)")
    parser.add_argument("--figure", default=str(FIGURE))
    parser.add_argument("--results", default=str(common.DEFAULT_RESULTS))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mesh = write_mug(out / "mug.ply")
    options = [] if args.segmenter_adapt_steps is None else ["--segmenter-adapt-steps", str(args.segmenter_adapt_steps)]
    options += [] if args.adapt_renders is None else ["--adapt-renders", str(args.adapt_renders)]
    object_dir = onboard.main(
        ["--mesh", str(mesh), "--out", str(out / "mug"), "--refs", str(args.refs), "--model", args.model, *options]
    )
    renders = json.loads((object_dir / onboard.OBJECT_JSON).read_text())["source"].get("adapt_renders", 0)
    segmenter_steps = json.loads((object_dir / predictor.METADATA).read_text())["segmenter_adapt_steps"]
    write_photos(mesh, out / "photos", args.photos, seed=123)
    lines = predict.main(
        [
            "--object",
            str(object_dir),
            "--photos",
            str(out / "photos" / "poses.json"),
            "--out",
            str(out / "poses.jsonl"),
            "--show",
            args.figure,
        ]
    )
    errors, trusted, table = _prediction_table(lines)
    on_photos_table = write_photos_on_backgrounds(out / "photos", seed=456)
    lines_on_photos = predict.main(
        ["--object", str(object_dir), "--photos", str(on_photos_table), "--out", str(out / "poses_on_photos.jsonl")]
    )
    errors_on_photos, trusted_on_photos, table_on_photos = _prediction_table(lines_on_photos)
    body = (
        f"A mug mesh onboarded with {args.refs} rendered references (model `{_shown(args.model)}`"
        + (f", the segmenter adapted {segmenter_steps} steps" if segmenter_steps else "")
        + (f", the net adapted on {renders} more renders" if renders else "")
        + f"), {args.photos} held-back "
        f"photos (elevation 0..60, ground truth in a JSON table). Median error {np.median(errors):.1f} deg; "
        f"{int(trusted.sum())} of {len(trusted)} trusted. `time_ms` is its batch's time (cropping, encoding, "
        f"prediction, first call compiling) over the batch size.\n\n{table}\n\n"
        + common.figure_markdown(Path(args.figure), args.results, "predict --show")
        + "\n\nThe same photos over crops of the test-split photos (never used in training), each cut at its "
        f"mask's box with no mask, as a detector gives it: median error {np.median(errors_on_photos):.1f} deg; "
        f"{int(trusted_on_photos.sum())} of {len(trusted_on_photos)} trusted.\n\n{table_on_photos}"
    )
    section, title = "own_object", "Your own object: a mug through onboard and predict"
    if args.segmenter_adapt_steps is not None:
        section = f"{section}_segmenter_adapt_{args.segmenter_adapt_steps}"
        title += f", the segmenter adapted {args.segmenter_adapt_steps} steps"
    if args.adapt_renders is not None:
        section = f"{section}_adapt_renders_{args.adapt_renders}"
        title += f", the net adapted on {args.adapt_renders} more renders"
    common.write_section(
        args.results,
        section,
        title,
        body,
        common.command_line("own_object", argv),
    )
    print(table)
    print(table_on_photos)
    return {"errors": errors, "lines": lines, "errors_on_photos": errors_on_photos}


if __name__ == "__main__":
    common.run_main(main)
