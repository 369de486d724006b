"""effgrot-jax: Eff-GRot (efficient, generalizable rotation estimation with transformers) in JAX/Flax."""

__version__ = "0.1.0"
