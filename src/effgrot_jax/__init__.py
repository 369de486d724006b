"""effgrot-jax: Eff-GRot (efficient, generalizable rotation estimation with transformers) in JAX/Flax."""

from effgrot_jax import runtime as _runtime

_runtime.apply_cpu_options()  # before JAX creates its CPU backend; see effgrot_jax/runtime.py

__version__ = "0.1.0"
