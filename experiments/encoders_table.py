"""Encoder comparison (paper Table 6): the same short run with each frozen image encoder.

    python experiments/encoders_table.py --data data/procedural_train --test-data data/procedural_test

TAEF2's weights ship with the project; TAESD (the paper's "Distilled VAE") and SD-VAE rows run
when their weights are found locally (``effgrot_jax.encoders.resolve_weights``: explicit
``$EFFGROT_WEIGHTS_DIR`` or the user cache; nothing is downloaded) and are marked "not run"
otherwise. The run with the base config's own encoder is the same folder as train_k_ablation.py's
run with the same training references. Runtimes: runtime_table.py.
"""

from __future__ import annotations

import argparse

import common
import jax

from effgrot_jax import encoders

NAME = "encoders_table"
LABELS = {"taef2": "TAEF2 (FLUX.2 distilled)", "taesd": "TAESD (SD1.5 distilled)", "sdvae": "SD-VAE (SD1.5)"}
NOT_RUN = "not run: weights not available"


def weights_available(name: str, config) -> bool:
    """Whether the runs can use encoder ``name``: random-init configs always can, others need the file."""
    if config.encoder.random_init:
        return True
    try:
        encoders.resolve_weights(name, None, download_missing=False)
    except encoders.WeightsNotFoundError:
        return False
    return True


def parameter_count(name: str) -> int:
    """Parameters of encoder ``name`` (its architecture; the weights do not change the count)."""
    encoder = encoders.random_encoder(name, 0)
    return int(sum(x.size for x in jax.tree_util.tree_leaves(encoder.params)))


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    common.add_run_args(parser)
    parser.add_argument(
        "--encoders", default="taef2,taesd,sdvae", help=f"comma-separated, of {', '.join(encoders.NAMES)}"
    )
    parser.add_argument("--train-refs", default="16,32,64", help="training reference counts (one drawn per step)")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    common.check_run_args(args)
    names = [n.strip() for n in args.encoders.split(",") if n.strip()]
    unknown = sorted(set(names) - set(encoders.NAMES))
    if not names or unknown:
        raise ValueError(f"`--encoders` must name some of {list(encoders.NAMES)}, got {args.encoders!r}")
    train_refs = common.parse_counts(args.train_refs, "--train-refs")
    test_refs = common.parse_counts(args.test_refs, "--test-refs")
    base = common.experiment_config(args.base_config, args.data, args.steps, {})
    runs, rows = {}, []
    for name in names:
        label = f"{LABELS.get(name, name)}, {parameter_count(name) / 1e6:.2f} M"
        if not weights_available(name, base):
            rows.append([label, *([NOT_RUN] + [""] * (2 * len(test_refs) - 1))])
            continue
        spec = common.run_spec(train_refs, encoder=None if name == base.encoder.name else name)
        runs[name] = common.train_and_evaluate_run(args, spec)
        rows.append(common.acc15_row(label, runs[name]))
    header = (
        common.acc15_header("encoder (parameters)", next(iter(runs.values())))
        if runs
        else [
            "encoder (parameters)",
            *(f"Acc@15, K={k}" for k in test_refs),
            *(f"median err (deg), K={k}" for k in test_refs),
        ]
    )
    body = (
        f"Every run: `configs/{args.base_config}.py` with the encoder replaced, {args.steps} steps, training "
        f"references {train_refs}, trained on `{args.data}`; tested on the test split of `{args.test_data}`"
        + (" (random-init encoders: the base config says so)" if base.encoder.random_init else "")
        + ".\n\n"
        + common.markdown_table(header, rows)
        + ("\n\nRuns: " + ", ".join(f"`{r['workdir']}` (step {r['step']})" for r in runs.values()) if runs else "")
    )
    common.write_section(args.results, NAME, "Image encoder (paper Table 6)", body, common.command_line(NAME, argv))
    print(body)
    return runs


if __name__ == "__main__":
    common.run_main(main)
