"""Last-layer attention of one query over the references (paper Figure 5): reference crops with
brightness by attention and the values, beside the query, for an unseen procedural object.

    python experiments/fig_attention.py --checkpoint runs/cpu

References: two azimuth rings (elevations 10 and 45 degrees, 8 azimuths each); the query sits
between them (default azimuth 20, elevation 25). Attention is averaged over heads.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import common
import numpy as np

NAME = "fig_attention"
FIGURE = "attention.png"
RING_ELEVATIONS = (10.0, 45.0)
PER_RING = 8


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two (N,) arrays (no ties expected)."""
    ra, rb = (np.argsort(np.argsort(x)).astype(float) for x in (a, b))
    return float(np.corrcoef(ra, rb)[0, 1])


def plot(query_image, ref_images, attention, distances, error, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = 1 + int(np.ceil(len(ref_images) / PER_RING))
    fig, axes = plt.subplots(rows, PER_RING, figsize=(1.6 * PER_RING, 1.9 * rows))
    for ax in axes.ravel():
        ax.set_axis_off()
    axes[0, 0].imshow(query_image)
    axes[0, 0].set_title(f"query\nerror {error:.1f} deg", fontsize=8)
    brightness = 0.15 + 0.85 * attention / attention.max()
    for i, (image, a, d) in enumerate(zip(ref_images, attention, distances)):
        ax = axes[1 + i // PER_RING, i % PER_RING]
        ax.imshow((image.astype(np.float32) * brightness[i]).astype(np.uint8))
        ax.set_title(f"{a:.3f}\n{d:.0f} deg away", fontsize=8)
    fig.suptitle("last-layer attention over references (brightness and value); angle to the query", fontsize=9)
    common.save_figure(fig, path)
    return path


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="training workdir or checkpoint folder")
    parser.add_argument("--object", type=int, default=0, help="which unseen procedural object")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--query-az", type=float, default=20.0)
    parser.add_argument("--query-el", type=float, default=25.0)
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    if args.object < 0:
        raise ValueError(f"`--object` must be >= 0, got {args.object}")
    trained = common.load_checkpoint(args.checkpoint)
    geometry = common.unseen_objects(args.object + 1, args.seed)[args.object]
    azimuths = np.tile(np.arange(PER_RING) * 360.0 / PER_RING, len(RING_ELEVATIONS))
    elevations = np.repeat(RING_ELEVATIONS, PER_RING)
    views = common.render_at(
        geometry,
        np.append(azimuths, args.query_az),
        np.append(elevations, args.query_el),
        trained.crop_size,
        np.random.default_rng([args.seed, args.object]),
    )
    refs = common.Views(views.images[:-1], views.rotations[:-1])
    predicted, attention = common.predict(trained, refs, views.images[-1:])
    attention = attention[0]
    distances = common.angle_deg(views.rotations[-1][None], refs.rotations)
    error = float(common.angle_deg(predicted[0], views.rotations[-1]))
    figure = plot(views.images[-1], refs.images, attention, distances, error, Path(args.figures) / FIGURE)
    order = np.argsort(-attention)
    table = common.markdown_table(
        ["rank", "reference azimuth", "elevation", "angle to query (deg)", "attention"],
        [
            [r + 1, f"{azimuths[i]:.0f}", f"{elevations[i]:.0f}", float(distances[i]), f"{attention[i]:.3f}"]
            for r, i in enumerate(order)
        ],
    )
    correlation = rank_correlation(attention, distances)
    body = (
        f"Checkpoint `{args.checkpoint}` (step {trained.step}); unseen object {args.object} (seed {args.seed}); "
        f"query at azimuth {args.query_az:g}, elevation {args.query_el:g}; prediction error {error:.1f} deg. "
        f"Rank correlation of attention with the reference's angle to the query: {correlation:.2f} "
        "(negative: nearer references get more attention).\n\n"
        f"{table}\n\n" + common.figure_markdown(figure, args.results, "attention over references")
    )
    common.write_section(
        args.results, NAME, "Attention over references (paper Figure 5)", body, common.command_line(NAME, argv)
    )
    print(table)
    return {"attention": attention, "distances": distances, "error": error, "correlation": correlation}


if __name__ == "__main__":
    common.run_main(main)
