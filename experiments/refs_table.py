"""Accuracy vs number of references: the model beside the nearest-reference oracle and the latent
nearest neighbour (paper Table 1, "ShapeNet"), on the unseen objects of a data_gen test split.

    python experiments/refs_table.py --checkpoint runs/cpu --data data/procedural_test
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common

from effgrot_jax import inplane, protocol

NAME = "refs_table"
METHOD_LABELS = {
    "oracle": "nearest-reference oracle",
    "latent_nn": "latent nearest neighbour",
    "model": "Eff-GRot (ours)",
}


def tables(results: dict) -> str:
    """Acc@15 by method and K (the paper's layout), then every metric of every K and method."""
    ks = list(results["refs"])
    acc15 = common.markdown_table(
        ["method", *(f"K={k}" for k in ks)],
        [[label, *(results["refs"][k][m]["acc15"] for k in ks)] for m, label in METHOD_LABELS.items()],
    )
    detail = common.markdown_table(
        ["K", "method", "Acc@5", "Acc@10", "Acc@15", "mean err (deg)", "median err (deg)"],
        [
            [k, label, *(results["refs"][k][m][key] for key in protocol.METRICS)]
            for k in ks
            for m, label in METHOD_LABELS.items()
        ],
    )
    return f"Acc@15 (percent, averaged over objects):\n\n{acc15}\n\nAll metrics:\n\n{detail}"


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    common.add_checkpoint_args(parser)
    inplane.add_policy_argument(parser)
    parser.add_argument("--out-json", default=None, help="also write the results.json of evaluate here")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    trained, errors = common.evaluate_checkpoint(args)
    results = {
        "checkpoint": args.checkpoint,
        "data": args.data,
        "split": args.split,
        "step": trained.step,
        "encoder": trained.encoder_name,
        "inplane_aug": trained.inplane_policy(args.inplane_aug),
        "objects": len(next(iter(errors.values()))),
        "refs": protocol.summarize(errors),
    }
    body = (
        f"Checkpoint `{args.checkpoint}` (step {trained.step}, encoder {trained.encoder_name}), "
        f"{results['objects']} objects of split `{args.split}` of `{args.data}`; references by farthest-point "
        "sampling, every other view a query"
        + f", in-plane augmentation policy {results['inplane_aug']!r} (inplane.py)"
        + ".\n\n"
        + tables(results)
    )
    common.write_section(
        args.results,
        NAME,
        'Accuracy vs number of references (paper Table 1, "ShapeNet")',
        body,
        common.command_line(NAME, argv),
    )
    if args.out_json:
        Path(args.out_json).write_text(json.dumps(results, indent=2))
    print(protocol.format_table(results))
    return results


if __name__ == "__main__":
    common.run_main(main)
