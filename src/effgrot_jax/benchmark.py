"""Latency of rotation estimation, image to rotation, references onboarded beforehand; beside it the
shipped model and a plain PyTorch implementation, all timed in one process.

    python -m effgrot_jax.benchmark --encoder taesd --refs 64 --queries 1,30 [--json]

Rows, one per (refs, queries) and implementation:
- ``effgrot-jax``: the ``--encoder`` and a ViT-S net (12 blocks, d=384, 6 heads; random weights).
- ``shipped``: the default shipped model (``predictor.DEFAULT_MODEL``, TAEF2, d=256, 6 blocks), its weights
  (``--no-shipped`` leaves it out); with a segmenter, also the same model without it.
- ``PyTorch float32`` / ``PyTorch bf16 autocast``: ``experiments/torch_peer.py`` (diffusers
  AutoencoderTiny + ``nn.TransformerEncoder`` of ViT-S size, 2 threads); only with torch and
  diffusers installed and a source checkout (``--no-peer`` leaves it out).

One call is ``Predictor.predict`` as a user calls it: input validation, then one jitted call that
encodes the query images and predicts their rotations. All
settings (and the encoder alone, per query count) are built and warmed up first, then timed in
``--rounds`` interleaved rounds (A, B, C, A, B, C, ...), so that load from other processes hits every
row alike; per setting the median over its ``--repeats`` calls, divided by the number of queries,
and the minimum (the least disturbed by other processes). The XLA CPU options of
:mod:`effgrot_jax.runtime` are in force, as for every user (``EFFGROT_XLA_DEFAULTS=0`` measures
JAX's defaults). Memory: the process RSS high-water mark once everything ran (one number for all
rows). ``--xla-variants`` adds our rows compiled with jaxlib's default XLA CPU options and with
YNNPACK for dot fusions only (compiler options of those compilations, same process: the before/after of
:mod:`effgrot_jax.runtime`); ``--bf16-variants`` our rows in bfloat16. Variant rows run the computation ``Predictor.predict``
jits, jitted here. Encoder weights: real ones where found locally (never downloaded here), else
random; latency does not depend on them (the shipped model's row needs its TAEF2 weights).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import math
import os
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from effgrot_jax import encoders, model, predictor, rotations, runtime
from effgrot_jax import segmenter as seg_lib
from effgrot_jax.validation import check_images

CROP = 64
XLA_VARIANTS = {
    "XLA: jaxlib defaults": runtime.JAX_DEFAULT_OPTIONS,
    "XLA: YNNPACK dots only": runtime.YNNPACK_DOTS_OPTIONS,
}
BFLOAT16_VARIANTS = {"bf16 transformer": False, "bf16 encoder + transformer": True}  # label: encoder in bf16 too
SHIPPED = predictor.DEFAULT_MODEL
PEER = Path(__file__).resolve().parents[2] / "experiments" / "torch_peer.py"


class Setting(NamedTuple):
    """One timed setting: ``call()`` runs to completion; ``row`` holds its descriptive fields."""

    row: dict
    call: Callable[[], object]
    encode: Callable[[], object]  # the encoder alone on the same images


def _int_list(text: str) -> list[int]:
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text!r}")
    return values


def interleaved_ms(
    calls: list[Callable[[], object]], repeats: int, warmup: int, rounds: int, progress: bool = False
) -> list[np.ndarray]:
    """Milliseconds of each of ``calls`` (``repeats`` timed calls each, rounded up to whole rounds),
    after ``warmup`` calls each, timed round-robin: ``rounds`` rounds of ``repeats / rounds`` calls of
    every function in turn. ``progress``: a line on stderr as warm-up ends and as each round starts."""
    if rounds < 1 or repeats < rounds:
        raise ValueError(f"need repeats >= rounds >= 1, got repeats={repeats}, rounds={rounds}")
    start_time = time.perf_counter()
    for call in calls:
        for _ in range(warmup):
            call()
    times = [[] for _ in calls]
    for number in range(rounds):
        if progress:
            print(
                f"timing: round {number + 1}/{rounds} of {len(calls)} calls "
                f"({time.perf_counter() - start_time:.0f} s since warm-up began)",
                file=sys.stderr,
                flush=True,
            )
        for call, spent in zip(calls, times):
            for _ in range(math.ceil(repeats / rounds)):
                start = time.perf_counter()
                call()
                spent.append(time.perf_counter() - start)
    return [1e3 * np.asarray(spent) for spent in times]


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def _get_encoder(name: str, random_weights: bool) -> tuple[encoders.Encoder, str]:
    if not random_weights:
        try:
            return encoders.load_encoder(name, download_missing=False), "real"
        except encoders.WeightsNotFoundError as error:
            print(f"note: {error}\nnote: using random weights (latency does not depend on them)", file=sys.stderr)
    return encoders.random_encoder(name, 0), "random"


def jax_settings(
    implementation: str,
    bundle: predictor.Predictor,
    weights_kind: str,
    refs: list[int],
    queries: list[int],
    compiler_options: dict | None = None,
) -> list[Setting]:
    """One setting per (refs, queries) on random images and references: ``bundle.predict`` as a user
    calls it; with ``compiler_options`` (XLA options for these compilations only, overriding the
    process's), one call of the same computation jitted here with those options."""
    rng = np.random.default_rng(0)
    net, variables, encoder = bundle.net, bundle.variables, bundle.query_encoder  # a segmenter's cost included

    @functools.partial(jax.jit, compiler_options=compiler_options)
    def image_to_rotation(encoder_params, variables, references, images):
        return model.predict(net, variables, references, encoder.apply(encoder_params, images))

    encode = jax.jit(encoder.apply, compiler_options=compiler_options)
    settings = []
    for num_refs in refs:
        ref_rotations = rotations.random_rotations(jax.random.fold_in(jax.random.key(1), num_refs), (num_refs,))
        # Exactly num_refs references: random rotations roll, and a model's "auto" policy would add rolled copies.
        # Adaptation (adapt.py) changes the net's values, not what a query costs: skipped here.
        onboarded = bundle.with_adapt_steps(0).onboard(
            rng.random((num_refs, CROP, CROP, 3), np.float32), ref_rotations, inplane_aug="never"
        )
        for num_queries in queries:
            images = rng.random((num_queries, CROP, CROP, 3), np.float32)
            device_images = jnp.asarray(images)
            if compiler_options is None:
                call = functools.partial(bundle.predict, onboarded, images)
            else:

                def call(r=onboarded.references, x=images):
                    return np.asarray(image_to_rotation(encoder.params, variables, r, check_images(x)))

            settings.append(
                Setting(
                    {
                        "implementation": implementation,
                        "encoder": encoder.name + ("+segmenter" if bundle.segmenter is not None else ""),
                        "weights": weights_kind,
                        "net": f"d={net.embed_dim} x {net.depth} blocks",
                        "attention": net.attention,
                        "refs": num_refs,
                        "queries": num_queries,
                        "device": str(jax.devices()[0].platform),
                    },
                    call,
                    lambda x=device_images: jax.block_until_ready(encode(encoder.params, x)),
                )
            )
    return settings


def bfloat16_variant(net: model.EffGRot, variables: dict, encoder: encoders.Encoder, encoder_too: bool):
    """The transformer (and with ``encoder_too`` the encoder) with bfloat16 weights and activations
    (dots and convolutions on bfloat16 operands; the kernels XLA picks accumulate in float32).
    Latent statistics, LayerNorm statistics, the softmax and the head's output stay float32."""

    def to_bf16(tree):
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.bfloat16), tree)

    if encoder_too:
        apply_f32 = encoder.apply
        encoder = encoder._replace(
            params=to_bf16(encoder.params),
            apply=lambda params, images: apply_f32(params, images.astype(jnp.bfloat16)).astype(jnp.float32),
        )
    return net.clone(dtype="bfloat16"), {**variables, "params": to_bf16(variables["params"])}, encoder


