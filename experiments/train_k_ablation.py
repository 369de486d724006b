"""Training-K ablation (paper Table 4): short runs trained with 16, 64 and {16, 32, 64} references
per step (the same number of steps each), each tested at test-time K = 16, 32, 64.

    python experiments/train_k_ablation.py --data data/procedural_train --test-data data/procedural_test

Runs go to ``runs/ablation_refs<K>_s<steps>/``; a finished run is reused, an interrupted one resumed.
"""

from __future__ import annotations

import argparse

import common

NAME = "train_k_ablation"


def parse_train_refs(text: str) -> list[list[int]]:
    """``"16;64;16,32,64"`` -> [[16], [64], [16, 32, 64]] (one run per ``;``-separated set)."""
    sets = [common.parse_counts(part, "--train-refs") for part in text.split(";") if part.strip()]
    if not sets:
        raise ValueError(f"`--train-refs` needs at least one set of counts, got {text!r}")
    return sets


def label(train_refs: list[int]) -> str:
    """[16] -> "16"; [16, 32, 64] -> "{16, 32, 64}"."""
    return str(train_refs[0]) if len(train_refs) == 1 else "{" + ", ".join(map(str, train_refs)) + "}"


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    common.add_run_args(parser)
    parser.add_argument(
        "--train-refs",
        default="16;64;16,32,64",
        help="';'-separated training reference sets, one run each (a set is drawn from per step)",
    )
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    common.check_run_args(args)
    runs = {
        label(train_refs): common.train_and_evaluate_run(args, common.run_spec(train_refs))
        for train_refs in parse_train_refs(args.train_refs)
    }
    first = next(iter(runs.values()))
    rows = [common.acc15_row(label, results) for label, results in runs.items()]
    rows += [
        common.acc15_row("nearest-reference oracle", first, "oracle"),
        common.acc15_row("latent nearest neighbour", first, "latent_nn"),
    ]
    body = (
        f"Every run: `configs/{args.base_config}.py`, {args.steps} steps, trained on `{args.data}`; tested on "
        f"{first['objects']} objects of `{args.test_data}` (test split). Rows: training references K "
        "(a set: K drawn from it at every step); the baselines need no training.\n\n"
        + common.markdown_table(common.acc15_header("train K", first), rows)
        + "\n\nRuns: "
        + ", ".join(f"`{r['workdir']}` (step {r['step']})" for r in runs.values())
    )
    common.write_section(
        args.results,
        NAME,
        'Number of training references (paper Table 4, "ablation K")',
        body,
        common.command_line(NAME, argv),
    )
    print(body)
    return runs


if __name__ == "__main__":
    common.run_main(main)
