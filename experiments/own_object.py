"""The README's "Your own object" example, end to end through the two command lines: a mug mesh is
onboarded with the shipped model, held-back photos of it (full renders with masks, ground truth in
a JSON table) are predicted, and ``predict --show`` draws the check picture.

    python experiments/own_object.py [--out /tmp/own_object] [--refs 64] [--photos 8]

Writes ``docs/own_object_check.png`` (``--figure``) and the section ``own_object`` of RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common
import cv2
import numpy as np

from effgrot_jax import confidence, onboard, predict

RENDER_SIZE = 128
FIGURE = Path(__file__).resolve().parent.parent / "docs" / "own_object_check.png"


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


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="/tmp/own_object", help="working folder (mesh, object, photos)")
    parser.add_argument("--refs", type=int, default=64)
    parser.add_argument("--photos", type=int, default=8, help="held-back photos to predict")
    parser.add_argument("--figure", default=str(FIGURE))
    parser.add_argument("--results", default=str(common.DEFAULT_RESULTS))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mesh = write_mug(out / "mug.ply")
    object_dir = onboard.main(["--mesh", str(mesh), "--out", str(out / "mug"), "--refs", str(args.refs)])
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
    table = common.markdown_table(
        ["photo", "error (deg)", f"confidence score ({confidence.FLAG_SCORE})", "trusted", "ms"], rows
    )
    body = (
        f"A mug mesh onboarded with {args.refs} rendered references (shipped model), {args.photos} held-back "
        f"photos (elevation 0..60, ground truth in a JSON table). Median error {np.median(errors):.1f} deg; "
        f"{int(trusted.sum())} of {len(trusted)} trusted. `time_ms` is its batch's time (cropping, encoding, "
        f"prediction, first call compiling) over the batch size.\n\n{table}\n\n"
        + common.figure_markdown(Path(args.figure), args.results, "predict --show")
    )
    common.write_section(
        args.results,
        "own_object",
        "Your own object: a mug through onboard and predict",
        body,
        common.command_line("own_object", argv),
    )
    print(table)
    return {"errors": errors, "lines": lines}


if __name__ == "__main__":
    common.run_main(main)
