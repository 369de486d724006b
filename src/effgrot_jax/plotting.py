"""Training curves from ``metrics.jsonl``: loss (log scale) and validation Acc@15 per reference count."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read_metrics(path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_curves(metrics_path, out_path) -> Path:
    """Writes a two-panel PNG: training loss, and val Acc@15 (solid) with the oracle (dashed) and,
    for a net with a retrieval head, its retrieval (dotted)."""
    records = read_metrics(metrics_path)
    fig, (ax_loss, ax_acc) = plt.subplots(1, 2, figsize=(11, 4))
    train = [r for r in records if "loss" in r]
    if train:
        ax_loss.plot([r["step"] for r in train], [r["loss"] for r in train], lw=1)
        ax_loss.set_yscale("log")
    with_head = any("retrieval_loss" in r for r in train)
    ylabel = "training loss (L2 on 6D + weighted retrieval)" if with_head else "training loss (L2 on 6D)"
    ax_loss.set(xlabel="step", ylabel=ylabel, title="loss")
    val = [r for r in records if any(k.startswith("val/acc15@") for k in r)]
    keys = sorted({k for r in val for k in r if k.startswith("val/acc15@")}, key=lambda k: int(k.split("@")[1]))
    for i, key in enumerate(keys):
        k = key.split("@")[1]
        colour = f"C{i}"
        ax_acc.plot([r["step"] for r in val], [r[key] for r in val], "o-", color=colour, label=f"model, {k} refs")
        oracle = f"val/oracle_acc15@{k}"
        ax_acc.plot([r["step"] for r in val], [r[oracle] for r in val], "--", color=colour, label=f"oracle, {k} refs")
        retrieval = f"val/retrieval_acc15@{k}"
        if all(retrieval in r for r in val):
            steps, accs = [r["step"] for r in val], [r[retrieval] for r in val]
            ax_acc.plot(steps, accs, "o:", color=colour, label=f"retrieval head, {k} refs")
    ax_acc.set(xlabel="step", ylabel="Acc@15 (%)", title="validation", ylim=(0, 100))
    if keys:
        ax_acc.legend(fontsize=8)
    fig.tight_layout()
    out_path = Path(out_path)
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
    return out_path
