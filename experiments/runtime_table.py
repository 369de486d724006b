"""Runtime and peak memory vs number of references (paper Figure 8), from the benchmark module.

    python experiments/runtime_table.py --encoders taesd,taef2,sdvae --refs 16,32,64 --queries 1,30

Runs ``python -m effgrot_jax.benchmark --encoder E --refs K --queries Q --json`` (random weights
where the real ones are absent: latency does not depend on them) in one process per setting, so
each peak memory (a process high-water mark) is that setting's own, and tabulates its JSON lines.
``--from-json FILE`` tabulates saved lines instead (e.g. measured on another machine);
``--save-json FILE`` keeps the measured lines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import common

NAME = "runtime_table"
FIGURE = "runtime_vs_refs.png"
REQUIRED = ("encoder", "refs", "queries", "ms_per_query", "peak_mem_mb")
EXTRA_COLUMNS = {"min_ms_per_query": "min ms per query", "weights": "weights", "device": "device"}


def parse_records(lines) -> list[dict]:
    """The benchmark's JSON objects (one a line; other lines are skipped); ValueError if a field is missing."""
    records = [json.loads(line) for line in lines if line.strip().startswith("{")]
    if not records:
        raise ValueError("the benchmark output holds no JSON lines")
    for record in records:
        missing = [key for key in REQUIRED if key not in record]
        if missing:
            raise ValueError(f"benchmark record {record} lacks {missing}")
    return records


def run_benchmark(encoder: str, refs: int, queries: int, extra: list[str]) -> list[dict]:
    """One benchmark process per setting: its peak memory (a process high-water mark) is then this setting's."""
    command = [
        sys.executable,
        "-m",
        "effgrot_jax.benchmark",
        "--encoder",
        encoder,
        "--refs",
        str(refs),
        "--queries",
        str(queries),
        "--json",
        "--no-shipped",
        "--no-peer",
        *extra,
    ]
    print("running", " ".join(command), file=sys.stderr)
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode:
        raise ValueError(f"the benchmark failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}")
    return parse_records(done.stdout.splitlines())


def plot(records: list[dict], path: Path) -> Path:
    """Two bar panels, peak memory and ms per query against K; one bar per (encoder, queries)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ks = sorted({int(r["refs"]) for r in records})
    groups = sorted({(r["encoder"], int(r["queries"])) for r in records})
    width = 0.8 / len(groups)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, label in ((axes[0], "peak_mem_mb", "peak memory (MB)"), (axes[1], "ms_per_query", "ms per query")):
        for g, (encoder, queries) in enumerate(groups):
            values = {
                int(r["refs"]): r[key] for r in records if (r["encoder"], int(r["queries"])) == (encoder, queries)
            }
            ax.bar(
                np.arange(len(ks)) + (g - (len(groups) - 1) / 2) * width,
                [values.get(k, np.nan) for k in ks],
                width,
                label=f"{encoder}, {queries} quer{'y' if queries == 1 else 'ies'}",
            )
        ax.set_xticks(np.arange(len(ks)), [str(k) for k in ks])
        ax.set(xlabel="number of references K", ylabel=label)
        ax.grid(axis="y", alpha=0.3)
    axes[1].legend(fontsize=8)
    common.save_figure(fig, path)
    return path


def main(argv: list[str]) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--encoders", default="taesd,taef2,sdvae")
    parser.add_argument("--refs", default="16,32,64")
    parser.add_argument("--queries", default="1,30")
    parser.add_argument("--from-json", default=None, help="tabulate these saved benchmark lines instead of measuring")
    parser.add_argument("--save-json", default=None, help="write the measured benchmark lines here")
    parser.add_argument("--benchmark-args", default="", help="extra arguments passed to the benchmark, one string")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    refs, queries = common.parse_counts(args.refs, "--refs"), common.parse_counts(args.queries, "--queries")
    if args.from_json:
        if not Path(args.from_json).is_file():
            raise ValueError(f"`--from-json` {args.from_json} is not a file")
        records = parse_records(Path(args.from_json).read_text().splitlines())
        source = f"benchmark lines from `{args.from_json}`"
    else:
        records = [
            r
            for e in args.encoders.split(",")
            if e.strip()
            for k in refs
            for q in queries
            for r in run_benchmark(e.strip(), k, q, args.benchmark_args.split())
        ]
        source = f"measured here ({platform.machine()}, {os.cpu_count()} CPU cores)"
    if args.save_json:
        Path(args.save_json).write_text("".join(json.dumps(r) + "\n" for r in records))
    records.sort(key=lambda r: (r["encoder"], int(r["queries"]), int(r["refs"])))
    extra = [key for key in EXTRA_COLUMNS if any(key in r for r in records)]
    table = common.markdown_table(
        ["encoder", "queries", "K", "ms per query", "peak memory (MB)", *(EXTRA_COLUMNS[key] for key in extra)],
        [
            [
                r["encoder"],
                r["queries"],
                r["refs"],
                float(r["ms_per_query"]),
                float(r["peak_mem_mb"]),
                *(r.get(key, "") for key in extra),
            ]
            for r in records
        ],
    )
    figure = plot(records, Path(args.figures) / FIGURE)
    body = (
        f"Image to rotation per query (query encoding included, references onboarded beforehand), median "
        f"after warm-up (and the minimum, least disturbed by other processes); peak memory of a process "
        f"measuring only that setting; {source}.\n\n{table}\n\n"
        + common.figure_markdown(figure, args.results, "runtime and peak memory vs number of references")
    )
    common.write_section(
        args.results,
        NAME,
        "Runtime and peak memory vs number of references (paper Figure 8)",
        body,
        common.command_line(NAME, argv),
    )
    print(table)
    return records


if __name__ == "__main__":
    common.run_main(main)
