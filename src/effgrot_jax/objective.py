"""The training objective of one object: the 6D L2 loss (paper eq. 7), the rotation augmentation
(paper eq. 8) and a retrieval head's cross-entropy. Shared by ``train`` (many objects per step) and
``adapt`` (one object's references at onboarding).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from effgrot_jax import model, rotations


def augment_rotations(key: jax.Array, ref_rotations: jax.Array, query_rotations: jax.Array):
    """One object's rotations (K, 3, 3), (Q, 3, 3), all right-multiplied by one random R_o (paper eq. 8).

    R' = R R_o changes every label but keeps every relative rotation R_i^T R_j.
    """
    r_o = rotations.random_rotations(key)
    return ref_rotations @ r_o, query_rotations @ r_o


def retrieval_loss(scores, ref_rotations, query_rotations, target_deg: float):
    """Cross-entropy of retrieval scores (Q, K) against soft targets ``softmax(-angle / target_deg)``
    over the references' angles to each query's rotation; also Acc@15 of the top-scored reference."""
    angles = rotations.geodesic_angle_deg(query_rotations[:, None], ref_rotations[None])  # (Q, K)
    targets = jax.nn.softmax(-angles / target_deg, axis=-1)
    loss = -jnp.mean(jnp.sum(targets * jax.nn.log_softmax(scores, axis=-1), axis=-1))
    chosen = jnp.take_along_axis(angles, jnp.argmax(scores, axis=-1)[:, None], axis=-1)[:, 0]
    return loss, jnp.mean(chosen < 15.0) * 100.0


def object_loss(net, variables, ref_latents, ref_rotations, query_latents, query_rotations, retrieval=None):
    """L2 on 6D for one object (sum over the 6 dims, mean over queries), plus ``retrieval.weight``
    times :func:`retrieval_loss` for a net with a retrieval head. Returns the loss and metrics:
    ``train_acc15`` of its queries (and ``retrieval_loss``, ``retrieval_acc15``)."""
    pred, scores = model.forward(net, variables, ref_latents, ref_rotations, query_latents)
    loss = jnp.mean(jnp.sum(jnp.square(pred - rotations.matrix_to_rot6d(query_rotations)), axis=-1))
    errors = rotations.geodesic_angle_deg(rotations.rot6d_to_matrix(pred), query_rotations)
    metrics = {"train_acc15": jnp.mean(errors < 15.0) * 100.0}
    if scores is not None:
        aux, metrics["retrieval_acc15"] = retrieval_loss(
            scores, ref_rotations, query_rotations, retrieval["target_deg"]
        )
        metrics["retrieval_loss"] = aux
        loss = loss + retrieval["weight"] * aux
    return loss, metrics
