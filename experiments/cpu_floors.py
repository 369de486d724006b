"""What this CPU can do for the two halves of a query, through XLA: the floors behind the latency.

    python experiments/cpu_floors.py [--repeats 12] [--json]

Timed interleaved in one process (``effgrot_jax.benchmark.interleaved_ms``), each op compiled with
XLA's CPU library choices passed as compiler options: ``YNNPACK`` (jaxlib's default for dots and
convolutions), ``Eigen`` (YNNPACK off: XLA's own kernels) and, for dots, ``oneDNN`` (its graph
fusion for dots; jaxlib 0.10.2 has no oneDNN path for convolutions):
- a 2048^3 matmul, float32 and bfloat16 inputs with float32 accumulation (GFLOP/s);
- the TAESD encoder's main op, a 3x3 convolution 64 -> 64 channels at 64x64, on 4 images (the
  encoder's chunk), float32 and bfloat16 (GFLOP/s), and in bfloat16 also rewritten as nine dots
  of shifted views (float32 accumulation): does the bfloat16 matmul's rate carry over to it?
- the ViT-S pass of 1 and of 30 query latents against 64 cached references (queries/s; its
  dots are YNNPACK's or Eigen's);
- one query's pass is memory-bound (each weight matrix is used for one token): a sum over 85 MB of
  float32 (the ViT-S weights) gives the read bandwidth (GB/s); one token through the ViT-S weight
  matrices, float32, bfloat16 and int8 weights, says whether fewer bytes read pay (GB/s of weights).
The encoder's FLOPs (XLA cost analysis) over the best convolution rate is its floor per image.
"""

from __future__ import annotations

import argparse
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from effgrot_jax import benchmark, encoders, model, rotations, runtime

LIBRARIES = {  # "Eigen" (YNNPACK off) is what effgrot_jax.runtime applies
    "YNNPACK": runtime.JAX_DEFAULT_OPTIONS,
    "Eigen": runtime.CPU_OPTIONS,
    "YNNPACK dots only": runtime.YNNPACK_DOTS_OPTIONS,
    "oneDNN": {
        "xla_cpu_experimental_ynn_fusion_type": "",
        "xla_cpu_use_onednn": True,
        "xla_cpu_experimental_onednn_fusion_type": "LIBRARY_FUSION_TYPE_DOT",
    },
}
VIT_S_WEIGHT_BYTES = 85_000_000


def _conv(x, w):
    return jax.lax.conv_general_dilated(
        x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=jnp.float32
    )


def _conv_as_dots(x, w):
    """The 3x3 'SAME' convolution of :func:`_conv` as the sum of nine 1x1 ones (dots) over shifted views."""
    size = x.shape[1]
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return sum(
        jnp.einsum("bhwc,cd->bhwd", padded[:, i : i + size, j : j + size], w[i, j], preferred_element_type=jnp.float32)
        for i in range(3)
        for j in range(3)
    )


def _dot(a, b):
    return jnp.dot(a, b, preferred_element_type=jnp.float32)


def _vit_s_matrices(rng, dtype) -> list:
    """The 48 weight matrices of ViT-S's 12 blocks (qkv, proj, fc1, fc2), random, in ``dtype``."""
    d = 384
    shapes = [(d, 3 * d), (d, d), (d, 4 * d), (4 * d, d)] * 12
    if dtype == jnp.int8:
        return [jnp.asarray(rng.integers(-127, 128, shape), jnp.int8) for shape in shapes]
    return [jnp.asarray(rng.standard_normal(shape, np.float32) / 20, dtype) for shape in shapes]


def _token_through(matrices):
    """A single query's matrix-vector products (the memory-bound part of its pass), float32
    accumulation; int8 weights are converted to float32 in the product (weight-only quantisation)."""

    def product(m):
        if m.dtype == jnp.int8:
            return _dot(jnp.ones((1, m.shape[0]), jnp.float32), m.astype(jnp.float32))
        return _dot(jnp.ones((1, m.shape[0]), m.dtype), m)

    return sum(jnp.sum(product(m)) for m in matrices)


