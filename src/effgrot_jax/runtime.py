"""XLA CPU options the package applies for its users (set from ``effgrot_jax/__init__.py``).

jaxlib 0.10.2 sends CPU convolutions and dots to YNNPACK by default
(``--xla_cpu_experimental_ynn_fusion_type`` = individual convolutions and dots). On this project's
CPUs, quiet, both are slower than XLA's own (Eigen) kernels for this model: in three of four
interleaved A/B runs of the benchmark, YNNPACK off was the fastest setting at one query and at 30
queries, ahead of YNNPACK for dot fusions only (this module's previous choice) and of jaxlib's
defaults; about 5% over the four runs, a small gain. So :data:`CPU_OPTIONS` turns YNNPACK off
(README, "Latency", has the measurements and their limits).

The options are appended to ``$XLA_FLAGS`` when ``effgrot_jax`` is imported, before JAX creates its
CPU backend (XLA reads the variable then, once per process). An option already named in the
user's ``$XLA_FLAGS`` is left as the user set it. ``EFFGROT_XLA_DEFAULTS=0`` in the environment
turns the whole mechanism off. Results agree with JAX's defaults to float rounding
(tests/test_runtime.py). The options only concern XLA's CPU backend; other backends ignore them.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, MutableMapping

OPT_OUT_VARIABLE = "EFFGROT_XLA_DEFAULTS"
CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
# For A/B measurements (as compiler options of one compilation): jaxlib 0.10.2's own choice, and
# YNNPACK for dot fusions only.
JAX_DEFAULT_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION,"
    "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"
}
YNNPACK_DOTS_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}


def merged_xla_flags(user_flags: str, options: Mapping[str, str]) -> str:
    """``user_flags`` with ``--name=value`` appended for each option it does not already name."""
    named = {flag.lstrip("-").split("=", 1)[0] for flag in user_flags.split()}
    added = [f"--{name}={value}" for name, value in options.items() if name not in named]
    return " ".join([user_flags.strip(), *added]).strip()


def _backends_initialized() -> bool:
    import sys

    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def apply_cpu_options(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Adds :data:`CPU_OPTIONS` to ``environ['XLA_FLAGS']``; False when opted out or too late.

    Too late means JAX has already run a computation in this process: the options would not take
    effect, so nothing is changed and a warning says how to get them.
    """
    if environ.get(OPT_OUT_VARIABLE, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    merged = merged_xla_flags(environ.get("XLA_FLAGS", ""), CPU_OPTIONS)
    if merged == environ.get("XLA_FLAGS", "").strip():
        return True
    if _backends_initialized():
        warnings.warn(
            "effgrot_jax was imported after JAX created its backend, so its XLA CPU options are not "
            f"applied (slower on CPU). Import effgrot_jax first, or set XLA_FLAGS='{merged}' yourself.",
            stacklevel=3,
        )
        return False
    environ["XLA_FLAGS"] = merged
    return True