def shipped_settings(refs: list[int], queries: list[int], symmetries: tuple[int, ...] = ()) -> list[Setting]:
    """The shipped model (its net, weights and encoder) in :func:`jax_settings`; none, with a note,
    where its encoder's weights are not found locally. ``symmetries``: also rows with its segmenter
    averaging each query over that many flips and turns (segmenter.foreground)."""
    name = json.loads((SHIPPED / predictor.METADATA).read_text())["encoder"]["name"]
    encoder, weights_kind = _get_encoder(name, random_weights=False)
    if weights_kind != "real":
        print(f"note: no row for the shipped model: it needs the {name} weights", file=sys.stderr)
        return []
    shipped = predictor.load(SHIPPED, encoder)
    settings = jax_settings("effgrot-jax shipped", shipped, weights_kind, refs, queries)
    if shipped.segmenter is not None:  # the same model without it: what the segmenter costs
        settings += jax_settings(
            "effgrot-jax shipped, no segmenter", shipped.with_segmenter(None), weights_kind, refs, queries
        )
        for n in sorted(set(symmetries) - {seg_lib.for_queries(shipped.segmenter).symmetries}):
            averaging = shipped.with_segmenter(shipped.segmenter._replace(symmetries=n, query_symmetries=None))
            settings += jax_settings(f"effgrot-jax shipped, segmenter x{n}", averaging, weights_kind, refs, queries)
    return settings


