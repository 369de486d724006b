"""Render throughput: ``python -m data_gen.benchmark [--objects 40 --views 50 --size 64 --workers 2 --procedural-version 2]``.

Renders procedural objects into a temporary folder ``--repeats`` times and prints the median
views per second, both steady-state (from the first objects' completion to the last, read from
the object folders' times) and end to end (including starting the workers).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from data_gen.job import PROCEDURAL_VERSIONS, Settings, run


def measure(settings: Settings, workers: int) -> tuple[float, float]:
    """(steady-state views/s, end-to-end views/s) of one render of ``settings``."""
    with tempfile.TemporaryDirectory(prefix="data_gen_bench_") as out:
        start = time.time()
        run(settings, seed=0, out=out, workers=workers, progress=False)
        total = time.time() - start
        finished = sorted(os.stat(p).st_mtime for p in (Path(out) / "objects").iterdir())
    first_wave = min(workers, len(finished) - 1)
    steady = (len(finished) - first_wave) * settings.views / max(finished[-1] - finished[first_wave - 1], 1e-9)
    return steady, settings.procedural * settings.views / total


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m data_gen.benchmark", description=__doc__)
    parser.add_argument("--objects", type=int, default=40)
    parser.add_argument("--views", type=int, default=50)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--procedural-version", type=int, choices=PROCEDURAL_VERSIONS, default=Settings.procedural_version
    )
    args = parser.parse_args(argv)
    if args.objects < args.workers + 2:
        parser.error("--objects must exceed --workers by at least 2 for a steady-state rate")
    settings = Settings(
        procedural=args.objects, views=args.views, size=args.size, procedural_version=args.procedural_version
    )
    results = [measure(settings, args.workers) for _ in range(args.repeats)]
    steady = statistics.median(r[0] for r in results)
    overall = statistics.median(r[1] for r in results)
    print(
        f"version {args.procedural_version}: {args.objects} objects x {args.views} views at {args.size}x{args.size} "
        f"(render {settings.full_render_size}), {args.workers} workers, {os.cpu_count()} CPUs, "
        f"median of {args.repeats}: {steady:.0f} views/s steady, {overall:.0f} views/s end to end"
    )


if __name__ == "__main__":
    main()
