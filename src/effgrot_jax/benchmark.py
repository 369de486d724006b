"""Latency of rotation estimation, image to rotation, with references onboarded beforehand.

    python -m effgrot_jax.benchmark --encoder taef2 --refs 16,32,64 --queries 1,30 [--json]

Per (refs, queries): after warm-up, the median over `--repeats` calls of ``Predictor.predict`` (one
jitted call that encodes the query images and predicts their rotations, input validation included), divided by the number of
queries (the minimum is reported too). The encoder alone is timed the same way. Memory is the process RSS high-water mark
(`resource.getrusage`), so it is the peak *so far* and only grows from row to row. Weights: real
ones where found locally (never downloaded here), else random; latency does not depend on them.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from effgrot_jax import encoders, model, predictor, rotations

CROP = 64


def _int_list(text: str) -> list[int]:
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}")
    return values


def _timings_ms(fn, repeats: int, warmup: int) -> tuple[float, float]:
    """(median, min) milliseconds of `fn()` over `repeats` calls after `warmup` calls. The minimum is
    the least disturbed by other processes on a shared CPU."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), 1e3 * float(np.min(times))


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def _get_encoder(name: str, random_weights: bool) -> tuple[encoders.Encoder, str]:
    if not random_weights:
        try:
            return encoders.load_encoder(name, download_missing=False), "real"
        except encoders.WeightsNotFoundError as error:
            print(f"note: {error}\nnote: using random weights (latency does not depend on them)", file=sys.stderr)
    return encoders.random_encoder(name, 0), "random"


def run(
    encoder_name: str,
    refs: list[int],
    queries: list[int],
    repeats: int = 20,
    warmup: int = 3,
    random_weights: bool = False,
    attention: str = "query_isolation",
    net: model.EffGRot | None = None,
):
    """Yields one result dict per (refs, queries); `net` defaults to ViT-S (12 blocks, d=384, 6 heads)."""
    if repeats < 20:
        raise ValueError(f"`repeats` must be >= 20 for a stable median, got {repeats}")
    encoder, weights_kind = _get_encoder(encoder_name, random_weights)
    net = net or model.EffGRot(attention=attention)
    key_model, key_rot = jax.random.split(jax.random.key(0))
    latent_shape = (CROP // encoders.DOWNSAMPLING, CROP // encoders.DOWNSAMPLING, encoder.latent_channels)
    variables = model.init_variables(net, key_model, latent_shape)
    rng = np.random.default_rng(0)

    bundle = predictor.Predictor(net, variables, encoder, CROP)
    encode_ms = {}
    for num_queries in queries:
        images = jnp.asarray(rng.random((num_queries, CROP, CROP, 3), np.float32))
        encode = functools.partial(encoder.apply, encoder.params, images)
        encode_ms[num_queries], _ = _timings_ms(encode, repeats, warmup)
    for num_refs in refs:
        ref_images = rng.random((num_refs, CROP, CROP, 3), np.float32)
        ref_rotations = rotations.random_rotations(jax.random.fold_in(key_rot, num_refs), (num_refs,))
        onboarded = jax.block_until_ready(bundle.onboard(ref_images, ref_rotations))
        for num_queries in queries:
            images = rng.random((num_queries, CROP, CROP, 3), np.float32)
            total_ms, best_ms = _timings_ms(functools.partial(bundle.predict, onboarded, images), repeats, warmup)
            yield {
                "encoder": encoder_name,
                "weights": weights_kind,
                "refs": num_refs,
                "queries": num_queries,
                "ms_per_query": round(total_ms / num_queries, 3),
                "ms_per_call": round(total_ms, 3),
                "min_ms_per_query": round(best_ms / num_queries, 3),
                "encode_ms_per_query": round(encode_ms[num_queries] / num_queries, 3),
                "peak_mem_mb": round(_peak_rss_mb(), 1),
                "peak_mem_source": "ru_maxrss (process RSS high-water mark)",
                "attention": net.attention,
                "repeats": repeats,
                "load_avg_1min": round(os.getloadavg()[0], 2),
                "device": str(jax.devices()[0].platform),
            }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder", default="taef2", choices=encoders.NAMES)
    parser.add_argument("--refs", type=_int_list, default=[16, 32, 64])
    parser.add_argument("--queries", type=_int_list, default=[1, 30])
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per setting (>= 20); the median is kept")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--attention", default="query_isolation", choices=model.ATTENTION_MODES)
    parser.add_argument("--random-weights", action="store_true", help="skip looking for real weights")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)
    if not args.json:
        print(
            f"{'encoder':8} {'weights':7} {'refs':>5} {'queries':>7} {'ms/query':>9} {'min ms/q':>8} {'encode ms/q':>11} {'peak RSS MB':>11}"
        )
    for row in run(
        args.encoder, args.refs, args.queries, args.repeats, args.warmup, args.random_weights, args.attention
    ):
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(
                f"{row['encoder']:8} {row['weights']:7} {row['refs']:5d} {row['queries']:7d} {row['ms_per_query']:9.2f} {row['min_ms_per_query']:8.2f} "
                f"{row['encode_ms_per_query']:11.2f} {row['peak_mem_mb']:11.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
