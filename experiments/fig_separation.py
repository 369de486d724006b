"""Error vs angular separation of two references around the query (paper Figure 6, left): the
query fixed between two references at azimuths -s and +s from it (same elevation), s = 10 to 50
degrees, for several unseen procedural objects rendered live.

    python experiments/fig_separation.py --checkpoint runs/cpu

Each object is seen from several query azimuths (the error shown is their mean); the nearest
reference is s degrees away, so copying it would err by exactly s (the dashed line).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import common
import numpy as np

NAME = "fig_separation"
FIGURE = "error_vs_separation.png"


def plot(separations, mean_errors: np.ndarray, path: Path) -> Path:
    """``mean_errors`` (objects, separations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for number, errors in enumerate(mean_errors):
        ax.plot(separations, errors, "o-", label=f"object {number}")
    ax.plot(separations, separations, "k--", lw=1, label="nearest reference (= separation)")
    ax.set(xlabel="angle from the query to each reference (deg, azimuth)", ylabel="angular error (deg)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    common.save_figure(fig, path)
    return path


def main(argv: list[str]) -> np.ndarray:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="training workdir or checkpoint folder")
    parser.add_argument("--objects", type=int, default=3, help="number of unseen procedural objects")
    parser.add_argument("--separations", default="10,20,30,40,50", help="degrees from the query to each reference")
    parser.add_argument("--query-azimuths", type=int, default=8, help="query azimuths per object (evenly spaced)")
    parser.add_argument("--elevation", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    separations = np.asarray(common.parse_counts(args.separations, "--separations"), float)
    if args.objects < 1 or args.query_azimuths < 1:
        raise ValueError(f"`--objects` and `--query-azimuths` must be >= 1, got {args.objects}, {args.query_azimuths}")
    trained = common.load_checkpoint(args.checkpoint)
    crop = trained.crop_size
    query_az = np.arange(args.query_azimuths) * 360.0 / args.query_azimuths + 7.0
    # Views: the queries, then for each query and separation the references at -s and +s.
    ref_az = (query_az[:, None, None] + separations[None, :, None] * np.array([-1.0, 1.0])).reshape(-1)
    azimuths = np.concatenate([query_az, ref_az])
    errors = np.zeros((args.objects, len(query_az), len(separations)))
    for number, geometry in enumerate(common.unseen_objects(args.objects, args.seed)):
        views = common.render_at(
            geometry, azimuths, np.full(len(azimuths), args.elevation), crop, np.random.default_rng([args.seed, number])
        )
        latents = trained.encode(views.images)
        ref_latents = latents[len(query_az) :].reshape(len(query_az), len(separations), 2, *latents.shape[1:])
        ref_rotations = views.rotations[len(query_az) :].reshape(len(query_az), len(separations), 2, 3, 3)
        for q in range(len(query_az)):
            for s in range(len(separations)):
                predicted, _ = common.predict_latents(
                    trained, ref_latents[q, s], ref_rotations[q, s], latents[q : q + 1]
                )
                errors[number, q, s] = common.angle_deg(predicted[0], views.rotations[q])
    mean_errors = errors.mean(axis=1)
    figure = plot(separations, mean_errors, Path(args.figures) / FIGURE)
    table = common.markdown_table(
        ["separation (deg)", *(f"object {n}" for n in range(args.objects)), "mean", "nearest reference"],
        [
            [f"{s:g}", *map(float, mean_errors[:, i]), float(mean_errors[:, i].mean()), float(s)]
            for i, s in enumerate(separations)
        ],
    )
    body = (
        f"Checkpoint `{args.checkpoint}` (step {trained.step}); {args.objects} unseen procedural objects "
        f"(seed {args.seed}), elevation {args.elevation:g}, {len(query_az)} query azimuths per object; "
        "mean angular error (deg) of the query given only the two references.\n\n"
        f"{table}\n\n" + common.figure_markdown(figure, args.results, "error vs angular separation")
    )
    common.write_section(
        args.results,
        NAME,
        "Error vs angular separation of two references (paper Figure 6, left)",
        body,
        common.command_line(NAME, argv),
    )
    print(table)
    return errors


if __name__ == "__main__":
    common.run_main(main)
