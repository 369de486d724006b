"""Rotation-augmentation ablation (paper Table 5): the same short run with and without the
random rotation of every training object's reference and query labels, tested at K = 16, 32, 64.

    python experiments/pose_aug_ablation.py --data data/procedural_train --test-data data/procedural_test

Runs go to ``runs/ablation_refs<K>[_noaug]_s<steps>/``; the run with augmentation is the same
folder as train_k_ablation.py's run with the same training references (trained once).
"""

from __future__ import annotations

import argparse

import common

NAME = "pose_aug_ablation"


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    common.add_run_args(parser)
    parser.add_argument("--train-refs", default="16,32,64", help="training reference counts (one drawn per step)")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    common.check_run_args(args)
    train_refs = common.parse_counts(args.train_refs, "--train-refs")
    runs = {
        label: common.train_and_evaluate_run(args, common.run_spec(train_refs, rotation_augmentation=augment))
        for label, augment in (("without", False), ("with", True))
    }
    rows = [common.acc15_row(label, results) for label, results in runs.items()]
    body = (
        f"Every run: `configs/{args.base_config}.py`, {args.steps} steps, training references {train_refs}, "
        f"trained on `{args.data}`; tested on {runs['with']['objects']} objects of `{args.test_data}` (test split).\n\n"
        + common.markdown_table(common.acc15_header("rotation aug.", runs["with"]), rows)
        + "\n\nRuns: "
        + ", ".join(f"`{r['workdir']}` (step {r['step']})" for r in runs.values())
    )
    common.write_section(
        args.results, NAME, 'Rotation augmentation (paper Table 5, "pose aug")', body, common.command_line(NAME, argv)
    )
    print(body)
    return runs


if __name__ == "__main__":
    common.run_main(main)