def cases(rng):
    """(name, op, args, work per call, unit, libraries) per measured op; work in GFLOP, GB or queries."""
    out = []
    conv_flop = 2 * 4 * 64 * 64 * 64 * 64 * 9 / 1e9
    for dtype in (jnp.float32, jnp.bfloat16):
        a, b = (jnp.asarray(rng.random((2048, 2048), np.float32), dtype) for _ in range(2))
        x = jnp.asarray(rng.random((4, 64, 64, 64), np.float32), dtype)
        w = jnp.asarray(rng.standard_normal((3, 3, 64, 64), np.float32) / 24, dtype)
        name = jnp.dtype(dtype).name
        out.append(
            (f"matmul 2048^3 {name}", _dot, (a, b), 2 * 2048**3 / 1e9, "GFLOP/s", ("YNNPACK", "Eigen", "oneDNN"))
        )
        out.append(
            (
                f"conv 3x3 64->64, 4 x 64x64, {name}",
                _conv,
                (x, w),
                conv_flop,
                "GFLOP/s",
                ("YNNPACK", "Eigen"),
            )
        )
        if dtype == jnp.bfloat16:
            nine_dots = (f"conv 3x3 64->64, 4 x 64x64, {name} as nine dots", _conv_as_dots, (x, w), conv_flop)
            out.append((*nine_dots, "GFLOP/s", ("YNNPACK", "Eigen")))
    net = model.EffGRot()  # ViT-S
    variables = model.init_variables(net, jax.random.key(0), (8, 8, 4))
    ref_latents = jnp.asarray(rng.random((64, 8, 8, 4), np.float32))
    references = model.onboard(net, variables, ref_latents, rotations.random_rotations(jax.random.key(1), (64,)))
    for num_queries in (1, 30):
        latents = jnp.asarray(rng.random((num_queries, 8, 8, 4), np.float32))
        out.append(
            (
                f"ViT-S pass of {num_queries} quer{'y' if num_queries == 1 else 'ies'}, 64 cached references",
                functools.partial(model.predict, net),
                (variables, references, latents),
                num_queries,
                "queries/s",
                ("YNNPACK", "Eigen", "YNNPACK dots only"),
            )
        )
    for dtype in (jnp.float32, jnp.bfloat16, jnp.int8):
        matrices = _vit_s_matrices(rng, dtype)
        size = sum(m.size * m.dtype.itemsize for m in matrices) / 1e9
        out.append(
            (
                f"one token through the ViT-S weight matrices, {jnp.dtype(dtype).name} weights",
                _token_through,
                (matrices,),
                size,
                "GB/s",
                ("YNNPACK", "Eigen"),
            )
        )
    weights = jnp.asarray(rng.random(VIT_S_WEIGHT_BYTES // 4, np.float32))
    out.append(("read 85 MB float32", jnp.sum, (weights,), VIT_S_WEIGHT_BYTES / 1e9, "GB/s", ("Eigen",)))
    return out


def encoder_gflop(name: str = "taesd") -> float:
    encoder = encoders.random_encoder(name, 0)
    lowered = jax.jit(encoder.apply).lower(encoder.params, jnp.zeros((1, 64, 64, 3)))
    return float(lowered.compile().cost_analysis()["flops"]) / 1e9


def run(repeats: int = 12, rounds: int = 3) -> list[dict]:
    rng = np.random.default_rng(0)
    compiled = []
    for name, op, args, work, unit, libraries in cases(rng):
        for library in libraries:
            executable = jax.jit(op).lower(*args).compile(compiler_options=LIBRARIES[library])
            compiled.append((name, library, work, unit, lambda e=executable, a=args: jax.block_until_ready(e(*a))))
    load_before = os.getloadavg()[0]
    times = benchmark.interleaved_ms([c[-1] for c in compiled], repeats, warmup=2, rounds=rounds)
    load = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    return [
        {
            "op": name,
            "library": library,
            "median_ms": round(float(np.median(t)), 3),
            "rate": round(work / (float(np.median(t)) / 1e3), 1),
            "best_rate": round(work / (float(np.min(t)) / 1e3), 1),
            "unit": unit,
            "load_avg_1min": load,
        }
        for (name, library, work, unit, _), t in zip(compiled, times)
    ]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=12)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = run(args.repeats)
    gflop = encoder_gflop()
    if args.json:
        print("\n".join(json.dumps(r) for r in rows + [{"taesd_encoder_gflop_per_image": round(gflop, 3)}]))
        return
    print("| op | library | median ms | median rate | best rate |\n| --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['op']} | {r['library']} | {r['median_ms']:.2f} | {r['rate']} {r['unit']} | {r['best_rate']} {r['unit']} |"
        )
    best_conv = max(r["best_rate"] for r in rows if r["op"].startswith("conv"))
    print(
        f"\nTAESD encoder at 64x64: {gflop:.2f} GFLOP per image -> {1e3 * gflop / best_conv:.1f} ms per image at the "
        f"best convolution rate measured ({best_conv} GFLOP/s). load average before / after: {rows[0]['load_avg_1min']}"
    )


if __name__ == "__main__":
    main()
