"""Training-free baselines that copy a reference's rotation (paper 4.2, "Baselines").

- :func:`nearest_reference_oracle` copies the rotation of the reference nearest *in rotation* to
  the ground truth. It needs the answer, so it is an upper bound for any template matcher that
  only returns a reference's rotation.
- :func:`latent_nearest_neighbour` copies the rotation of the reference whose standardised
  latent is nearest (L2) to the query's: a plain template matcher with the same encoder.

Both are pure (jax.numpy) and return the copied rotations and the chosen reference indices.
"""

from __future__ import annotations

import jax.numpy as jnp

from effgrot_jax import rotations


def nearest_reference_oracle(ref_rotations, query_rotations):
    """Copies the rotation of the reference nearest (geodesically) to each ground-truth rotation.

    ``ref_rotations`` (K, 3, 3), ``query_rotations`` (Q, 3, 3) ground truth.
    Returns ``(rotations (Q, 3, 3), indices (Q,))``.
    """
    ref_rotations = jnp.asarray(ref_rotations)
    query_rotations = jnp.asarray(query_rotations)
    angles = rotations.geodesic_angle(query_rotations[:, None], ref_rotations[None, :])  # (Q, K)
    indices = jnp.argmin(angles, axis=1)
    return ref_rotations[indices], indices


def standardise_latents(latents, mean, std):
    """Per-channel standardisation of latents (N, h, w, C) with ``mean``, ``std`` (C,)."""
    return (jnp.asarray(latents) - jnp.asarray(mean)) / jnp.asarray(std)


def latent_nearest_neighbour(ref_latents, ref_rotations, query_latents, mean=0.0, std=1.0):
    """Copies the rotation of the reference whose standardised latent is nearest in L2.

    ``ref_latents`` (K, h, w, C), ``ref_rotations`` (K, 3, 3), ``query_latents`` (Q, h, w, C);
    ``mean``, ``std`` (C,) are the model's ``latent_stats``.
    Returns ``(rotations (Q, 3, 3), indices (Q,))``.
    """
    indices = jnp.argmax(latent_scores(ref_latents, query_latents, mean, std), axis=1)
    return jnp.asarray(ref_rotations)[indices], indices


def latent_scores(ref_latents, query_latents, mean=0.0, std=1.0):
    """Scores (Q, K) of references by their standardised latents' L2 distance to each query's, higher
    is nearer: ``-|q - r|^2`` without the ``|q|^2`` term, which does not change a query's ranking.
    ``ref_latents`` (K, h, w, C), ``query_latents`` (Q, h, w, C), ``mean``, ``std`` (C,)."""
    refs = standardise_latents(ref_latents, mean, std).reshape(ref_latents.shape[0], -1)
    queries = standardise_latents(query_latents, mean, std).reshape(query_latents.shape[0], -1)
    return 2.0 * queries @ refs.T - jnp.sum(refs * refs, axis=1)[None, :]
