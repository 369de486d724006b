"""Accuracy vs threshold (0 to 30 degrees) for several reference counts, model and oracle
(paper Figure 6, right), on the unseen objects of a data_gen test split.

    python experiments/fig_threshold.py --checkpoint runs/cpu --data data/procedural_test
"""

from __future__ import annotations

import argparse
from pathlib import Path

import common
import numpy as np

NAME = "fig_threshold"
FIGURE = "accuracy_vs_threshold.png"
THRESHOLDS = np.linspace(0.0, 30.0, 61)
TABLE_THRESHOLDS = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0)
METHODS = {"model": "Eff-GRot", "oracle": "nearest-reference oracle"}


def accuracy_curve(errors_by_object: dict, method: str, thresholds=THRESHOLDS) -> np.ndarray:
    """Percent of queries with error strictly below each threshold (T,), averaged over objects."""
    per_object = [
        np.mean(errs[method][:, None] < np.asarray(thresholds)[None, :], axis=0) * 100.0
        for errs in errors_by_object.values()
    ]
    return np.mean(per_object, axis=0)


def plot(errors: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for i, (k, by_object) in enumerate(errors.items()):
        ax.plot(THRESHOLDS, accuracy_curve(by_object, "model"), "-", color=f"C{i}", label=f"Eff-GRot, K={k}")
        ax.plot(THRESHOLDS, accuracy_curve(by_object, "oracle"), "--", color=f"C{i}", label=f"oracle, K={k}")
    ax.set(xlabel="threshold (deg)", ylabel="accuracy (%)", xlim=(0, 30), ylim=(0, 100))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    common.save_figure(fig, path)
    return path


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    common.add_checkpoint_args(parser)
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    trained, errors = common.evaluate_checkpoint(args)
    figure = plot(errors, Path(args.figures) / FIGURE)
    rows = [
        [k, label, *accuracy_curve(by_object, method, TABLE_THRESHOLDS)]
        for k, by_object in errors.items()
        for method, label in METHODS.items()
    ]
    table = common.markdown_table(["K", "method", *(f"Acc@{t:g}" for t in TABLE_THRESHOLDS)], rows)
    body = (
        f"Checkpoint `{args.checkpoint}` (step {trained.step}), {len(next(iter(errors.values())))} objects of split "
        f"`{args.split}` of `{args.data}`; accuracy averaged over objects.\n\n{table}\n\n"
        + common.figure_markdown(figure, args.results, "accuracy vs threshold")
    )
    common.write_section(
        args.results,
        NAME,
        "Accuracy vs threshold for several reference counts (paper Figure 6, right)",
        body,
        common.command_line(NAME, argv),
    )
    print(table)
    return errors


if __name__ == "__main__":
    common.run_main(main)
