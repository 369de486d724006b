"""Viewing-sphere plots of references, ground truth and predictions for the four reference
layouts of paper Figure 4, on procedural objects rendered live (unseen in any data_gen render).

    python experiments/fig_sphere.py --checkpoint runs/cpu

A: references and queries on one azimuth ring at a fixed elevation, queries halfway between.
B: the same along elevation at a fixed azimuth.
C: references spread over the upper hemisphere, queries inside that covered region.
D: references covering only the azimuths within 60 degrees of 0, queries on the far side.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import NamedTuple

import common
import numpy as np

from effgrot_jax import rotations, viz

NAME = "fig_sphere"
GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


class Layout(NamedTuple):
    title: str
    ref_az: np.ndarray  # degrees (K,)
    ref_el: np.ndarray
    query_az: np.ndarray  # degrees (Q,)
    query_el: np.ndarray


def spread(n: int, el_range, az_range) -> tuple[np.ndarray, np.ndarray]:
    """n well-spread viewpoints (azimuths, elevations in degrees) over a region of the sphere:
    a golden-ratio spiral, even in sin(elevation) (i.e. in area)."""
    i = np.arange(n) + 0.5
    lo, hi = np.sin(np.deg2rad(el_range))
    elevation = np.rad2deg(np.arcsin(lo + (hi - lo) * i / n))
    azimuth = az_range[0] + np.mod(i * GOLDEN, 1.0) * (az_range[1] - az_range[0])
    return azimuth, elevation


def layouts(rng: np.random.Generator) -> dict[str, Layout]:
    ring = np.arange(0.0, 360.0, 36.0)
    meridian = np.arange(-10.0, 81.0, 15.0)
    covered_az, covered_el = spread(32, (0.0, 80.0), (0.0, 360.0))
    cap_az, cap_el = spread(24, (0.0, 80.0), (-60.0, 60.0))
    return {
        "A": Layout(
            "A: azimuth ring at elevation 20", ring, np.full(len(ring), 20.0), ring + 18.0, np.full(len(ring), 20.0)
        ),
        "B": Layout(
            "B: elevation arc at azimuth 30",
            np.full(len(meridian), 30.0),
            meridian,
            np.full(len(meridian) - 1, 30.0),
            meridian[:-1] + 7.5,
        ),
        "C": Layout(
            "C: query inside the covered upper hemisphere",
            covered_az,
            covered_el,
            rng.uniform(0.0, 360.0, 10),
            np.rad2deg(np.arcsin(rng.uniform(np.sin(0.3), np.sin(1.1), 10))),
        ),
        "D": Layout(
            "D: query outside the coverage", cap_az, cap_el, rng.uniform(150.0, 210.0, 10), rng.uniform(10.0, 50.0, 10)
        ),
    }


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="training workdir or checkpoint folder")
    parser.add_argument("--objects", type=int, default=3, help="number of unseen procedural objects")
    parser.add_argument("--seed", type=int, default=0)
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    if args.objects < 1:
        raise ValueError(f"`--objects` must be >= 1, got {args.objects}")
    trained = common.load_checkpoint(args.checkpoint)
    crop = trained.crop_size
    errors = {}  # layout -> {"model": [...], "oracle": [...]}, over all objects' queries
    figures = []
    for number, geometry in enumerate(common.unseen_objects(args.objects, args.seed)):
        rng = np.random.default_rng([args.seed, number])
        for key, layout in layouts(rng).items():
            views = common.render_at(
                geometry,
                np.concatenate([layout.ref_az, layout.query_az]),
                np.concatenate([layout.ref_el, layout.query_el]),
                crop,
                rng,
            )
            k = len(layout.ref_az)
            refs = common.Views(views.images[:k], views.rotations[:k])
            truth = views.rotations[k:]
            predicted, _ = common.predict(trained, refs, views.images[k:])
            model_err = common.angle_deg(predicted, truth)
            oracle_err = common.angle_deg(truth[:, None], refs.rotations[None]).min(axis=1)
            errors.setdefault(key, {"model": [], "oracle": []})
            errors[key]["model"].append(model_err)
            errors[key]["oracle"].append(oracle_err)
            path = Path(args.figures) / f"sphere_{key}_object{number}.png"
            viz.plot_viewing_sphere(
                refs.rotations,
                truth,
                predicted,
                path,
                title=f"{layout.title}; object {number}: median error {np.median(model_err):.1f} deg "
                f"(nearest reference {np.median(oracle_err):.1f})",
            )
            if number == 0:
                figures.append(common.figure_markdown(path, args.results, layout.title))
    rows = []
    for key, layout in layouts(np.random.default_rng(0)).items():
        model_err, oracle_err = (np.concatenate(errors[key][m]) for m in ("model", "oracle"))
        rows.append(
            [
                layout.title,
                len(layout.ref_az),
                len(layout.query_az),
                float(np.median(model_err)),
                rotations.accuracy_at(model_err, 15.0),
                float(np.median(oracle_err)),
                rotations.accuracy_at(oracle_err, 15.0),
            ]
        )
    table = common.markdown_table(
        [
            "layout",
            "K",
            "queries per object",
            "model median err (deg)",
            "model Acc@15",
            "oracle median err (deg)",
            "oracle Acc@15",
        ],
        rows,
    )
    body = (
        f"Checkpoint `{args.checkpoint}` (step {trained.step}); {args.objects} unseen procedural objects rendered "
        f"live (seed {args.seed}), numbers over all their queries. Grey: references, green: ground truth, "
        "red: prediction. Object 0 below; the others in "
        f"`{Path(args.figures).name}/sphere_<layout>_object<N>.png`.\n\n{table}\n\n" + "\n\n".join(figures)
    )
    common.write_section(
        args.results,
        NAME,
        "Viewing spheres for four reference layouts (paper Figure 4)",
        body,
        common.command_line(NAME, argv),
    )
    print(table)
    return errors


if __name__ == "__main__":
    common.run_main(main)