def peer_settings(refs: list[int], queries: list[int]) -> list[Setting]:
    """The PyTorch peer's settings, or none (with a note) where torch, diffusers or the script are missing."""
    if not PEER.is_file():
        print(f"note: no PyTorch peer: {PEER} not found (it ships with the source checkout)", file=sys.stderr)
        return []
    spec = importlib.util.spec_from_file_location("torch_peer", PEER)
    torch_peer = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(torch_peer)
    except ImportError as error:
        print(
            f"note: no PyTorch peer ({error}); `pip install -e '.[parity]'` brings torch and diffusers", file=sys.stderr
        )
        return []
    return [Setting(row, call, encode) for row, call, encode in torch_peer.settings(refs, queries)]


def measure(
    settings: list[Setting], repeats: int = 20, warmup: int = 3, rounds: int = 4, progress: bool = False
) -> list[dict]:
    """Times ``settings`` (and their encoders) interleaved; one result row per setting."""
    if repeats < 20:
        raise ValueError(f"`repeats` must be >= 20 for a stable median, got {repeats}")
    load_before = os.getloadavg()[0]
    calls = [s.call for s in settings] + [s.encode for s in settings]
    times = interleaved_ms(calls, repeats, warmup, rounds, progress)
    rows = []
    for setting, total, encode in zip(settings, times[: len(settings)], times[len(settings) :]):
        q = setting.row["queries"]
        rows.append(
            {
                **setting.row,
                "ms_per_query": round(float(np.median(total)) / q, 3),
                "ms_per_call": round(float(np.median(total)), 3),
                "min_ms_per_query": round(float(np.min(total)) / q, 3),
                "encode_ms_per_query": round(float(np.median(encode)) / q, 3),
                "peak_mem_mb": round(_peak_rss_mb(), 1),
                "peak_mem_source": "ru_maxrss (process RSS high-water mark)",
                "repeats": len(total),
                "rounds": rounds,
                "xla_flags": os.environ.get("XLA_FLAGS", ""),
                "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            }
        )
    return rows


def run(
    encoder_name: str,
    refs: list[int],
    queries: list[int],
    repeats: int = 20,
    warmup: int = 3,
    random_weights: bool = False,
    attention: str = "query_isolation",
    net: model.EffGRot | None = None,
    shipped: bool = False,
    peer: bool = False,
    rounds: int = 4,
    xla_variants: bool = False,
    bf16_variants: bool = False,
    progress: bool = False,
    segmenter_symmetries: tuple[int, ...] = (),
) -> list[dict]:
    """Result rows, ours first (per refs, per queries), then the shipped model's, then the peer's.
    ``net`` defaults to ViT-S (12 blocks, d=384, 6 heads). ``xla_variants``: ours also compiled with
    :data:`XLA_VARIANTS` (before/after rows for effgrot_jax.runtime's options, in the same process). ``bf16_variants``:
    ours also in bfloat16 (:data:`BFLOAT16_VARIANTS`, :func:`bfloat16_variant`). ``segmenter_symmetries``: the
    shipped model also with its segmenter at those symmetries."""
    if repeats < 20:
        raise ValueError(f"`repeats` must be >= 20 for a stable median, got {repeats}")
    encoder, weights_kind = _get_encoder(encoder_name, random_weights)
    net = net or model.EffGRot(attention=attention)
    latent_shape = (CROP // encoders.DOWNSAMPLING, CROP // encoders.DOWNSAMPLING, encoder.latent_channels)
    variables = model.init_variables(net, jax.random.key(0), latent_shape)
    settings = jax_settings(
        "effgrot-jax", predictor.Predictor(net, variables, encoder, CROP), weights_kind, refs, queries
    )
    for label, options in XLA_VARIANTS.items() if xla_variants else ():
        settings += jax_settings(
            f"effgrot-jax, {label}",
            predictor.Predictor(net, variables, encoder, CROP),
            weights_kind,
            refs,
            queries,
            options,
        )
    for label, encoder_too in BFLOAT16_VARIANTS.items() if bf16_variants else ():
        bf16 = predictor.Predictor(*bfloat16_variant(net, variables, encoder, encoder_too), CROP)
        settings += jax_settings(f"effgrot-jax, {label}", bf16, weights_kind, refs, queries)
    if shipped:
        settings += shipped_settings(refs, queries, tuple(segmenter_symmetries))
    if peer:
        settings += peer_settings(refs, queries)
    return measure(settings, repeats, warmup, rounds, progress)


def format_table(rows: list[dict]) -> str:
    """Result rows as a markdown table (one line per implementation and refs, one column per query
    count), and a line with the conditions of the run."""
    queries = sorted({r["queries"] for r in rows})
    groups = {}
    for r in rows:
        groups.setdefault((r["implementation"], r["encoder"], r["weights"], r["net"], r["refs"]), {})[r["queries"]] = r

    def cell(group, q, key):
        return f"{group[q][key]:.2f}" if q in group else ""

    def batch(q):
        return "1 query" if q == 1 else f"batch of {q}"

    lines = [
        "| implementation | encoder | net | refs | "
        + " | ".join(
            [f"ms per query, {batch(q)}" for q in queries]
            + [f"min, {batch(q)}" for q in queries]
            + [f"encoder alone, {batch(q)}" for q in queries]
        )
        + " |"
    ]
    lines.append("|" + " --- |" * (4 + 3 * len(queries)))
    for (implementation, encoder, weights, net, refs), group in groups.items():
        lines.append(
            f"| {implementation} | {encoder}, {weights} weights | {net} | {refs} | "
            + " | ".join(
                [cell(group, q, "ms_per_query") for q in queries]
                + [cell(group, q, "min_ms_per_query") for q in queries]
                + [cell(group, q, "encode_ms_per_query") for q in queries]
            )
            + " |"
        )
    last = rows[-1]
    lines.append(
        f"\nload average (1 min) before / after: {last['load_avg_1min'][0]} / {last['load_avg_1min'][1]}; "
        f"{last['repeats']} calls per setting in {last['rounds']} interleaved rounds; "
        f"peak RSS {last['peak_mem_mb']} MB; XLA_FLAGS={last['xla_flags']!r}"
    )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder", default="taef2", choices=encoders.NAMES)
    parser.add_argument("--refs", type=_int_list, default=[16, 32, 64])
    parser.add_argument("--queries", type=_int_list, default=[1, 30])
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per setting (>= 20); the median is kept")
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds the repeats are split into")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--attention", default="query_isolation", choices=model.ATTENTION_MODES)
    parser.add_argument("--random-weights", action="store_true", help="skip looking for real weights")
    parser.add_argument("--no-shipped", action="store_true", help="leave out the shipped model's rows")
    parser.add_argument("--no-peer", action="store_true", help="leave out the PyTorch rows")
    parser.add_argument(
        "--xla-variants",
        action="store_true",
        help="also our rows compiled with jaxlib's default XLA CPU options and with YNNPACK off",
    )
    parser.add_argument(
        "--bf16-variants",
        action="store_true",
        help="also our rows with the transformer, and with encoder and transformer, in bfloat16",
    )
    parser.add_argument(
        "--segmenter-symmetries",
        type=_int_list,
        default=[],
        help="also the shipped model with its segmenter averaged over N flips and turns, e.g. 2,8",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)
    rows = run(
        args.encoder,
        args.refs,
        args.queries,
        args.repeats,
        args.warmup,
        args.random_weights,
        args.attention,
        shipped=not args.no_shipped,
        peer=not args.no_peer,
        rounds=args.rounds,
        xla_variants=args.xla_variants,
        bf16_variants=args.bf16_variants,
        progress=True,
        segmenter_symmetries=tuple(args.segmenter_symmetries),
    )
    print("\n".join(json.dumps(row) for row in rows) if args.json else format_table(rows), flush=True)


if __name__ == "__main__":
    main()
